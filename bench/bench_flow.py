"""Wall time of the nvs-grasp flow per stage and in total, fresh and fully cached.

    .venv/bin/python -m bench.bench_flow [--profile demo] [--num-scenes 3] [--artifacts DIR] [--keep]

Runs the flow in-process twice on the same (by default temporary) artifact root: first fresh
(dataset generation included, in the ``dataset`` row), then again with every artifact cached.
Per stage it prints the summed run time of that stage's Prefect task runs over all scenes (from
the Prefect API; tasks of different scenes overlap, so the rows add up to more than the wall
time when ``run.max_scenes_in_flight`` > 1), and the flow's wall time. Targets (ours; docs/flow.md, end of
Tests): the demo ≤ 5 min on 2 cores, a fully cached rerun ≤ 10 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from collections import defaultdict

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

from bench._machine import describe
from nvsgrasp.config import PROFILES
from tasks.graph import STAGES

STAGE_ORDER = ["dataset", *(s.name for s in STAGES), "reduce"]  # task names, in the declared graph's order


def _task_times(flow_run_id) -> dict[str, tuple[int, float]]:
    """Task name -> (runs, summed run time s) of one flow run, from the Prefect API."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    runs: list = []
    with get_client(sync_client=True) as client:
        while True:  # the API pages at 200 task runs
            page = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])),
                                         limit=200, offset=len(runs))
            runs += page
            if len(page) < 200:
                break
    out: dict[str, list] = defaultdict(lambda: [0, 0.0])
    for tr in runs:
        name = tr.name.split("-")[0]  # run names are <stage>[-<branch>]-<scene>
        out[name][0] += 1
        out[name][1] += tr.total_run_time.total_seconds() if tr.total_run_time else 0.0
    return {k: (v[0], v[1]) for k, v in out.items()}


def _one(label: str, kwargs: dict) -> tuple[float, dict, dict]:
    from flows.nvs_grasp import nvs_grasp

    t0 = time.perf_counter()
    state = nvs_grasp(**kwargs, return_state=True)
    wall = time.perf_counter() - t0
    result = state.result(raise_on_failure=False)
    times = _task_times(state.state_details.flow_run_id)
    failed = {s: e["error"] for s, e in result["scenes"].items() if e["status"] == "failed"} if isinstance(result, dict) else {}
    print(f"{label}: state {state.name}, wall {wall:.1f} s" + (f", failed scenes: {failed}" if failed else ""))
    return wall, times, result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--profile", default="demo", choices=list(PROFILES))
    p.add_argument("--num-scenes", type=int, default=None, help="default: the profile's synthetic_scenes")
    p.add_argument("--dataset", default="synthetic")
    p.add_argument("--artifacts", default=None, help="artifact root (default: a temporary folder, removed after)")
    p.add_argument("--keep", action="store_true", help="keep the temporary artifact root")
    args = p.parse_args()

    root = args.artifacts or tempfile.mkdtemp(prefix="bench-flow-")
    kwargs = {"dataset": args.dataset, "num_scenes": args.num_scenes, "profile": args.profile, "artifacts": root}
    print(describe())
    print(f"profile {args.profile}, dataset {args.dataset}, scenes {args.num_scenes or 'profile default'}, root {root}")
    try:
        fresh_wall, fresh, result = _one("fresh", kwargs)
        cached_wall, cached, _ = _one("cached", kwargs)
    finally:
        if not args.artifacts and not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    names = [n for n in STAGE_ORDER if n in fresh or n in cached] + sorted(set(fresh) - set(STAGE_ORDER))
    print(f"{'stage':<8} {'tasks':>5} {'fresh s':>9} {'cached s':>9}")
    for n in names:
        k, f = fresh.get(n, (0, 0.0))
        _, c = cached.get(n, (0, 0.0))
        print(f"{n:<8} {k:>5} {f:>9.2f} {c:>9.2f}")
    print(f"{'flow wall':<14} {fresh_wall:>9.2f} {cached_wall:>9.2f}   (fresh includes starting Prefect's temporary server)")
    print(f"scenes: {len(result['scenes']) if isinstance(result, dict) else '?'}; "
          f"targets: fresh <= 300 s, cached <= 10 s")


if __name__ == "__main__":
    main()
