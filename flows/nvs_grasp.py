"""The ``nvs-grasp`` flow: per-scene fan-out of the stage tasks, then one reduce (docs/flow.md).

Per scene, the stage graph of :mod:`tasks.graph`: load → views → splat → render → detect →
post-<branch> → eval-<branch> for every branch of ``nvsgrasp.postprocess.BRANCHES``; then
``reduce`` over the scenes that finished. The flow only wires: each stage is a task in
:mod:`tasks.stages`, each result an ArtifactRef.

Scheduling: at most ``run.max_scenes_in_flight`` scenes are active; a stage is submitted as soon
as every upstream artifact it reads exists (no worker thread ever blocks waiting for an upstream
task). A failing task marks its scene failed with the error; the other scenes go on. The flow's
final state is Completed when every scene finished, Completed named ``Partially failed`` (with a
message naming the failed scenes) when some did, and Failed (:class:`ScenesFailed`, after run.json
and the report are written) when none did.

Run it in-process with :func:`run_pipeline` (what ``nvsgrasp run`` does) or through the
deployment in deployment.yaml (``prefect deployment run 'nvs-grasp/run'``).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from prefect import flow
from prefect.artifacts import create_progress_artifact, update_progress_artifact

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
from nvsgrasp.readings import Reading, alternative_readings, base_reading, prerequisites
from storage import ArtifactRef, ArtifactStore, make_run_key, write_run
from storage.runs import list_runs, read_run
from storage.store import DiskFull, is_disk_full, mib
from tasks.common import SceneInput, logger
from tasks.reduce import create_listed_after, publish_run, reduce_task, write_report


class ScenesFailed(RunFailed):
    """Every scene of the run failed; ``result`` holds run.json's content (each scene's error)."""


def _reading_item(scene: str, reading: Reading) -> str:
    return f"{scene} · {reading.name}"


@dataclass(frozen=True)
class RunPlan:
    """What a run covers, fixed before any stage runs: its scenes, config, key and readings."""

    store: ArtifactStore
    dataset_root: str
    inputs: dict[str, SceneInput]
    profile: str
    cfg: PipelineConfig
    run_key: str
    branches: list[str]
    base: Reading
    readings: list[Reading]
    reading_cfgs: list[tuple[Reading, PipelineConfig]]

    @property
    def n_items(self) -> int:
        return len(self.inputs) * (1 + len(self.readings))

    def meta(self) -> dict[str, str]:
        return {"run": self.run_key, "dataset": self.dataset_root, "profile": self.profile}


def _plan(dataset: str, scenes: list[int] | None, num_scenes: int | None, profile: str,
          config: dict[str, Any] | None, artifacts: str) -> RunPlan:
    cfg = build_config(profile, config or {}, source="flow parameter 'config'")
    try:
        store, dataset_root, inputs = prepare_scenes(dataset, scenes, num_scenes, cfg, artifacts)
    except Exception as exc:
        if not is_disk_full(exc):
            raise
        free = ArtifactStore(artifacts).free_bytes()
        raise DiskFull(f"artifacts {artifacts}: no space left on device while preparing the dataset ({mib(free)} "
                       "free); no scene was run and no run.json written") from exc
    readings = alternative_readings(cfg) if cfg.run.readings else []
    reading_cfgs = [(r, build_config(profile, merge_overrides(config or {}, r.overrides), source=f"reading {r.name}"))
                    for r in readings]
    run_key = make_run_key(dataset_root, list(inputs), profile, config_to_dict(cfg))
    plan = RunPlan(store, dataset_root, inputs, profile, cfg, run_key, all_branches(), base_reading(cfg), readings,
                   reading_cfgs)
    logger().info("run %s: %d scene(s) of %s, profile %s, artifacts %s", run_key, len(inputs), dataset_root, profile,
                  store.root)
    return plan


def _run(plan: RunPlan, lost: contextlib.ExitStack) -> Scheduler:
    """Every scene's stage graph, then each of its readings as soon as the readings it builds on are done."""
    progress.current().run_started(plan.run_key, [*plan.inputs, *(_reading_item(s, r) for r in plan.readings
                                                                  for s in plan.inputs)])
    with make_task_runner(plan.cfg.run) as runner:
        sched = Scheduler.for_stages(runner, plan.store.root, plan.inputs, plan.branches,
                                     plan.cfg.run.max_scenes_in_flight)
        planned = sched.stage_counts(plan.n_items)[1]
        ui_progress = create_listed_after(lambda: create_progress_artifact(
            progress=0.0, key="nvs-grasp-progress",
            description=f"stages done of {planned} planned ({len(plan.inputs)} scene(s) × {1 + len(plan.readings)} "
                        f"reading(s) × {len(sched.names)} stages; cached stages count when found), run {plan.run_key}"))
        lost.enter_context(sched.records_on_server_lost(plan.store, lambda: _run_doc(plan, sched, None), write_run))
        for scene in plan.inputs:
            sched.add(scene, scene, plan.cfg)
        shown = [0]  # the integer percent the artifact shows: updated only when it changes

        def stage_done(done: int, planned: int) -> None:
            pct = 100 * done // planned if planned else 100
            if pct != shown[0]:
                shown[0] = pct
                update_progress_artifact(ui_progress, progress=100.0 * done / planned if planned else 100.0)

        def finished(item: str) -> None:
            scene = sched.items[item][0]
            if scene in sched.failed:  # a failed scene's readings never run: their stages count as done
                sched.dropped += len(plan.readings) if item == scene else 0
                return
            for r, rcfg in plan.reading_cfgs:  # the scene's readings whose prerequisites are done, next
                it = _reading_item(scene, r)
                before = [_reading_item(scene, p) for p in prerequisites(r, plan.readings)]
                if it not in sched.items and all(b in sched.items and sched.finished(b) for b in before):
                    sched.add(it, scene, rcfg, first=True)

        sched.run(plan.n_items, finished, stage_done)
    return sched


def _completed(plan: RunPlan, sched: Scheduler) -> dict[str, dict[str, ArtifactRef]]:
    return {s: sched.refs[s] for s in sorted(sched.completed) if s in plan.inputs}


def _reduce(plan: RunPlan, sched: Scheduler) -> dict:
    """The report over the finished scenes, with every reading's (the base reading first)."""
    completed = _completed(plan, sched)
    readings: list[dict[str, Any]] = [{"fc_mode": plan.base.fc_mode, "widths": plan.base.widths,
                                       "real_source": plan.base.real_source, "scenes": completed}]
    for r in plan.readings:
        readings.append({"fc_mode": r.fc_mode, "widths": r.widths, "real_source": r.real_source,
                         "scenes": {s: sched.refs[_reading_item(s, r)] for s in completed
                                    if _reading_item(s, r) in sched.completed}})
    failed = {s: e for s, e in sched.failed.items() if s in plan.inputs}
    return reduce_task(plan.store.root, plan.run_key, completed, failed, plan.branches, plan.meta(), readings)


def _run_doc(plan: RunPlan, sched: Scheduler, report_path: str | None) -> dict:
    """run.json: the run's facts and config, every scene's and reading's status and artifacts."""
    ids = sorted(item for item in sched.items if sched.items[item][0] == item)  # the base items: the scenes
    scenes = {s: sched.entry(s) for s in ids}
    alt = [{"fc_mode": r.fc_mode, "widths": r.widths, "real_source": r.real_source, "overrides": dict(r.overrides),
            "scenes": {s: sched.entry(_reading_item(s, r)) for s in ids if _reading_item(s, r) in sched.items}}
           for r in plan.readings]
    return {"run_key": plan.run_key, "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "dataset": plan.dataset_root, "profile": plan.profile, "config": config_to_dict(plan.cfg),
            "scenes": scenes, "readings": alt, "report": report_path}


def _failures(plan: RunPlan, sched: Scheduler) -> str:
    """One line naming the failed scenes and reading runs with their errors ("" when none failed)."""
    n_scenes = len(plan.inputs)
    scene_failed = sorted((s, e) for s, e in sched.failed.items() if s in plan.inputs)
    reading_failed = sorted((s, e) for s, e in sched.failed.items() if s not in plan.inputs)
    return "; ".join(
        f"{len(fails)} of {n} {what} failed: " + ", ".join(f"{s} ({e.splitlines()[0][:200]})" for s, e in fails)
        for what, n, fails in (("scene(s)", n_scenes, scene_failed),
                               ("reading run(s)", plan.n_items - n_scenes, reading_failed)) if fails)


@flow(name="nvs-grasp", log_prints=True)
def nvs_grasp(
    dataset: str = "synthetic",
    scenes: list[int] | None = None,
    num_scenes: int | None = None,
    profile: ProfileName = "demo",
    config: dict[str, Any] | None = None,
    artifacts: str = "./artifacts",
) -> dict:
    """Novel-view grasp generation over a dataset's scenes, with every artifact cached on disk.

    Args:
        dataset: a GraspNet-1Billion-layout root, or ``synthetic`` (generated under the artifact root).
        scenes: scene ids to run (default: all, or the first ``num_scenes``).
        num_scenes: run the first N scenes (for ``synthetic``: generate N scenes).
        profile: ``paper`` (the paper's settings), ``laptop`` (the paper's with the splat at a quarter
            of the image size), ``demo`` (the README's synthetic demo) or ``smoke`` (seconds per scene).
        config: overrides on the profile, nested by section, e.g. ``{"detect": {"detector": "antipodal"}}``.
        artifacts: artifact root, a local path or an fsspec URL; a relative path is taken from the
            flow's working directory (the checkout, for the README's deployment and for ``nvsgrasp run``
            started there).

    Returns:
        run.json's content plus ``run_json`` and ``report_dir`` (paths).
    """
    plan = _plan(dataset, scenes, num_scenes, profile, config, artifacts)
    with contextlib.ExitStack() as lost:  # run.json is written if the server is lost, until it is written here
        sched = _run(plan, lost)
        out, doc, run_json = reduce_and_record(sched, plan.store, lambda: _reduce(plan, sched),
                                               lambda report: _run_doc(plan, sched, report), write_run)
    publish_run(plan.run_key, doc, out)
    progress.current().run_finished()
    log = logger()
    log.info("run.json: %s", run_json)
    log.info("report:   %s", out["report_md"])
    result = {**doc, "run_json": run_json, "report_dir": out["report_dir"]}
    return final_state(result, _failures(plan, sched), bool(_completed(plan, sched)), ScenesFailed)


def run_pipeline(
    dataset: str = "synthetic",
    scenes: list[int] | None = None,
    num_scenes: int | None = None,
    profile: str = "demo",
    config: dict[str, Any] | None = None,
    artifacts: str = "./artifacts",
    observer: progress.RunObserver | None = None,
    say: Callable[[str], None] = lambda _m: None,
) -> dict:
    """Run the flow in this process and return run.json's content plus ``run_json`` and ``report_dir``.

    What can be checked without Prefect (the dataset folder, the scene ids) is checked first; then
    the flow runs against ``PREFECT_API_URL`` or a temporary server of this process
    (:func:`flows.prefect_server.prefect_api`). ``observer`` sees the run's progress; ``say``
    gets one-line notes (e.g. while a temporary server starts).

    Scene failures do not raise: they are in the result's ``scenes`` (status ``failed`` and error).

    Raises:
        Whatever stopped the flow itself (bad config, missing dataset), with its message;
        :class:`~flows.prefect_server.PrefectServerError` when no Prefect API could be had;
        :class:`~flows.runners.ClusterError` when ``run.task_runner = 'dask'`` and the cluster at
        ``run.dask_address`` does not answer, has no worker, or loses every worker for
        ``run.dask_worker_timeout_s`` (checked before Prefect starts, and during the run).
    """
    check_inputs(dataset, scenes, num_scenes, artifacts)
    check_cluster(build_config(profile, config or {}, source="config").run)  # dask: scheduler and a worker
    return run_in_process(nvs_grasp, observer, say, dataset=dataset, scenes=scenes,
                          num_scenes=num_scenes, profile=profile, config=config, artifacts=os.fspath(artifacts))


def rebuild_report(artifacts: str = "./artifacts", run_key: str | None = None) -> str:
    """Rebuild a run's report from its run.json (default: the newest run); returns report.md's path."""
    from tasks.reduce import write_report as _write

    store = ArtifactStore(artifacts)
    if run_key is None:
        runs = list_runs(store)
        if not runs:
            raise FileNotFoundError(f"{store.root}: no runs (no runs/<key>/run.json)")
        doc = runs[-1]
    else:
        doc = read_run(store, run_key)
    def finished(scenes: dict) -> dict[str, dict[str, ArtifactRef]]:
        return {sid: {st: ArtifactRef(st, sid, a["key"], a["path"]) for st, a in e["artifacts"].items()}
                for sid, e in scenes.items() if e["status"] == "completed"}

    completed = finished(doc["scenes"])
    failed = {sid: e["error"] for sid, e in doc["scenes"].items() if e["status"] != "completed"}
    base = base_reading(doc["config"])
    readings = [{"fc_mode": base.fc_mode, "widths": base.widths, "real_source": base.real_source, "scenes": completed}]
    readings += [{"fc_mode": r["fc_mode"], "widths": r["widths"], "real_source": r.get("real_source", "render"),
                  "scenes": {s: refs for s, refs in finished(r["scenes"]).items() if s in completed}}
                 for r in doc.get("readings", [])]
    meta = {"run": doc["run_key"], "dataset": doc["dataset"], "profile": doc["profile"]}
    out = _write(store.root, doc["run_key"], completed, failed, all_branches(), meta, readings, force=True)
    return out["report_md"]


__all__ = ["ScenesFailed", "nvs_grasp", "rebuild_report", "run_pipeline", "write_report"]

if __name__ != "flows.nvs_grasp":  # (loaded from its file path, e.g. `prefect deploy flows/nvs_grasp.py:nvs_grasp`)
    # Prefect imports a file-path entrypoint as a top-level module named after the file; the flow
    # object it finds travels with every task to Dask workers, which cannot import that name. Hand
    # out the package's flow instead (the same code, importable everywhere as flows.nvs_grasp).
    from flows.nvs_grasp import nvs_grasp  # noqa: PLW0406
