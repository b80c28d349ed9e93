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
``nvs-grasp-sweep/sweep`` in deployment.yaml.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from prefect import flow
from prefect.artifacts import create_table_artifact

from flows import progress
from flows.common import (
    RunFailed,
    final_state,
    prepare_scenes,
    reduce_and_record,
    run_in_process,
)
from flows.inputs import check_inputs
from flows.runners import check_cluster, make_task_runner
from flows.scheduler import Scheduler, all_branches
from nvsgrasp.config import PipelineConfig, ProfileName, build_config, config_to_dict, merge_overrides
from nvsgrasp.sweep.grid import Grid
from storage import ArtifactStore
from storage.sweeps import make_sweep_key, write_sweep
from tasks.common import SceneInput, logger
from tasks.plan import Planned, computed_since, fingerprint_of, item_keys, plan_counts, plan_text
from tasks.reduce import create_listed_after
from tasks.stages import DETECT_VIEW
from tasks.sweep_reduce import publish_sweep, sweep_reduce_task


class SweepFailed(RunFailed):
    """No grid point of the sweep finished on any scene; ``result`` holds sweep.json's content."""


def _item(scene: str, label: str) -> str:
    return f"{scene} · {label}"


@dataclass
class SweepPlan:
    """What a sweep covers: its scenes, grid points and their configs, the chains the scheduler runs,
    and what of it is cached (``plan``, the counts the flow prints first)."""

    store: ArtifactStore
    dataset_root: str
    inputs: dict[str, SceneInput]
    profile: str
    cfg: PipelineConfig
    grid: Grid
    sweep_key: str
    branches: list[str]
    point_cfgs: dict[str, PipelineConfig]
    chains: dict[tuple[str, int], list[str]]
    planned: list[Planned]
    plan: dict[str, dict[str, int]]
    camera_move_s: float
    branch: str

    @property
    def n_items(self) -> int:
        return sum(len(c) for c in self.chains.values())


def _plan(dataset: str, scenes: list[int] | None, num_scenes: int | None, profile: str,
          config: dict[str, Any] | None, grid: dict[str, list[Any]] | str, camera_move_s: float,
          branch: str, artifacts: str) -> SweepPlan:
    g = Grid.parse(grid)
    cfg = build_config(profile, config or {}, source="flow parameter 'config'")
    branches = all_branches()
    if branch not in branches:
        raise ValueError(f"branch {branch!r}: not one of {branches}")
    if not camera_move_s >= 0:
        raise ValueError(f"camera_move_s must be >= 0 s, got {camera_move_s}")
    store, dataset_root, inputs = prepare_scenes(dataset, scenes, num_scenes, cfg, artifacts)
    sweep_key = make_sweep_key(dataset_root, list(inputs), profile, config_to_dict(cfg), g.to_dict())
    # Every grid point's config, every item's artifact keys, and what of it is cached already.
    points = g.points()
    point_cfgs = {p.label: build_config(profile, merge_overrides(merge_overrides(config or {}, p.overrides()),
                                                                 {"run": {"readings": False}}),
                                        source=f"sweep point {p.label}") for p in points}
    fps = {s: fingerprint_of(si, cfg.dataset.follow_outside_links) for s, si in inputs.items()}
    planned = [Planned(s, name, key) for p in points for s, si in inputs.items()
               for name, key in item_keys(s, si, point_cfgs[p.label], branches, fps[s]).items()]
    # One chain per (scene, M): its first point alone, then the others in grid order.
    chains: dict[tuple[str, int], list[str]] = {}
    for s in inputs:
        for p in sorted(points, key=lambda p: (p.num_real, p.num_novel, p.strategy)):
            chains.setdefault((s, p.num_real), []).append(_item(s, p.label))
    return SweepPlan(store, dataset_root, inputs, profile, cfg, g, sweep_key, branches, point_cfgs, chains, planned,
                     plan_counts(store, planned), float(camera_move_s), branch)


def _announce(plan: SweepPlan) -> None:
    """The plan's counts (needed, cached) printed and as a table artifact, before anything runs."""
    n_points = len(plan.grid.points())
    plan_msg = (f"sweep {plan.sweep_key}: {n_points} grid point(s) x {len(plan.inputs)} scene(s) = "
                f"{n_points * len(plan.inputs)} runs of the stage graph; artifacts:\n{plan_text(plan.plan)}")
    progress.current().note(plan_msg)
    create_listed_after(lambda: create_table_artifact(
        key="nvs-grasp-sweep-plan", description=plan_msg.splitlines()[0],
        table=[{"artifacts": k, **c, "to compute": c["needed"] - c["cached"]} for k, c in plan.plan.items()]))


def _run(plan: SweepPlan, lost: contextlib.ExitStack) -> Scheduler:
    """Every chain of grid points, each point after the one before it (its fit and views then cached)."""
    progress.current().run_started(
        plan.sweep_key, [it for c in plan.chains.values() for it in c],
        title=f"sweep {plan.sweep_key}: {plan.n_items} run(s) of the stage graph (scene · grid point)")
    with make_task_runner(plan.cfg.run) as runner:
        sched = Scheduler.for_stages(runner, plan.store.root, plan.inputs, plan.branches,
                                     plan.cfg.run.max_scenes_in_flight)
        lost.enter_context(sched.records_on_server_lost(plan.store, lambda: _sweep_doc(plan, sched, None),
                                                        write_sweep, "sweep.json"))
        for (s, _m), chain in plan.chains.items():
            for prev, it in zip([None, *chain[:-1]], chain):
                sched.add(it, s, plan.point_cfgs[it.split(" · ", 1)[1]], after=prev)
        sched.run(plan.n_items)
    return sched


def _points_doc(plan: SweepPlan, sched: Scheduler) -> list[dict]:
    return [{"label": p.label, "num_real": p.num_real, "num_novel": p.num_novel, "strategy": p.strategy,
             "overrides": p.overrides(), "scenes": {s: sched.entry(_item(s, p.label)) for s in plan.inputs}}
            for p in plan.grid.points()]


def _sweep_doc(plan: SweepPlan, sched: Scheduler, report: str | None) -> dict:
    """sweep.json: the sweep's facts, grid, plan and every (point, scene)'s status and artifacts."""
    return {"sweep_key": plan.sweep_key, "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "dataset": plan.dataset_root, "profile": plan.profile, "config": config_to_dict(plan.cfg),
            "grid": plan.grid.to_dict(), "camera_move_s": plan.camera_move_s, "branch": plan.branch,
            "plan": plan.plan, "points": _points_doc(plan, sched), "report": report}


def _reduce(plan: SweepPlan, sched: Scheduler) -> dict:
    meta = {"sweep": plan.sweep_key, "dataset": plan.dataset_root, "profile": plan.profile,
            "scenes": len(plan.inputs)}
    return sweep_reduce_task(plan.store.root, plan.sweep_key, _points_doc(plan, sched), plan.branches,
                             plan.grid.to_dict(), plan.camera_move_s, plan.branch, meta)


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
    plan = _plan(dataset, scenes, num_scenes, profile, config, grid, camera_move_s, branch, artifacts)
    _announce(plan)
    views_before = {(s, k) for s, _, k in plan.store.iter_artifacts(stage=DETECT_VIEW)}
    started = datetime.now(UTC)
    with contextlib.ExitStack() as lost:  # sweep.json is written if the server is lost, until it is written here
        sched = _run(plan, lost)
        computed = computed_since(plan.store, plan.planned, started)
        computed["per-view detections"] = len(
            {(s, k) for s, _, k in plan.store.iter_artifacts(stage=DETECT_VIEW)} - views_before)
        out, doc, sweep_json = reduce_and_record(sched, plan.store, lambda: _reduce(plan, sched),
                                                 lambda report: _sweep_doc(plan, sched, report), write_sweep,
                                                 "sweep.json")
    publish_sweep(plan.sweep_key, out)
    progress.current().run_finished()
    log = logger()
    log.info("sweep %s: computed now: %s", plan.sweep_key, ", ".join(f"{v} {k}" for k, v in computed.items()))
    log.info("sweep.json: %s", sweep_json)
    log.info("report:     %s", out["report_md"])
    result = {**doc, "sweep_json": sweep_json, "report_dir": out["report_dir"], "report_md": out["report_md"],
              "computed": computed}
    failures = "" if not sched.failed else (f"{len(sched.failed)} of {plan.n_items} grid runs failed: " + "; ".join(
        f"{it} ({e.splitlines()[0][:200]})" for it, e in sorted(sched.failed.items())))
    return final_state(result, failures, bool(sched.completed), SweepFailed)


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
    Grid.parse(grid)  # a bad grid fails here, before Prefect starts
    check_inputs(dataset, scenes, num_scenes, artifacts)
    check_cluster(build_config(profile, config or {}, source="config").run)
    return run_in_process(nvs_grasp_sweep, observer, say, dataset=dataset, scenes=scenes,
                          num_scenes=num_scenes, profile=profile, config=config, grid=grid,
                          camera_move_s=camera_move_s, branch=branch, artifacts=os.fspath(artifacts))


__all__ = ["SweepFailed", "nvs_grasp_sweep", "run_sweep"]

if __name__ != "flows.sweep":  # loaded from its file path: hand out the package's flow (see flows.nvs_grasp)
    from flows.sweep import nvs_grasp_sweep  # noqa: PLW0406
