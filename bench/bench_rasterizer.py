"""Torch rasterizer vs the compiled CPU (numba) rasterizer, side by side: forward and forward + backward times.

Run: ``.venv/bin/python -m bench.bench_rasterizer [--quick] [--threads 2] [--reps 11] [--reps-large 3]
[--root DIR]``

Prints the machine line first (bench._machine.describe(): CPU, cores, load average, speed probe),
then the numba kernels' first-call time (JIT compile, or loading numba's on-disk cache) — excluded
from every timing below — and, per case, median / min wall ms of a forward without gradients and of
a forward + backward (loss = sum of rgb, depth and alpha), for ``rasterize`` and ``rasterize_numba``
in alternating repetitions (so both see the same machine phase), the ratio torch / numba, the
numba rasterizer's median CPU ms, and the largest differences between their images.

* (a) 50 k Gaussians at 320×180: synthetic scene 0, views 124/126/128/130 at stride 2, subsampled
  to 50 000 and rendered at view 128 (bench_splat's scale section).
* (b) 1280×720 with the paper profile's Gaussian count: one Gaussian per valid pixel of view 128 of
  a 1280×720 synthetic scene (the paper profile's first view, as bench_memory's raster section)
  topped up to 1 000 000 from view 126 (the paper-profile fit at this size ends with 1.02 M). The torch
  rasterizer runs with the fit's backward memory budget (``splat.fit.backward_memory_mib``, 1024 MiB).
  ``--root`` reuses a dataset made by ``nvsgrasp synth --out DIR --scenes 1 --width 1280 --height
  720 --views 256``; without it one is generated into ``--data-large`` (once, minutes).

``--quick``: 3 repetitions of (a) and 1 of (b).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from bench._machine import describe
from bench.bench_splat import _dataset, _init_from_views, _tensors
from nvsgrasp.config import SplatConfig
from nvsgrasp.geometry import invert
from nvsgrasp.splat.model import concat_params
from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
from nvsgrasp.splat.rasterize import rasterize
from nvsgrasp.splat.render import saved_elements


def _first_call_s() -> tuple[float, str]:
    """Seconds of the numba rasterizer's first forward + backward in this process (compile or cache load)."""
    t0 = time.perf_counter()
    import nvsgrasp.splat.rasterize_numba as rn

    g = torch.Generator().manual_seed(0)
    n = 64
    tens = [torch.stack([torch.rand(n, generator=g) - 0.5, torch.rand(n, generator=g) - 0.5, 1 + torch.rand(n)], 1),
            torch.full((n, 1), -4.0), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1), torch.zeros(n), torch.rand(n, 3)]
    for t in tens:
        t.requires_grad_(True)
    K = torch.tensor([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]])
    out = rn.rasterize_numba(Gaussians(*tens), RasterCamera(torch.eye(4), K, 64, 48))
    (out.rgb.sum() + out.depth.sum() + out.alpha.sum()).backward()
    seconds = time.perf_counter() - t0
    stats = [v.stats for v in vars(rn).values() if hasattr(v, "stats") and hasattr(v, "py_func")]
    stats = [(sum(s.cache_hits.values()), sum(s.cache_misses.values())) for s in stats]
    kernels = [s for s in stats if sum(s)]
    hits, misses = sum(h for h, _ in kernels), sum(m for _, m in kernels)
    return seconds, f"{len(kernels)} kernels: {hits} loaded from numba's cache, {misses} compiled"


def _runners(tens, T, K, W, H, torch_budget):
    from nvsgrasp.splat.rasterize_numba import rasterize_numba

    def torch_fn(gaussians, camera):
        return rasterize(gaussians, camera, max_saved_elements=torch_budget)

    def fwd(fn):
        def run():
            with torch.no_grad():
                fn(Gaussians(*tens), RasterCamera(T, K, W, H))
        return run

    def fwd_bwd(fn):
        def run():
            for t in tens:
                t.grad = None
            out = fn(Gaussians(*tens), RasterCamera(T, K, W, H))
            (out.rgb.sum() + out.depth.sum() + out.alpha.sum()).backward()
        return run

    return {("torch", "fwd"): fwd(torch_fn), ("numba", "fwd"): fwd(rasterize_numba),
            ("torch", "fwd+bwd"): fwd_bwd(torch_fn), ("numba", "fwd+bwd"): fwd_bwd(rasterize_numba)}


def _compare(title: str, tens, T, K, W, H, reps: int, torch_budget: int | None) -> None:
    from nvsgrasp.splat.rasterize_numba import rasterize_numba

    print(f"\n## {title}")
    runs = _runners(tens, T, K, W, H, torch_budget)
    wall = {k: [] for k in runs}
    cpu = {k: [] for k in runs}
    for fn in runs.values():  # warm-up (not timed)
        fn()
    for _ in range(reps):  # alternating: each repetition runs all four once
        for key, fn in runs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            fn()
            wall[key].append(time.perf_counter() - t0)
            cpu[key].append(time.process_time() - c0)
    with torch.no_grad():
        a = rasterize(Gaussians(*tens), RasterCamera(T, K, W, H), max_saved_elements=torch_budget)
        b = rasterize_numba(Gaussians(*tens), RasterCamera(T, K, W, H))
    print(f"Gaussians {tens[0].shape[0]:,}, visible {a.projected.index.numel():,}; tile-Gaussian pairs torch {a.pairs:,} "
          f"(8-px tiles), numba {b.pairs:,} (8-px tiles); {reps} alternating repetitions after one warm-up")
    print("pass    | torch median / min ms | numba median / min ms | torch/numba (median, min) | numba CPU ms")
    for part in ("fwd", "fwd+bwd"):
        t, n = wall[("torch", part)], wall[("numba", part)]
        print(f"{part:7s} | {1e3 * statistics.median(t):10.1f} / {1e3 * min(t):8.1f} | "
              f"{1e3 * statistics.median(n):10.1f} / {1e3 * min(n):8.1f} | "
              f"{statistics.median(t) / statistics.median(n):6.1f}x, {min(t) / min(n):6.1f}x | "
              f"{1e3 * statistics.median(cpu[('numba', part)]):.1f}")
    diffs = []
    for name, x, y in (("rgb", a.rgb, b.rgb), ("depth", a.depth, b.depth), ("alpha", a.alpha, b.alpha)):
        d = (x - y).abs()
        diffs.append(f"{name} max {float(d.max()):.1e} (pixels > 1e-4: {int((d > 1e-4).sum())})")
    print("numba vs torch images: " + "; ".join(diffs) + f" of {W * H:,} pixels")


def _scene_large(root: Path):
    from nvsgrasp.data.graspnet import load_scene
    from nvsgrasp.data.synthetic import generate_dataset

    if not (root / "synthetic.json").exists():
        print(f"(generating a 1280x720, 256-view synthetic scene in {root}; once, minutes)", flush=True)
    t0 = time.perf_counter()
    generate_dataset(root, num_scenes=1, seed=0, width=1280, height=720, num_views=256)
    if time.perf_counter() - t0 > 1:
        print(f"(generated in {time.perf_counter() - t0:.0f} s)")
    return load_scene(root, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=11, help="timed repetitions of case (a)")
    ap.add_argument("--reps-large", type=int, default=3, help="timed repetitions of case (b) (the torch side takes seconds)")
    ap.add_argument("--quick", action="store_true", help="3 repetitions of (a), 1 of (b)")
    ap.add_argument("--data", default="/tmp/nvsgrasp-bench-synthetic", help="320x180 synthetic dataset cache folder")
    ap.add_argument("--data-large", default="/tmp/nvsgrasp-bench-synthetic-1280x720",
                    help="1280x720 synthetic dataset cache folder (generated when missing)")
    ap.add_argument("--root", type=Path, default=None, help="existing 1280x720 synthetic dataset root")
    args = ap.parse_args()
    if args.quick:
        args.reps, args.reps_large = 3, 1
    torch.set_num_threads(args.threads)
    print(describe())
    print("note: a shared machine; wall times grow with the load average printed above")
    seconds, what = _first_call_s()
    print(f"numba rasterizer first call (import + JIT compile or cache load, excluded below): {seconds:.1f} s; {what}")

    sc = _dataset(Path(args.data))
    p = _init_from_views(sc, [124, 126, 128, 130], stride=2)
    T, K = torch.tensor(invert(sc.poses[128])), torch.tensor(sc.K)
    _compare("(a) 50,000 Gaussians at 320x180 (views 124/126/128/130, stride 2, rendered at view 128)",
             _tensors(p, 50_000), T, K, sc.width, sc.height, args.reps, None)

    big = _scene_large(args.root or Path(args.data_large))
    p = _init_from_views(big, [128], stride=1)
    extra = _init_from_views(big, [126], stride=1)
    n_top = 1_000_000 - len(p["means"])
    pick = np.sort(np.random.default_rng(0).choice(len(extra["means"]), n_top, replace=False))
    p = concat_params(p, {k: v[pick] for k, v in extra.items()})
    T, K = torch.tensor(invert(big.poses[128])), torch.tensor(big.K)
    budget = saved_elements(SplatConfig())
    _compare(f"(b) {len(p['means']):,} Gaussians at 1280x720 (every valid pixel of view 128 + view 126 to 1 M; "
             f"torch with the fit's backward budget {SplatConfig().fit.backward_memory_mib:g} MiB; torch side "
             f"{args.reps_large} reps only: seconds each)",
             _tensors(p), T, K, big.width, big.height, args.reps_large, budget)
    print(describe())


if __name__ == "__main__":
    main()
