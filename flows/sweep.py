"""The ``nvs-grasp-sweep`` flow: the nvs-grasp stage graph at every point of a grid of M real views,
N novel views and view strategies, on each scene, with one artifact store (docs/sweep.md).

Every grid point of a scene is one work item of the nvs-grasp scheduler (flows.nvs_grasp): its
config is the sweep's with ``views.num_real``, ``views.num_novel`` and ``views.novel_strategy`` set.
The store shares what the points have in common: the splat depends on the real views only (tasks.graph),
so one fit per (scene, M) serves every N and strategy, and each view's detections are their own
artifact (tasks.stages.DETECT_VIEW), reused wherever the same image recurs. Before starting, the
flow prints how many fits, renders, detections and evaluations the grid needs and how many are
cached (tasks.plan). The points of one (scene, M) run one after another, the first alone, so that
none of them computes the fit or a shared view twice; up to ``run.max_scenes_in_flight`` such chains
run at once. A failing point is recorded with its error; the others go on.

Run it in process with :func:`run_sweep` (``nvsgrasp sweep``) or through the deployment
``nvs-grasp-sweep/local`` in deployment.yaml.
"""

from __future__ import annotations

import contextlib
import os
from datetime import UTC, datetime
from typing import Any

from prefect import flow
from prefect.artifacts import create_table_artifact
from prefect.states import Completed

from flows import progress
from flows.nvs_grasp import check_inputs, prepare_scenes, run_in_process
from flows.runners import check_cluster, make_task_runner
from flows.scheduler import Scheduler, all_branches, out_of_space
from nvsgrasp.config import ProfileName, build_config, config_to_dict, merge_overrides
from storage.sweeps import make_sweep_key, write_sweep
from tasks.common import logger
from tasks.plan import Planned, computed_since, fingerprint_of, item_keys, plan_counts, plan_text
from tasks.stages import DETECT_VIEW
from tasks.sweep_reduce import sweep_reduce_task


class SweepFailed(RuntimeError):
    """No grid point of the sweep finished on any scene; ``result`` holds sweep.json's content."""

    def __init__(self, message: str, result: dict | None = None) -> None:
        super().__init__(message)
        self.result = result


def _item(scene: str, label: str) -> str:
    return f"{scene} · {label}"


@flow(name="nvs-grasp-sweep", log_prints=True)
def nvs_grasp_sweep(
    dataset: str = "synthetic",
    scenes: list[int] | None = None,
    num_scenes: int | None = None,
    profile: ProfileName = "demo",
    config: dict[str, Any] | None = None,
    grid: dict[str, list[Any]] | str = "demo",
    camera_move_s: float = 2.0,
    branch: str = "nms",
    artifacts: str = "./artifacts",
) -> dict:
    """The stage graph at every grid point (M, N, strategy) on each scene, then the sweep's report.

    Args:
        dataset, scenes, num_scenes, profile, config, artifacts: as the nvs-grasp flow's.
        grid: ``demo`` (M ∈ {1, 3}, N ∈ {0, 4, 16}, all four strategies), ``full`` (M ∈ {1, 2, 3, 5},
            N ∈ {0, 2, 4, 8, 16, 32}, all four) or ``{"num_real": [...], "num_novel": [...],
            "strategies": [...]}`` (nvsgrasp.sweep.Grid.parse).
        camera_move_s: seconds a real camera move takes, for the cost comparison of the report.
        branch: the post-processing branch the report's curves show (its tables have every branch).

    Returns:
        sweep.json's content plus ``sweep_json``, ``report_dir``, ``report_md`` and ``computed``
        (per artifact kind: how many this run computed).
    """
    from nvsgrasp.sweep import Grid

    g = Grid.parse(grid)
    cfg = build_config(profile, config or {}, source="flow parameter 'config'")
    branches = all_branches()
    if branch not in branches:
        raise ValueError(f"branch {branch!r}: not one of {branches}")
    if not camera_move_s >= 0:
        raise ValueError(f"camera_move_s must be >= 0 s, got {camera_move_s}")
    store, dataset_root, inputs = prepare_scenes(dataset, scenes, num_scenes, cfg, artifacts)
    artifacts = store.root
    log = logger()
    grid_doc = g.to_dict()
    sweep_key = make_sweep_key(dataset_root, list(inputs), profile, config_to_dict(cfg), grid_doc)

    # Every grid point's config, every item's artifact keys, and what of it is cached already.
    points = g.points()
    point_cfgs = {p.label: build_config(profile, merge_overrides(merge_overrides(config or {}, p.overrides()),
                                                                 {"run": {"readings": False}}),
                                        source=f"sweep point {p.label}") for p in points}
    fps = {s: fingerprint_of(si, cfg.dataset.follow_outside_links) for s, si in inputs.items()}
    planned = [Planned(s, name, key) for p in points for s, si in inputs.items()
               for name, key in item_keys(s, si, point_cfgs[p.label], branches, fps[s]).items()]
    plan = plan_counts(store, planned)
    plan_msg = (f"sweep {sweep_key}: {len(points)} grid point(s) x {len(inputs)} scene(s) = "
                f"{len(points) * len(inputs)} runs of the stage graph; artifacts:\n{plan_text(plan)}")
    progress.current().note(plan_msg)
    create_table_artifact(key="nvs-grasp-sweep-plan", description=plan_msg.splitlines()[0],
                          table=[{"artifacts": k, **c, "to compute": c["needed"] - c["cached"]} for k, c in plan.items()])
    views_before = {(s, k) for s, _, k in store.iter_artifacts(stage=DETECT_VIEW)}
    started = datetime.now(UTC)

    # One chain per (scene, M): its first point alone, then the others in grid order.
    chains: dict[tuple[str, int], list[str]] = {}
    for s in inputs:
        for p in sorted(points, key=lambda p: (p.num_real, p.num_novel, p.strategy)):
            chains.setdefault((s, p.num_real), []).append(_item(s, p.label))
    n_items = sum(len(c) for c in chains.values())
    observer = progress.current()
    observer.run_started(sweep_key, [it for c in chains.values() for it in c],
                         title=f"sweep {sweep_key}: {n_items} run(s) of the stage graph (scene · grid point)")
    def points_doc() -> list[dict]:
        return [{"label": p.label, "num_real": p.num_real, "num_novel": p.num_novel, "strategy": p.strategy,
                 "overrides": p.overrides(), "scenes": {s: sched.entry(_item(s, p.label)) for s in inputs}}
                for p in points]

    def make_doc(report: str | None) -> dict:
        return {"sweep_key": sweep_key, "created": datetime.now(UTC).isoformat(timespec="seconds"),
                "dataset": dataset_root, "profile": profile, "config": config_to_dict(cfg), "grid": grid_doc,
                "camera_move_s": float(camera_move_s), "branch": branch, "plan": plan, "points": points_doc(),
                "report": report}

    lost = contextlib.ExitStack()  # while the scheduler runs and until sweep.json is written
    with lost:
        with make_task_runner(cfg.run) as runner:
            sched = Scheduler.for_stages(runner, artifacts, inputs, branches, cfg.run.max_scenes_in_flight)
            lost.enter_context(sched.records_on_server_lost(store, lambda: make_doc(None), write_sweep, "sweep.json"))
            for (s, _m), chain in chains.items():
                for prev, it in zip([None, *chain[:-1]], chain):
                    sched.add(it, s, point_cfgs[it.split(" · ", 1)[1]], after=prev)
            sched.run(n_items)

        point_docs = points_doc()
        computed = computed_since(store, planned, started)
        computed["per-view detections"] = len({(s, k) for s, _, k in store.iter_artifacts(stage=DETECT_VIEW)} - views_before)
        meta = {"sweep": sweep_key, "dataset": dataset_root, "profile": profile, "scenes": len(inputs)}

        out = sched.unless_disk_full(lambda: sweep_reduce_task(artifacts, sweep_key, point_docs, branches, grid_doc,
                                                               camera_move_s, branch, meta))
        if sched.disk_full is not None:
            observer.run_finished()
            raise out_of_space(store, sched, lambda: make_doc(None), write_sweep, "sweep.json")
        doc = make_doc(out["report_md"])
        sweep_json = write_sweep(store, doc)
    observer.run_finished()
    log.info("sweep %s: computed now: %s", sweep_key, ", ".join(f"{v} {k}" for k, v in computed.items()))
    log.info("sweep.json: %s", sweep_json)
    log.info("report:     %s", out["report_md"])
    result = {**doc, "sweep_json": sweep_json, "report_dir": out["report_dir"], "report_md": out["report_md"],
              "computed": computed}
    if not sched.failed:
        return result
    msg = f"{len(sched.failed)} of {n_items} grid runs failed: " + "; ".join(
        f"{it} ({e.splitlines()[0][:200]})" for it, e in sorted(sched.failed.items()))
    if sched.completed:
        return Completed(data=result, name="Partially failed", message=msg)
    raise SweepFailed(msg, result)


def run_sweep(
    dataset: str = "synthetic",
    scenes: list[int] | None = None,
    num_scenes: int | None = None,
    profile: str = "demo",
    config: dict[str, Any] | None = None,
    grid: dict[str, list[Any]] | str = "demo",
    camera_move_s: float = 2.0,
    branch: str = "nms",
    artifacts: str = "./artifacts",
    observer: progress.RunObserver | None = None,
    say=lambda _m: None,
) -> dict:
    """Run the sweep flow in this process (``nvsgrasp sweep``); returns its result (see the flow).

    Failed grid points do not raise: they are in the result's ``points`` (status ``failed``, error).
    """
    from nvsgrasp.sweep import Grid

    Grid.parse(grid)  # a bad grid fails here, before Prefect starts
    check_inputs(dataset, scenes, num_scenes, artifacts)
    check_cluster(build_config(profile, config or {}, source="config").run)
    return run_in_process(nvs_grasp_sweep, SweepFailed, observer, say, dataset=dataset, scenes=scenes,
                          num_scenes=num_scenes, profile=profile, config=config, grid=grid,
                          camera_move_s=camera_move_s, branch=branch, artifacts=os.fspath(artifacts))


__all__ = ["SweepFailed", "nvs_grasp_sweep", "run_sweep"]

if __name__ != "flows.sweep":  # loaded from its file path: hand out the package's flow (see flows.nvs_grasp)
    from flows.sweep import nvs_grasp_sweep  # noqa: PLW0406
