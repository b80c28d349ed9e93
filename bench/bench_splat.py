"""Splat benchmarks: fit quality vs time on the synthetic dataset, rasterizer speed (ours vs dense), scaling.

Run: ``.venv/bin/python -m bench.bench_splat [--section fit|raster|scale|all] [--profile demo]``

Prints figures only (no assertions), with the machine line (bench._machine.describe(), which includes
the load average: on a shared box, wall times inflate with the load; CPU seconds are printed beside
them). Sections:

* ``fit``: the profile's splat config fitted on real views 126/128/130 of synthetic scene 0 (320×180),
  mean PSNR / MS-SSIM / depth L1 over the N = 16 dataset novel views (nvsgrasp.views selection)
  against iterations and fit seconds, then the per-view table and the process's peak RSS.
* ``raster``: forward+backward of our rasterizer vs the dense reference at ~5 k Gaussians, 160×90.
* ``scale``: our forward and forward+backward against the Gaussian count (320×180) and the resolution.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from bench._machine import describe
from nvsgrasp.config import build_config
from nvsgrasp.data.graspnet import load_scene
from nvsgrasp.data.synthetic import generate_dataset
from nvsgrasp.geometry import invert
from nvsgrasp.splat import fit_splat, image_metrics, init_gaussians, render_splat
from nvsgrasp.splat._dense import rasterize_dense
from nvsgrasp.splat.metrics import seen_mask
from nvsgrasp.splat.model import PARAM_KEYS, concat_params
from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
from nvsgrasp.splat.rasterize import rasterize
from nvsgrasp.views import novel_dataset_view_ids, real_view_ids


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _dataset(root: Path):
    generate_dataset(root, num_scenes=1, seed=0, width=320, height=180)
    return load_scene(root, 0)


def _init_from_views(sc, ids, stride, scale=1.0):
    p = None
    for i in ids:
        q = init_gaussians(sc.rgb(i), sc.depth(i), sc.poses[i], sc.K, stride=stride)
        p = q if p is None else concat_params(p, q)
    return p


def _tensors(p, n=None, seed=0, requires_grad=True):
    idx = np.arange(len(p["means"]))
    if n is not None and n < len(idx):
        idx = np.sort(np.random.default_rng(seed).choice(idx, n, replace=False))
    elif n is not None and n > len(idx):
        idx = np.random.default_rng(seed).choice(idx, n, replace=True)
    return [torch.tensor(p[k][idx]).requires_grad_(requires_grad) for k in PARAM_KEYS]


def _time(fn, reps):
    """Median and min wall seconds and median CPU seconds of fn() over reps runs after one warm-up."""
    fn()
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), min(wall), statistics.median(cpu)


def _fwd_bwd(tensors, T, K, W, H, dense=False):
    def run():
        for t in tensors:
            t.grad = None
        if dense:
            img = rasterize_dense(Gaussians(*tensors), RasterCamera(T, K, W, H))
        else:
            out = rasterize(Gaussians(*tensors), RasterCamera(T, K, W, H))
            img = torch.cat([out.rgb, out.depth[..., None], out.alpha[..., None]], -1)
        img.sum().backward()

    return run


def _fwd(tensors, T, K, W, H):
    def run():
        with torch.no_grad():
            rasterize(Gaussians(*tensors), RasterCamera(T, K, W, H))

    return run


def _print_fit_curve(rows: list, h: dict, nid: np.ndarray) -> None:
    """The novel views' figures at each evaluated iteration, the iteration times and the final figures per view."""
    print("iterations | fit s | gaussians | all: PSNR dB | MS-SSIM | depth L1 mm | seen: PSNR dB | depth L1 mm "
          "| seen fraction | rendered fraction")
    for it, n, ms in rows:
        el = 0.0 if it == 0 else float(h["elapsed_s"][it - 1])
        print(
            f"{it:10d} | {el:5.1f} | {n:9d} | {np.mean([m['psnr'] for m in ms]):12.2f} | "
            f"{np.mean([m['ms_ssim'] for m in ms]):7.4f} | {1000 * np.mean([m['depth_l1'] for m in ms]):11.2f} | "
            f"{np.mean([m['psnr_seen'] for m in ms]):13.2f} | {1000 * np.mean([m['depth_l1_seen'] for m in ms]):11.2f} | "
            f"{np.mean([m['seen_fraction'] for m in ms]):13.3f} | {np.mean([m['rendered'] for m in ms]):.3f}"
        )
    it_t = h["iter_time_s"]
    if len(it_t):
        print(f"iteration time: median {np.median(it_t):.3f} s, mean {it_t.mean():.3f} s; "
              f"fit total {h['elapsed_s'][-1]:.1f} s (init {h['init_time_s'][0]:.2f} s); "
              f"Gaussians added per view {h['num_added'].tolist()}")
    print("per novel view (final): view_id | PSNR dB | MS-SSIM | depth L1 mm | seen PSNR dB | seen depth L1 mm | seen fraction")
    for vid, m in zip(nid, rows[-1][2]):
        print(f"{vid:7d} | {m['psnr']:7.2f} | {m['ms_ssim']:7.4f} | {1000 * m['depth_l1']:11.2f} | "
              f"{m['psnr_seen']:12.2f} | {1000 * m['depth_l1_seen']:16.2f} | {m['seen_fraction']:.3f}")


def section_fit(sc, profile: str, every: int, sets: list[str]) -> None:
    cfg = build_config(profile, sets=sets).splat.model_copy(update={"device": "cpu"})
    vc = build_config(profile, sets=sets).views.model_copy(update={"num_novel": 16})
    rid = real_view_ids(sc.num_views, vc)
    nid = novel_dataset_view_ids(sc.poses, rid, vc)
    print(f"\n## fit ({profile} profile splat config): {cfg.model_dump()}")
    print(f"real views {rid.tolist()}, novel views (dataset, with GT) {nid.tolist()}")
    rgbs = np.stack([sc.rgb(i) for i in rid])
    deps = np.stack([sc.depth(i) for i in rid])
    n_rgb = [sc.rgb(i) for i in nid]
    n_dep = [sc.depth(i) for i in nid]
    # "seen": GT pixels whose surface point some real view observes (metrics.seen_mask; GT geometry
    # only): pixels no real view sees cannot be fitted, they cap the all-pixel figures.
    n_seen = [seen_mask(n_dep[j], sc.poses[v], sc.K, deps, sc.poses[rid]) for j, v in enumerate(nid)]
    # The all-pixel figures a render would score that is exact on every seen pixel and black / depth 0
    # on the others (what a fit that never extrapolates tops out at).
    caps = [image_metrics(n_rgb[j] * n_seen[j][..., None], n_dep[j] * n_seen[j], n_rgb[j], n_dep[j])
            for j in range(len(nid))]
    print(f"seen fraction of the novel views' GT pixels: {np.mean([s[d > 0].mean() for s, d in zip(n_seen, n_dep)]):.3f}; "
          f"all-pixel figures of a render exact on seen pixels, empty elsewhere: PSNR "
          f"{np.mean([c['psnr'] for c in caps]):.2f} dB, depth L1 {1000 * np.mean([c['depth_l1'] for c in caps]):.2f} mm")
    rows = []

    def evaluate(params):
        r = render_splat(params, sc.poses[nid], sc.K, sc.width, sc.height, cfg)
        out = []
        for j in range(len(nid)):
            m = image_metrics(r.rgb[j], r.depth[j], n_rgb[j], n_dep[j], seen=n_seen[j])
            m["rendered"] = float((r.valid[j] & (n_dep[j] > 0)).sum() / max((n_dep[j] > 0).sum(), 1))
            out.append(m)
        return out

    def cb(it, params):
        ms = evaluate(params)
        rows.append((it, len(params["means"]), ms))

    t0, c0 = time.perf_counter(), time.process_time()
    fit = fit_splat(rgbs, deps, sc.poses[rid], sc.K, cfg, callback=cb, callback_every=every)
    print(f"(wall incl. evaluation {time.perf_counter() - t0:.1f} s, process CPU {time.process_time() - c0:.1f} s)")
    _print_fit_curve(rows, fit.history, nid)
    print(f"peak RSS of this process after the fit: {_peak_rss_mb():.0f} MB")
    print(describe())


def section_raster(sc, reps: int) -> None:
    print("\n## rasterizer vs dense reference: 160x90, Gaussians from views 126/128/130 at stride 6 (σ2D ≈ 3 px)")
    p = _init_from_views(sc, [126, 128, 130], stride=6)
    W, H = 160, 90
    K = sc.K.copy()
    K[:2] *= 0.5
    K[0, 2] = (sc.K[0, 2] + 0.5) * 0.5 - 0.5
    K[1, 2] = (sc.K[1, 2] + 0.5) * 0.5 - 0.5
    Kt = torch.tensor(K)
    T = torch.tensor(invert(sc.poses[128]))
    tens = _tensors(p)
    print(f"Gaussians: {len(p['means'])}")
    ours = _time(_fwd_bwd(tens, T, Kt, W, H), reps)
    dense = _time(_fwd_bwd(tens, T, Kt, W, H, dense=True), max(1, reps // 5))
    print(f"ours  fwd+bwd: median {ours[0] * 1000:.1f} ms (min {ours[1] * 1000:.1f}), CPU {ours[2] * 1000:.1f} ms")
    print(f"dense fwd+bwd: median {dense[0] * 1000:.1f} ms (min {dense[1] * 1000:.1f}), CPU {dense[2] * 1000:.1f} ms")
    print(f"speed-up (median wall): {dense[0] / ours[0]:.0f}x; (CPU): {dense[2] / ours[2]:.0f}x")
    print(describe())


def section_scale(sc, reps: int) -> None:
    print("\n## scaling: Gaussians from views 124/126/128/130 at stride 1 (subsampled / resampled to N)")
    p = _init_from_views(sc, [124, 126, 128, 130], stride=2)
    p1 = _init_from_views(sc, [124, 126, 128, 130], stride=1)
    T = torch.tensor(invert(sc.poses[128]))
    print("N | W x H | pairs | dense elems | fwd ms (median/min) | fwd+bwd ms (median/min) | fwd+bwd CPU ms")
    cases = [(p, n, 320, 180) for n in (10_000, 25_000, 50_000)] + [(p1, 100_000, 320, 180)]
    cases += [(p, 50_000, 160, 90), (p, 50_000, 640, 360)]
    for src, n, W, H in cases:
        s = W / sc.width
        K = sc.K.copy()
        K[:2] *= s
        K[0, 2] = (sc.K[0, 2] + 0.5) * s - 0.5
        K[1, 2] = (sc.K[1, 2] + 0.5) * s - 0.5
        Kt = torch.tensor(K)
        tens = _tensors(src, n)
        with torch.no_grad():
            o = rasterize(Gaussians(*tens), RasterCamera(T, Kt, W, H))
        f = _time(_fwd(tens, T, Kt, W, H), reps)
        fb = _time(_fwd_bwd(tens, T, Kt, W, H), reps)
        print(f"{n} | {W}x{H} | {o.pairs} | {o.elements} | {f[0] * 1000:.0f}/{f[1] * 1000:.0f} | "
              f"{fb[0] * 1000:.0f}/{fb[1] * 1000:.0f} | {fb[2] * 1000:.0f}")
    print("(N = 50000 at 320x180 is the issue's target size; stride-2 Gaussians, σ2D ≈ 2 px at 320x180)")
    print(describe())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--section", choices=["fit", "raster", "scale", "all"], default="all")
    ap.add_argument("--profile", default="demo", help="config profile whose splat settings the fit uses")
    ap.add_argument("--data", default="/tmp/nvsgrasp-bench-synthetic", help="synthetic dataset cache folder")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override section.field=value")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=7, help="timed repetitions per rasterizer figure")
    ap.add_argument("--every", type=int, default=25, help="evaluate the novel views every this many iterations")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(describe())
    print("note: a shared machine; wall times grow with the load average printed above")
    sc = _dataset(Path(args.data))
    if args.section in ("fit", "all"):
        section_fit(sc, args.profile, args.every, args.sets)
    if args.section in ("raster", "all"):
        section_raster(sc, args.reps)
    if args.section in ("scale", "all"):
        section_scale(sc, args.reps)


if __name__ == "__main__":
    main()
