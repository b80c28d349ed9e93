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

import os
import queue
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any, Literal

from prefect import flow
from prefect.artifacts import create_progress_artifact, create_table_artifact, update_progress_artifact
from prefect.states import Completed

from flows import progress
from flows.prefect_server import prefect_api
from flows.runners import make_task_runner
from nvsgrasp.config import PipelineConfig, build_config, config_to_dict
from storage import ArtifactRef, ArtifactStore, make_run_key, scene_dir_name, write_run
from storage.runs import list_runs, read_run
from tasks import graph
from tasks.common import SceneInput, logger
from tasks.dataset import dataset_task
from tasks.reduce import reduce_task, write_report


class ScenesFailed(RuntimeError):
    """Every scene of the run failed; ``result`` holds run.json's content (each scene's error)."""

    def __init__(self, message: str, result: dict | None = None) -> None:
        super().__init__(message)
        self.result = result


def _branches() -> list[str]:
    from nvsgrasp.postprocess import BRANCHES

    return list(BRANCHES)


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


class _Scheduler:
    """Submits each scene's next stage when the previous one finishes; bounded scenes in flight."""

    def __init__(self, runner: Any, artifacts: str, cfg: PipelineConfig, inputs: dict[str, SceneInput],
                 branches: list[str]) -> None:
        self.runner, self.artifacts, self.cfg, self.inputs, self.branches = runner, artifacts, cfg, inputs, branches
        self.events: queue.Queue = queue.Queue()
        self.refs: dict[str, dict[str, ArtifactRef]] = {s: {} for s in inputs}
        self.submitted: dict[str, set[str]] = {s: set() for s in inputs}
        self.inflight: dict[str, int] = {s: 0 for s in inputs}
        self.failed: dict[str, str] = {}
        self.completed: list[str] = []
        self.n_nodes = len(graph.nodes(branches))

    def _submit_ready(self, scene: str) -> None:
        """Submit every stage of ``scene`` whose upstream artifacts are all there (tasks.graph)."""
        r = self.refs[scene]
        for node in graph.ready(set(r), self.submitted[scene], self.branches):
            params = graph.task_parameters(node, r, self.cfg, self.inputs[scene], self.cfg.run.torch_threads)
            fut = self.runner.submit(node.stage.task,
                                     parameters={"artifacts": self.artifacts, "scene": scene, **params})
            self.submitted[scene].add(node.name)
            self.inflight[scene] += 1
            progress.current().stage_started(scene, node.name)
            fut.add_done_callback(lambda f, stage=node.name: self.events.put((scene, stage, f)))

    def start(self, scene: str) -> None:
        self._submit_ready(scene)

    def _advance(self, scene: str, stage: str, ref: ArtifactRef) -> None:
        self.refs[scene][stage] = ref
        if len(self.refs[scene]) == self.n_nodes:
            self.completed.append(scene)
        else:
            self._submit_ready(scene)

    def finished(self, scene: str) -> bool:
        return self.inflight[scene] == 0 and (scene in self.failed or scene in self.completed)

    def next_event(self) -> str:
        """Wait for one task to finish, record it, submit what follows; returns its scene."""
        scene, stage, fut = self.events.get()
        self.inflight[scene] -= 1
        progress.current().stage_finished(scene, stage)
        value = fut.result(raise_on_failure=False)
        if isinstance(value, BaseException) or not isinstance(value, ArtifactRef):
            if scene not in self.failed:
                err = value if isinstance(value, BaseException) else RuntimeError(f"unexpected result {value!r}")
                self.failed[scene] = f"{stage}: {type(err).__name__}: {err}"
                logger().error("scene %s failed at %s: %s", scene, stage, err)
        elif scene not in self.failed:
            self._advance(scene, stage, value)
        return scene


def _run_doc(run_key: str, dataset_root: str, profile: str, cfg: PipelineConfig, sched: _Scheduler,
             report_path: str | None) -> dict:
    scenes = {}
    for s in sorted(sched.inputs):
        failed = s in sched.failed
        scenes[s] = {
            "status": "failed" if failed else "completed",
            "error": sched.failed.get(s),
            "artifacts": {st: {"key": sched.refs[s][st].key, "path": sched.refs[s][st].uri}
                          for st in graph.artifact_names(sched.branches) if st in sched.refs[s]},
        }
    return {"run_key": run_key, "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "dataset": dataset_root, "profile": profile, "config": config_to_dict(cfg), "scenes": scenes,
            "report": report_path}


@flow(name="nvs-grasp", log_prints=True)
def nvs_grasp(
    dataset: str = "synthetic",
    scenes: list[int] | None = None,
    num_scenes: int | None = None,
    profile: Literal["paper", "demo", "smoke"] = "demo",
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
    store = ArtifactStore(artifacts)
    artifacts = store.root  # absolute, so worker processes and threads agree
    log = logger()
    n_synth = num_scenes or (max(scenes) + 1 if scenes else cfg.dataset.synthetic_scenes)
    dataset_root = dataset_task(artifacts, dataset, cfg.dataset, n_synth)
    if dataset == "synthetic" and not scenes and num_scenes is None:
        num_scenes = cfg.dataset.synthetic_scenes
    ids = _select_scenes(dataset_root, scenes, num_scenes)
    if not ids:
        raise ValueError(f"dataset {dataset_root}: no scenes to run")
    inputs = {scene_dir_name(i): SceneInput(dataset_root, i, cfg.dataset.camera) for i in ids}
    run_key = make_run_key(dataset_root, list(inputs), profile, config_to_dict(cfg))
    branches = _branches()
    log.info("run %s: %d scene(s) of %s, profile %s, artifacts %s", run_key, len(ids), dataset_root, profile,
             artifacts)

    ui_progress = create_progress_artifact(progress=0.0, key="nvs-grasp-progress",
                                           description=f"scenes finished of {len(ids)} (run {run_key})")
    observer = progress.current()
    observer.run_started(run_key, list(inputs))
    waiting = list(inputs)
    active: set[str] = set()
    with make_task_runner(cfg.run) as runner:
        sched = _Scheduler(runner, artifacts, cfg, inputs, branches)
        while waiting or active:
            while waiting and len(active) < cfg.run.max_scenes_in_flight:
                scene = waiting.pop(0)
                active.add(scene)
                sched.start(scene)
            scene = sched.next_event()
            if scene in active and sched.finished(scene):
                active.discard(scene)
                done = len(sched.completed) + len(sched.failed)
                update_progress_artifact(ui_progress, progress=100.0 * done / len(ids))
                observer.scene_finished(scene, sched.failed.get(scene))
                log.info("scene %s %s (%d/%d)", scene, "failed" if scene in sched.failed else "finished", done,
                         len(ids))

    completed = {s: sched.refs[s] for s in sorted(sched.completed)}
    meta = {"run": run_key, "dataset": dataset_root, "profile": profile}
    out = reduce_task(artifacts, run_key, completed, dict(sched.failed), inputs, branches, meta)
    doc = _run_doc(run_key, dataset_root, profile, cfg, sched, out["report_md"])
    run_json = write_run(store, doc)
    _scene_table(doc, out["tables"]["counts"])
    observer.run_finished()
    result = {**doc, "run_json": run_json, "report_dir": out["report_dir"]}
    log.info("run.json: %s", run_json)
    log.info("report:   %s", out["report_md"])
    if not sched.failed:
        return result
    names = ", ".join(f"{s} ({e.splitlines()[0][:200]})" for s, e in sorted(sched.failed.items()))
    msg = f"{len(sched.failed)} of {len(ids)} scene(s) failed: {names}"
    if sched.completed:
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
        :class:`~flows.prefect_server.PrefectServerError` when no Prefect API could be had.
    """
    check_inputs(dataset, scenes, num_scenes, artifacts)
    with prefect_api(say=say), progress.observing(observer or progress.RunObserver()):
        state = nvs_grasp(dataset=dataset, scenes=scenes, num_scenes=num_scenes, profile=profile, config=config,
                          artifacts=os.fspath(artifacts), return_state=True)
    value = state.result(raise_on_failure=False)
    if isinstance(value, ScenesFailed) and value.result is not None:
        return value.result
    if isinstance(value, BaseException):
        raise value
    return value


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
    camera = doc["config"].get("dataset", {}).get("camera", "realsense")
    completed, failed, inputs = {}, {}, {}
    for sid, entry in doc["scenes"].items():
        inputs[sid] = SceneInput(doc["dataset"], int(sid), camera) if sid.isdigit() else None
        if entry["status"] == "completed":
            completed[sid] = {st: ArtifactRef(st, sid, a["key"], a["path"]) for st, a in entry["artifacts"].items()}
        else:
            failed[sid] = entry["error"]
    meta = {"run": doc["run_key"], "dataset": doc["dataset"], "profile": doc["profile"]}
    out = _write(store.root, doc["run_key"], completed, failed, {k: v for k, v in inputs.items() if v}, _branches(),
                 meta, force=True)
    return out["report_md"]


__all__ = ["ScenesFailed", "nvs_grasp", "rebuild_report", "run_pipeline", "write_report"]
