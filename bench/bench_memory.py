"""Peak memory (RSS) of detection on a 5 M-point cloud and of a splat fit + render at 1280x720.

Run: ``.venv/bin/python -m bench.bench_memory [--section detect|splat|raster|all] [--points N]
[--detectors NAME ...] [--iterations N] [--render-views N] [--root DIR]``.

* ``detect``: writes a cloud of ``--points`` points (default 5,000,000; half a 0.6 m x 0.6 m plane at
  z = 0, half the five open faces of a 6 x 6 x 10 cm box standing on it, float64 as numpy makes it)
  and runs ``nvsgrasp detect --cloud FILE.npy --out g.parquet --detector NAME`` once per detector,
  each in its own process; prints that process' peak RSS (``os.wait4``'s ``ru_maxrss``), its wall
  time, its grasp count and the lines it printed about subsampling.
* ``splat``: fits the splat to the real views of a 1280x720 synthetic scene with the paper profile's
  SplatConfig but only ``--iterations`` iterations (a full 300-iteration fit at this size takes
  hours on a CPU), then renders ``--render-views`` novel views, in a child process; prints its peak
  RSS and the peak after each phase. ``--root`` reuses a dataset made by ``nvsgrasp synth --out DIR
  --scenes 1 --width 1280 --height 720 --views 256``; without it one is generated (minutes).
* ``raster``: what one fit iteration's memory grows with: view 128 of the same scene at 1/4, 1/2
  and full resolution (every 4th / 2nd pixel, intrinsics scaled to match), one Gaussian per valid
  pixel (the paper profile's first view), one forward + backward of the torch rasterizer, each
  size in its own process; prints Gaussians, tile-Gaussian pairs, composited elements, peak RSS.

Every figure comes with the machine line (bench/_machine.py): cores, memory, load average.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench._machine import describe

REPO = Path(__file__).resolve().parents[1]


def make_cloud(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float64: n/2 points uniform on a 0.6 m square at z = 0, n/2 on a 6 x 6 x 10 cm box's open faces."""
    rng = np.random.default_rng(seed)
    n_plane = n // 2
    n_box = n - n_plane
    plane = np.c_[rng.uniform(-0.3, 0.3, (n_plane, 2)), np.zeros(n_plane)]
    # Box [-0.03, 0.03]² x [0, 0.1]: four 6 x 10 cm sides and the 6 x 6 cm top, by area.
    areas = np.array([0.06 * 0.1] * 4 + [0.06 * 0.06])
    face = rng.choice(5, size=n_box, p=areas / areas.sum())
    u = rng.uniform(-0.03, 0.03, n_box)
    v = rng.uniform(0.0, 0.1, n_box)
    box = np.empty((n_box, 3))
    for f, (axis, side) in enumerate([(0, -1), (0, 1), (1, -1), (1, 1)]):
        m = face == f
        box[m, axis] = side * 0.03
        box[m, 1 - axis] = u[m]
        box[m, 2] = v[m]
    top = face == 4
    box[top] = np.c_[u[top], rng.uniform(-0.03, 0.03, int(top.sum())), np.full(int(top.sum()), 0.1)]
    return np.concatenate([plane, box])


def run_measured(cmd: list[str], env: dict | None = None) -> tuple[int, float, float, str]:
    """Run ``cmd``; (exit status, peak RSS in MiB of that process (its largest waited-for child if bigger), wall s, output)."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile(mode="w+") as out:
        p = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=REPO)
        _, status, usage = os.wait4(p.pid, 0)
        p.returncode = os.waitstatus_to_exitcode(status)
        wall = time.perf_counter() - t0
        out.seek(0)
        text = out.read()
    return p.returncode, usage.ru_maxrss / 1024.0, wall, text  # ru_maxrss is in KiB on Linux


def section_detect(points: int, detectors: list[str]) -> None:
    exe = Path(sys.executable).with_name("nvsgrasp")
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as tmp:
        cloud = Path(tmp) / "cloud.npy"
        np.save(cloud, make_cloud(points))
        print(f"\n## detect: {points:,}-point cloud ({cloud.stat().st_size / 2**20:.0f} MiB float64 .npy; half a "
              "0.6 m x 0.6 m plane at z = 0, half a 6 x 6 x 10 cm box on it)")
        for det in detectors:
            cmd = [str(exe), "detect", "--cloud", str(cloud), "--out", str(Path(tmp) / f"{det}.parquet"),
                   "--detector", det]
            print(f"$ nvsgrasp detect --cloud cloud.npy --out {det}.parquet --detector {det}")
            print(f"  load avg before {_load()}")
            rc, rss, wall, text = run_measured(cmd)
            said = [ln.strip() for ln in text.splitlines() if "subsampled" in ln or "Error" in ln]
            last = [ln for ln in text.splitlines() if ln.strip()][-1:] or [""]
            print(f"  {det}: exit {rc}, peak RSS {rss:,.0f} MiB, wall {wall:.1f} s; {last[0].strip()}")
            for ln in said:
                print(f"    said: {ln}")


def _load() -> str:
    return "/".join(f"{x:.2f}" for x in os.getloadavg())


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child_splat(root: Path, iterations: int, render_views: int, backward_mib: float | None = None) -> None:
    """The measured child: load the real views, fit (paper profile, ``iterations``), render novel views.

    ``backward_mib``: ``splat.fit.backward_memory_mib`` (None: the profile's).
    """
    import torch

    from nvsgrasp.config import build_config
    from nvsgrasp.data.graspnet import load_scene
    from nvsgrasp.splat import fit_splat, render_splat
    from nvsgrasp.views import novel_dataset_view_ids, real_view_ids

    torch.set_num_threads(2)
    sets = [f"splat.fit.iterations={iterations}", "splat.device=cpu"]
    if backward_mib is not None:
        sets.append(f"splat.fit.backward_memory_mib={backward_mib}")
    cfg_all = build_config("paper", sets=sets)
    cfg = cfg_all.splat
    sc = load_scene(root, 0)
    rid = real_view_ids(sc.num_views, cfg_all.views)
    nid = novel_dataset_view_ids(sc.poses, rid, cfg_all.views)[:render_views]
    rgbs = np.stack([sc.rgb(i) for i in rid])
    deps = np.stack([sc.depth(i) for i in rid])
    print(f"scene {sc.width}x{sc.height}, real views {rid.tolist()}, novel views rendered {nid.tolist()}")
    print(f"splat config (paper profile, iterations={iterations}, backward_memory_mib={cfg.fit.backward_memory_mib:g}): "
          f"mapping={cfg.fit.mapping}, "
          f"init_stride={cfg.fit.init_stride}, densify={cfg.fit.densify}, backend={cfg.backend}")
    print(f"peak RSS after loading the views: {_rss_mb():,.0f} MiB", flush=True)
    t0 = time.perf_counter()
    fit = fit_splat(rgbs, deps, sc.poses[rid], sc.K, cfg)
    h = fit.history
    print(f"fit: {iterations} iterations in {time.perf_counter() - t0:.1f} s (init {h['init_time_s'][0]:.1f} s, "
          f"per iteration {', '.join(f'{t:.1f}' for t in h['iter_time_s'])} s); Gaussians added per view "
          f"{h['num_added'].tolist()}, {len(fit.params['means']):,} at the end")
    print(f"peak RSS after the fit: {_rss_mb():,.0f} MiB", flush=True)
    t0 = time.perf_counter()
    r = render_splat(fit.params, sc.poses[nid], sc.K, sc.width, sc.height, cfg)
    print(f"render: {len(nid)} views in {time.perf_counter() - t0:.1f} s, rgb {r.rgb.shape}")
    print(f"peak RSS after the render: {_rss_mb():,.0f} MiB", flush=True)


def child_raster(root: Path, step: int, backward_mib: float | None) -> None:
    """The measured child: one forward + backward at view 128, every ``step``-th pixel.

    ``backward_mib``: the rasterizer's backward memory budget (``splat.fit.backward_memory_mib``); None = keep all.
    """
    import torch

    from nvsgrasp.config import build_config
    from nvsgrasp.data.graspnet import load_scene
    from nvsgrasp.geometry import invert
    from nvsgrasp.splat import init_gaussians
    from nvsgrasp.splat.model import PARAM_KEYS
    from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
    from nvsgrasp.splat.rasterize import rasterize
    from nvsgrasp.splat.render import saved_elements

    torch.set_num_threads(2)
    sets = [] if backward_mib is None else [f"splat.fit.backward_memory_mib={backward_mib}"]
    cfg = build_config("paper", sets=sets).splat
    sc = load_scene(root, 0)
    v = 128
    rgb, depth = sc.rgb(v)[::step, ::step], sc.depth(v)[::step, ::step]
    K = sc.K.copy()
    K[:2] /= step  # pixel (i, j) of the small image is pixel (step·i, step·j) of the full one
    H, W = depth.shape
    p = init_gaussians(rgb, depth, sc.poses[v], K, 1, None, cfg.fit.isotropic, cfg.fit.init_scale_stride)
    t = {k: torch.as_tensor(p[k]).requires_grad_(True) for k in PARAM_KEYS}
    base = _rss_mb()
    t0 = time.perf_counter()
    budget = None if backward_mib is None else saved_elements(cfg)
    out = rasterize(Gaussians.of(t), RasterCamera(torch.as_tensor(invert(sc.poses[v])), torch.as_tensor(K), W, H,
                                                  near=cfg.near_m), tile=cfg.tile_size, max_saved_elements=budget)
    gt = torch.as_tensor(rgb).float() / 255
    loss = (out.rgb - gt).abs().mean() + (out.depth - torch.as_tensor(depth)).abs().mean()
    loss.backward()
    kept = "all kept" if backward_mib is None else f"backward budget {backward_mib:g} MiB"
    print(f"{W}x{H} ({kept}): {len(p['means']):,} Gaussians, {out.pairs:,} tile-Gaussian pairs, {out.elements:,} composited "
          f"elements; fwd+bwd {time.perf_counter() - t0:.1f} s; peak RSS {_rss_mb():,.0f} MiB "
          f"({base:,.0f} MiB before the pass)")


def _dataset(root: Path | None) -> tuple[Path, tempfile.TemporaryDirectory | None]:
    if root is not None:
        return root, None
    from nvsgrasp.data.synthetic import generate_dataset

    tmp = tempfile.TemporaryDirectory(prefix="bench-memory-splat-")
    t0 = time.perf_counter()
    generate_dataset(tmp.name, num_scenes=1, seed=0, width=1280, height=720, num_views=256)
    print(f"(generated a 1280x720, 256-view synthetic scene in {time.perf_counter() - t0:.0f} s)")
    return Path(tmp.name), tmp


def section_raster(root: Path, budgets: list[str]) -> None:
    print("\n## rasterizer at view 128, one Gaussian per valid pixel, one forward + backward per size and budget")
    for step in (4, 2, 1):
        for mib in budgets:  # side by side, one child process each
            print(f"  load avg before {_load()}")
            cmd = [sys.executable, "-m", "bench.bench_memory", "--child-raster", str(root), "--step", str(step),
                   "--backward-mib", mib]
            rc, rss, wall, text = run_measured(cmd)
            for ln in text.splitlines():
                print(f"  {ln}")
            print(f"  child (1/{step} resolution, budget {mib}): exit {rc}, peak RSS {rss:,.0f} MiB, wall {wall:.1f} s")


def section_splat(root: Path, iterations: int, render_views: int, budgets: list[str]) -> None:
    print(f"\n## splat at 1280x720: fit {iterations} iterations (paper profile otherwise) + render {render_views} views")
    for mib in budgets:  # 'profile': the paper profile's splat.fit.backward_memory_mib
        print(f"  load avg before {_load()}")
        cmd = [sys.executable, "-m", "bench.bench_memory", "--child-splat", str(root),
               "--iterations", str(iterations), "--render-views", str(render_views), "--backward-mib", mib]
        rc, rss, wall, text = run_measured(cmd)
        for ln in text.splitlines():
            print(f"  {ln}")
        print(f"  splat child (backward budget {mib}): exit {rc}, peak RSS {rss:,.0f} MiB, wall {wall:.1f} s")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--section", choices=["detect", "splat", "raster", "all"], default="all")
    ap.add_argument("--points", type=int, default=5_000_000)
    ap.add_argument("--detectors", nargs="+", default=["contact_graspnet", "antipodal"])
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--render-views", type=int, default=3)
    ap.add_argument("--root", type=Path, default=None, help="existing 1280x720 synthetic dataset root")
    ap.add_argument("--child-splat", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-raster", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--step", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--backward-mib", nargs="+", default=["none", "1024", "256"],
                    help="backward memory budgets to compare, MiB ('none': keep all in the raster section, "
                         "the profile's setting in the splat section)")
    args = ap.parse_args(argv)
    if args.child_splat is not None:
        mib = args.backward_mib[0]
        child_splat(args.child_splat, args.iterations, args.render_views,
                    None if mib in ("none", "profile") else float(mib))
        return
    if args.child_raster is not None:
        mib = args.backward_mib[0]
        child_raster(args.child_raster, args.step, None if mib == "none" else float(mib))
        return
    print(describe())
    if args.section in ("detect", "all"):
        section_detect(args.points, args.detectors)
    if args.section in ("splat", "raster", "all"):
        root, tmp = _dataset(args.root)
        if args.section in ("splat", "all"):
            section_splat(root, args.iterations, args.render_views,
                          ["profile" if m == "none" else m for m in args.backward_mib])
        if args.section in ("raster", "all"):
            section_raster(root, args.backward_mib)
        if tmp is not None:
            tmp.cleanup()
    print(describe())


if __name__ == "__main__":
    main()
