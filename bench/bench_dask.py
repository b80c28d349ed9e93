"""Scenes per hour on a Dask cluster of 1 and 2 worker processes, beside the threads runner.

    .venv/bin/python -m bench.bench_dask [--quick] [--num-scenes N] [--profile smoke] [--runners threads,dask-1,dask-2]

One synthetic dataset is generated first (not timed); then, per runner, a fresh artifact root and
one in-process run (flows.nvs_grasp.run_pipeline) against one temporary Prefect server:
``threads`` (ThreadPoolTaskRunner, ``run.max_scenes_in_flight`` 2), ``dask-1`` / ``dask-2`` (a
``distributed.LocalCluster`` of 1 or 2 worker processes, 1 thread each, started before the clock;
its workers' first imports, detector weights and compiled kernels are inside the time, as on a
fresh cluster). Per runner: wall time, scenes per hour, and the mean compute time per scene of
each stage from the manifests (``duration_s``), which shows the per-process warm-up. ``--quick``: 2
scenes. The machine line (bench/_machine.py) is printed before and after: on a shared machine the
figures mean little without it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

from bench._machine import describe
from nvsgrasp.config import PROFILES

STAGES = ("load", "views", "splat", "render", "detect", "post", "eval")


def _stage_means(root: Path, n_scenes: int) -> dict[str, float]:
    """Stage -> summed compute time per scene (s) over the artifacts under ``root``."""
    tot: dict[str, float] = defaultdict(float)
    for m in root.glob("scenes/*/*/*/manifest.json"):
        doc = json.loads(m.read_text())
        tot[doc["stage"].split("-")[0]] += doc.get("duration_s") or 0.0
    return {s: tot[s] / n_scenes for s in STAGES if s in tot}


def _one(runner: str, dataset: str, n: int, profile: str, tmp: Path) -> dict:
    import logging

    import distributed

    from flows.nvs_grasp import run_pipeline

    root = tmp / runner
    cfg: dict = {"run": {"task_runner": "threads", "max_scenes_in_flight": 2}}
    cluster = None
    t_cluster = 0.0
    if runner.startswith("dask-"):
        t0 = time.perf_counter()
        cluster = distributed.LocalCluster(processes=True, n_workers=int(runner.split("-")[1]), threads_per_worker=1,
                                           dashboard_address=None, host="127.0.0.1", silence_logs=logging.WARNING)
        t_cluster = time.perf_counter() - t0
        cfg = {"run": {"task_runner": "dask", "dask_address": cluster.scheduler_address,
                       "max_scenes_in_flight": 2}}
    try:
        t0 = time.perf_counter()
        result = run_pipeline(dataset=dataset, num_scenes=n, profile=profile, config=cfg, artifacts=str(root))
        wall = time.perf_counter() - t0
    finally:
        if cluster is not None:
            cluster.close()
    done = sum(e["status"] == "completed" for e in result["scenes"].values())
    return {"runner": runner, "wall": wall, "cluster": t_cluster, "done": done, "stages": _stage_means(root, n)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="2 scenes (default 4)")
    p.add_argument("--num-scenes", type=int, default=None)
    p.add_argument("--profile", default="smoke", choices=list(PROFILES))
    p.add_argument("--runners", default="threads,dask-1,dask-2")
    args = p.parse_args()
    n = args.num_scenes or (2 if args.quick else 4)
    runners = [r.strip() for r in args.runners.split(",") if r.strip()]

    from flows.prefect_server import prefect_api
    from nvsgrasp.config import build_config
    from nvsgrasp.data.synthetic import generate_dataset

    print(describe())
    tmp = Path(tempfile.mkdtemp(prefix="bench-dask-"))
    try:
        ds = build_config(args.profile).dataset
        dataset = tmp / "dataset"
        generate_dataset(dataset, num_scenes=n, seed=ds.synthetic_seed, width=ds.synthetic_width,
                         height=ds.synthetic_height, num_views=ds.synthetic_views, depth_noise=ds.synthetic_depth_noise)
        print(f"profile {args.profile}, {n} synthetic scenes at {ds.synthetic_width}x{ds.synthetic_height}, "
              f"run.torch_threads 1, {os.cpu_count()} cores")
        rows = []
        with prefect_api():
            for r in runners:
                rows.append(_one(r, str(dataset), n, args.profile, tmp))
                x = rows[-1]
                print(f"  {r}: {x['done']}/{n} scenes in {x['wall']:.1f} s"
                      + (f" (cluster start {x['cluster']:.1f} s, not counted)" if x["cluster"] else ""), flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"{'runner':<8} {'wall s':>7} {'scenes/h':>9}   " + " ".join(f"{s:>7}" for s in STAGES) + "   (s of compute per scene)")
    for x in rows:
        print(f"{x['runner']:<8} {x['wall']:>7.1f} {3600 * x['done'] / x['wall']:>9.0f}   "
              + " ".join(f"{x['stages'].get(s, 0.0):>7.2f}" for s in STAGES))
    print(describe())


if __name__ == "__main__":
    main()
