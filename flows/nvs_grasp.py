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
deployment in deployment.yaml (``prefect deployment run 'nvs-grasp/local'``).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from prefect import flow
from prefect.artifacts import create_progress_artifact, create_table_artifact, update_progress_artifact
from prefect.states import Completed

from flows import progress
from flows.prefect_server import prefect_api
from flows.runners import check_cluster, make_task_runner
from flows.scheduler import Scheduler, all_branches, out_of_space
from nvsgrasp.config import PipelineConfig, ProfileName, build_config, config_to_dict, merge_overrides
from nvsgrasp.readings import Reading, alternative_readings, base_reading, prerequisites
from storage import ArtifactRef, ArtifactStore, make_run_key, scene_dir_name, write_run
from storage.runs import list_runs, read_run
from storage.store import DiskFull, is_disk_full, mib
from tasks.common import SceneInput, logger
from tasks.dataset import dataset_task
from tasks.reduce import reduce_task, write_report


class ScenesFailed(RuntimeError):
    """Every scene of the run failed; ``result`` holds run.json's content (each scene's error)."""

    def __init__(self, message: str, result: dict | None = None) -> None:
        super().__init__(message)
        self.result = result


def _select_scenes(dataset_root: str, scenes: list[int] | None, num_scenes: int | None) -> list[int]:
    from nvsgrasp.data.graspnet import list_scenes

    present = list_scenes(dataset_root)
    if scenes:
        missing = sorted({int(s) for s in scenes} - set(present))
        if missing:
            raise ValueError(f"scenes {missing}: not in dataset {dataset_root} (has {present[:10]}"
                             f"{' ...' if len(present) > 10 else ''})")
        return sorted({int(s) for s in scenes})
    if num_scenes is not None:
        if num_scenes < 1:
            raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
        return present[:num_scenes]
    return present


def prepare_scenes(dataset: str, scenes: list[int] | None, num_scenes: int | None, cfg: PipelineConfig,
                   artifacts: str) -> tuple[ArtifactStore, str, dict[str, SceneInput]]:
    """(store, dataset root, scene dir name -> SceneInput) of a flow's scenes: the synthetic dataset is
    generated first (the dataset task) when ``dataset == "synthetic"``; the flows' shared start."""
    store = ArtifactStore(artifacts)
    n_synth = num_scenes or (max(scenes) + 1 if scenes else cfg.dataset.synthetic_scenes)
    dataset_root = dataset_task(store.root, dataset, cfg.dataset, n_synth)
    if dataset == "synthetic" and not scenes and num_scenes is None:
        num_scenes = cfg.dataset.synthetic_scenes
    ids = _select_scenes(dataset_root, scenes, num_scenes)
    if not ids:
        raise ValueError(f"dataset {dataset_root}: no scenes to run")
    return store, dataset_root, {scene_dir_name(i): SceneInput(dataset_root, i, cfg.dataset.camera) for i in ids}


def run_in_process(flow_fn: Callable[..., Any], failed_type: type, observer: progress.RunObserver | None,
                   say: Callable[[str], None], **params: Any) -> dict:
    """Run a flow in this process against the Prefect API of :func:`flows.prefect_server.prefect_api`;
    its result, also when it failed with ``failed_type`` (which carries it); other failures raise."""
    with prefect_api(say=say), progress.observing(observer or progress.RunObserver()):
        state = flow_fn(**params, return_state=True)
    value = state.result(raise_on_failure=False)
    if isinstance(value, failed_type) and getattr(value, "result", None) is not None:
        return value.result
    if isinstance(value, BaseException):
        raise value
    return value


def _reading_item(scene: str, reading: Reading) -> str:
    return f"{scene} · {reading.name}"


def _run_doc(run_key: str, dataset_root: str, profile: str, cfg: PipelineConfig, sched: Scheduler,
             readings: list[Reading], report_path: str | None) -> dict:
    ids = sorted(item for item in sched.items if sched.items[item][0] == item)  # the base items: the scenes
    scenes = {s: sched.entry(s) for s in ids}
    alt = [{"fc_mode": r.fc_mode, "widths": r.widths, "overrides": dict(r.overrides),
            "scenes": {s: sched.entry(_reading_item(s, r)) for s in ids if _reading_item(s, r) in sched.items}}
           for r in readings]
    return {"run_key": run_key, "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "dataset": dataset_root, "profile": profile, "config": config_to_dict(cfg), "scenes": scenes,
            "readings": alt, "report": report_path}


def _reading_refs(sched: Scheduler, base: Reading, readings: list[Reading],
                  completed: dict[str, dict[str, ArtifactRef]]) -> list[dict[str, Any]]:
    """Every reading's finished scenes for the report (tasks.reduce.write_report), the base reading first."""
    out: list[dict[str, Any]] = [{"fc_mode": base.fc_mode, "widths": base.widths, "scenes": completed}]
    for r in readings:
        out.append({"fc_mode": r.fc_mode, "widths": r.widths,
                    "scenes": {s: sched.refs[_reading_item(s, r)] for s in completed
                               if _reading_item(s, r) in sched.completed}})
    return out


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
        profile: ``paper``, ``demo`` (the README's synthetic demo) or ``smoke`` (seconds per scene).
        config: overrides on the profile, nested by section, e.g. ``{"detect": {"detector": "antipodal"}}``.
        artifacts: artifact root, a local path or an fsspec URL.

    Returns:
        run.json's content plus ``run_json`` and ``report_dir`` (paths).
    """
    cfg = build_config(profile, config or {}, source="flow parameter 'config'")
    try:
        store, dataset_root, inputs = prepare_scenes(dataset, scenes, num_scenes, cfg, artifacts)
    except Exception as exc:
        if not is_disk_full(exc):
            raise
        free = ArtifactStore(artifacts).free_bytes()
        raise DiskFull(f"artifacts {artifacts}: no space left on device while preparing the dataset ({mib(free)} "
                       "free); no scene was run and no run.json written") from exc
    artifacts = store.root  # absolute, so worker processes and threads agree
    ids = [si.scene_id for si in inputs.values()]
    log = logger()
    run_key = make_run_key(dataset_root, list(inputs), profile, config_to_dict(cfg))
    branches = all_branches()
    log.info("run %s: %d scene(s) of %s, profile %s, artifacts %s", run_key, len(ids), dataset_root, profile,
             artifacts)

    base = base_reading(cfg)
    readings = alternative_readings(cfg) if cfg.run.readings else []
    reading_cfgs = [(r, build_config(profile, merge_overrides(config or {}, r.overrides), source=f"reading {r.name}"))
                    for r in readings]
    n_items = len(ids) * (1 + len(readings))
    ui_progress = create_progress_artifact(progress=0.0, key="nvs-grasp-progress",
                                           description=f"scenes finished of {len(ids)} (run {run_key})")
    observer = progress.current()
    observer.run_started(run_key, [*inputs, *(_reading_item(s, r) for r in readings for s in inputs)])
    lost = contextlib.ExitStack()  # while the scheduler runs and until run.json is written
    with lost:
        with make_task_runner(cfg.run) as runner:
            sched = Scheduler.for_stages(runner, artifacts, inputs, branches, cfg.run.max_scenes_in_flight)
            lost.enter_context(sched.records_on_server_lost(
                store, lambda: _run_doc(run_key, dataset_root, profile, cfg, sched, readings, None), write_run))
            for scene in inputs:
                sched.add(scene, scene, cfg)

            def finished(item: str) -> None:
                done = len(sched.completed) + len(sched.failed)
                scene = sched.items[item][0]
                if scene in sched.failed:  # a failed scene has no readings: count them as done
                    done += len(readings) if item == scene else 0
                update_progress_artifact(ui_progress, progress=100.0 * done / n_items)
                if scene in sched.failed:
                    return
                for r, rcfg in reading_cfgs:  # the scene's readings whose prerequisites are done, next
                    it = _reading_item(scene, r)
                    before = [_reading_item(scene, p) for p in prerequisites(r, readings)]
                    if it not in sched.items and all(b in sched.items and sched.finished(b) for b in before):
                        sched.add(it, scene, rcfg, first=True)

            sched.run(n_items, finished)

        scene_failed = {s: e for s, e in sched.failed.items() if s in inputs}
        completed = {s: sched.refs[s] for s in sorted(sched.completed) if s in inputs}
        meta = {"run": run_key, "dataset": dataset_root, "profile": profile}
        out = sched.unless_disk_full(lambda: reduce_task(artifacts, run_key, completed, scene_failed, branches, meta,
                                                         _reading_refs(sched, base, readings, completed)))
        if sched.disk_full is not None:
            observer.run_finished()
            raise out_of_space(store, sched, lambda: _run_doc(run_key, dataset_root, profile, cfg, sched, readings, None),
                               write_run)
        doc = _run_doc(run_key, dataset_root, profile, cfg, sched, readings, out["report_md"])
        run_json = write_run(store, doc)
    _scene_table(doc, out["tables"]["counts"])
    observer.run_finished()
    result = {**doc, "run_json": run_json, "report_dir": out["report_dir"]}
    log.info("run.json: %s", run_json)
    log.info("report:   %s", out["report_md"])
    if not sched.failed:
        return result
    msg = "; ".join(
        f"{len(fails)} of {n} {what} failed: " + ", ".join(f"{s} ({e.splitlines()[0][:200]})" for s, e in fails)
        for what, n, fails in (
            ("scene(s)", len(ids), sorted(scene_failed.items())),
            ("reading run(s)", n_items - len(ids), sorted((s, e) for s, e in sched.failed.items() if s not in inputs)),
        ) if fails)
    if completed:
        return Completed(data=result, name="Partially failed", message=msg)
    # A Failed state must carry an exception (Prefect cannot resolve other data into one).
    raise ScenesFailed(msg, result)


def _scene_table(doc: dict, counts: list[dict]) -> None:
    """The per-scene summary table in the Prefect UI: status, error, FC and coverage per branch."""
    rows = []
    by_scene: dict[str, dict[str, Any]] = {}
    for c in counts:
        if c["set"] in ("real", "real+nvs"):
            tag = "real" if c["set"] == "real" else "all"
            by_scene.setdefault(c["scene"], {})[f"{c['branch']}_fc_{tag}"] = c["n_fc"]
            by_scene[c["scene"]][f"{c['branch']}_covered_{tag}"] = f"{c['n_covered']}/{c['n_objects']}"
    for sid, entry in doc["scenes"].items():
        rows.append({"scene": sid, "status": entry["status"], "error": (entry["error"] or "")[:300],
                     **by_scene.get(sid, {})})
    create_table_artifact(key="nvs-grasp-scenes", table=rows, description="per-scene status and counts")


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
    return run_in_process(nvs_grasp, ScenesFailed, observer, say, dataset=dataset, scenes=scenes,
                          num_scenes=num_scenes, profile=profile, config=config, artifacts=os.fspath(artifacts))


def check_inputs(dataset: str, scenes: list[int] | None, num_scenes: int | None, artifacts: str = "./artifacts") -> None:
    """The checks a run can make before Prefect starts: scene count, artifact root, dataset folder, scene ids.

    Raises:
        ValueError / FileNotFoundError / DatasetError / ArtifactError: naming the parameter or the
        file and what is wrong.
    """
    from storage.store import ArtifactError

    store = ArtifactStore(os.fspath(artifacts))  # a root that is (or lies below) a file fails here
    problem = store.unwritable(store.root, deep=False)
    if problem:
        raise ArtifactError(f"artifacts {store.root}: {problem}")
    if num_scenes is not None and num_scenes < 1:
        raise ValueError(f"num_scenes must be >= 1, got {num_scenes}")
    if scenes is not None and any(int(s) < 0 for s in scenes):
        raise ValueError(f"scenes {sorted(scenes)}: scene ids are >= 0")
    if dataset == "synthetic":
        return
    from pathlib import Path

    if not Path(dataset).expanduser().is_dir():
        raise FileNotFoundError(f"dataset {dataset!r}: no such folder (give a GraspNet-layout root or 'synthetic')")
    if not _select_scenes(str(Path(dataset).expanduser()), scenes, num_scenes):
        raise ValueError(f"dataset {dataset}: no scenes to run (no scenes/scene_NNNN folders)")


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
    readings = [{"fc_mode": base.fc_mode, "widths": base.widths, "scenes": completed}]
    readings += [{"fc_mode": r["fc_mode"], "widths": r["widths"],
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
