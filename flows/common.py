"""What both flows share: the scenes of a flow (the checks before Prefect starts: flows/inputs.py), an
in-process run, the end of a flow (reduce, then the record) and its final state when items failed."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from prefect.states import Completed

from flows import progress
from flows.inputs import select_scenes
from flows.prefect_server import prefect_api
from flows.scheduler import Scheduler, out_of_space
from nvsgrasp.config import PipelineConfig
from storage import ArtifactStore, scene_dir_name
from tasks.common import SceneInput
from tasks.dataset import dataset_task


class RunFailed(RuntimeError):
    """Every item of a flow failed; ``result`` holds its record's content (each item's error)."""

    def __init__(self, message: str, result: dict | None = None) -> None:
        super().__init__(message)
        self.result = result


def prepare_scenes(dataset: str, scenes: list[int] | None, num_scenes: int | None, cfg: PipelineConfig,
                   artifacts: str) -> tuple[ArtifactStore, str, dict[str, SceneInput]]:
    """(store, dataset root, scene dir name -> SceneInput) of a flow's scenes: the synthetic dataset is
    generated first (the dataset task) when ``dataset == "synthetic"``."""
    store = ArtifactStore(artifacts)
    n_synth = num_scenes or (max(scenes) + 1 if scenes else cfg.dataset.synthetic_scenes)
    dataset_root = dataset_task(store.root, dataset, cfg.dataset, n_synth)
    if dataset == "synthetic" and not scenes and num_scenes is None:
        num_scenes = cfg.dataset.synthetic_scenes
    ids = select_scenes(dataset_root, scenes, num_scenes)
    if not ids:
        raise ValueError(f"dataset {dataset_root}: no scenes to run")
    return store, dataset_root, {scene_dir_name(i): SceneInput(dataset_root, i, cfg.dataset.camera) for i in ids}


def run_in_process(flow_fn: Callable[..., Any], observer: progress.RunObserver | None,
                   say: Callable[[str], None], **params: Any) -> dict:
    """Run a flow in this process against the Prefect API of :func:`flows.prefect_server.prefect_api`;
    its result, also when it failed with :class:`RunFailed` (which carries it); other failures raise."""
    with prefect_api(say=say), progress.observing(observer or progress.RunObserver()):
        state = flow_fn(**params, return_state=True)
    value = state.result(raise_on_failure=False)
    if isinstance(value, RunFailed) and value.result is not None:
        return value.result
    if isinstance(value, BaseException):
        raise value
    return value


def reduce_and_record(sched: Scheduler, store: ArtifactStore, reduce: Callable[[], dict],
                      make_doc: Callable[[str | None], dict], write: Callable[[ArtifactStore, dict], str],
                      record: str = "run.json") -> tuple[dict, dict, str]:
    """A flow's end: its reduce, then its record (run.json, sweep.json) naming the report.

    Returns (the reduce's output, the record, its path). Raises DiskFull when the artifact root filled
    up during the run or the reduce, after recording what finished (:func:`flows.scheduler.out_of_space`).
    """
    out = sched.unless_disk_full(reduce)
    if sched.disk_full is not None:
        progress.current().run_finished()
        raise out_of_space(store, sched, lambda: make_doc(None), write, record)
    doc = make_doc(out["report_md"])
    return out, doc, write(store, doc)


def final_state(result: dict, failures: str, some_finished: bool, failed: type[RunFailed]) -> Any:
    """A flow's return: ``result`` when nothing failed; Completed named ``Partially failed`` (with the
    failures as its message) when some items finished; else raise ``failed`` carrying ``result`` (a
    Failed state must carry an exception: Prefect cannot resolve other data into one)."""
    if not failures:
        return result
    if some_finished:
        return Completed(data=result, name="Partially failed", message=failures)
    raise failed(failures, result)
