"""Detection speed: contact_graspnet per 20 k-point view (with a phase breakdown), the ball query's
two implementations side by side, and antipodal.

Run: ``.venv/bin/python -m bench.bench_detect [--repeats N] [--threads T]``. Prints figures and the
machine line (with its load average: on a shared box, medians under load are far above the best).
Targets (ours; docs/detect.md, Speed): contact_graspnet <= 0.8 s per view on 2 threads; antipodal <= 0.2 s
per view.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench._machine import describe


def _synthetic_view_cloud(detector: str, num_points: int):
    from nvsgrasp.config import DetectConfig
    from nvsgrasp.data.graspnet import load_scene
    from nvsgrasp.data.synthetic import generate_dataset
    from nvsgrasp.detect import prepare_view_cloud

    root = Path(tempfile.mkdtemp(prefix="bench-detect-"))
    generate_dataset(root, num_scenes=1, seed=0, width=640, height=360, num_views=16)
    sc = load_scene(root, 0)
    cfg = DetectConfig(detector=detector, num_points=num_points, device="cpu")
    return prepare_view_cloud(sc.rgb(0), sc.depth(0), sc.K, sc.poses[0], cfg), cfg


def bench_contact_graspnet(repeats: int) -> None:
    from nvsgrasp.detect import get_detector
    from nvsgrasp.detect.contact_graspnet import load_model
    from nvsgrasp.detect.weights import load_sample, sample_paths

    t0 = time.perf_counter()
    _, fast = load_model("cpu")
    print(f"contact_graspnet: weight load + fold {time.perf_counter() - t0:.2f} s")
    clouds = {"bundled sample 002330": load_sample(sample_paths()[0])["points"][0]}
    (pts, cols), cfg = _synthetic_view_cloud("contact_graspnet", 20000)
    clouds["synthetic view 0 (640x360)"] = pts - pts.mean(0)
    for name, cloud in clouds.items():
        x = torch.from_numpy(np.ascontiguousarray(cloud, np.float32))
        fast(x, rng=np.random.default_rng(0))  # warm-up
        walls, cpus, phases = [], [], []
        for r in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            raw = fast(x, rng=np.random.default_rng(r))
            walls.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c)
            phases.append(raw.timings)
        best = int(np.argmin(walls))
        brk = ", ".join(f"{k} {v:.3f}" for k, v in phases[best].items())
        # CPU seconds (all threads summed) are less sensitive to other jobs on a shared box than wall time.
        print(f"contact_graspnet network, {name}, {len(cloud)} points: wall best {min(walls):.3f} s, "
              f"median {statistics.median(walls):.3f} s over {repeats}; process CPU best {min(cpus):.3f} s; "
              f"best run (wall): {brk} s")
    det = get_detector("contact_graspnet")
    walls, gs = _time_detect(det, pts, cols, cfg, repeats)
    print(f"contact_graspnet detect() incl. conversion + width re-estimation, synthetic view: best "
          f"{min(walls):.3f} s, median {statistics.median(walls):.3f} s, {len(gs)} grasps")


def _time_detect(det, pts, cols, cfg, repeats: int):
    """Wall seconds of ``repeats`` detect() calls after one warm-up, and the last result."""
    det.detect(pts, cols, cfg)
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        gs = det.detect(pts, cols, cfg)
        walls.append(time.perf_counter() - t)
    return walls, gs


def bench_ball_query(repeats: int) -> None:
    """One network pass with the ball query's torch ops (the CUDA path) and with its compiled CPU
    kernel, alternated on the same clouds (a 4,096-point cloud as the smoke profile's, the 20,000
    points of a synthetic view), the same seed: CPU seconds per pass, and whether every head agrees."""
    from nvsgrasp.detect import pointnet2
    from nvsgrasp.detect.contact_graspnet import load_model

    _, fast = load_model("cpu")
    (pts, _), _ = _synthetic_view_cloud("contact_graspnet", 20000)
    rng = np.random.default_rng(0)
    variants = {"torch ops": pointnet2._first_in_ball_torch, "compiled": pointnet2._first_in_ball_numba}
    compiled = pointnet2._first_in_ball_numba
    for n in (4096, 20000):
        x = torch.from_numpy(np.ascontiguousarray(pts[rng.choice(len(pts), n, replace=False)] - pts.mean(0), np.float32))
        cpus: dict[str, list[float]] = {k: [] for k in variants}
        heads = {}
        for r in range(repeats + 1):  # the first round warms both up
            for name, impl in variants.items():
                pointnet2._first_in_ball_numba = impl  # what ball_query calls on a CPU tensor
                try:
                    c = time.process_time()
                    raw = fast(x, rng=np.random.default_rng(0))
                    if r:
                        cpus[name].append(time.process_time() - c)
                finally:
                    pointnet2._first_in_ball_numba = compiled
                heads[name] = [np.asarray(v) for v in vars(raw).values() if isinstance(v, torch.Tensor)]
        same = all(np.array_equal(a, b) for a, b in zip(*heads.values(), strict=True))
        print(f"ball query, network pass on {n} points: " + "; ".join(
            f"{k} CPU median {statistics.median(v):.3f} s (best {min(v):.3f})" for k, v in cpus.items())
            + f"; every head identical: {same}")


def bench_antipodal(repeats: int) -> None:
    from nvsgrasp.detect import get_detector

    (pts, cols), cfg = _synthetic_view_cloud("antipodal", 20000)
    det = get_detector("antipodal")
    walls, gs = _time_detect(det, pts, cols, cfg, repeats)
    print(f"antipodal detect(), synthetic view 0, {len(pts)} points: best {min(walls):.3f} s, "
          f"median {statistics.median(walls):.3f} s over {repeats}, {len(gs)} grasps")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(describe())
    bench_contact_graspnet(args.repeats)
    bench_ball_query(args.repeats)
    bench_antipodal(args.repeats)
    print(describe())


if __name__ == "__main__":
    main()
