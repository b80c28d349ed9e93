"""What both flows share: the scenes a run covers, the checks made before Prefect starts, an
in-process run, the end of a flow (reduce, then the record) and its final state when items failed."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from prefect.states import Completed

from flows import progress
from flows.prefect_server import prefect_api
from flows.scheduler import Scheduler, out_of_space
from nvsgrasp.config import PipelineConfig
from storage import ArtifactStore, scene_dir_name
from storage.store import ArtifactError
from tasks.common import SceneInput
from tasks.dataset import dataset_task


class RunFailed(RuntimeError):
    """Every item of a flow failed; ``result`` holds its record's content (each item's error)."""

    def __init__(self, message: str, result: dict | None = None) -> None:
        super().__init__(message)
        self.result = result


def select_scenes(dataset_root: str, scenes: list[int] | None, num_scenes: int | None) -> list[int]:
    """The scene ids a run covers: ``scenes`` (each must exist), else the first ``num_scenes``, else all."""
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


def check_inputs(dataset: str, scenes: list[int] | None, num_scenes: int | None, artifacts: str = "./artifacts") -> None:
    """The checks a run can make before Prefect starts: scene count, artifact root, dataset folder, scene ids.

    Raises:
        ValueError / FileNotFoundError / DatasetError / ArtifactError: naming the parameter or the
        file and what is wrong.
    """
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
    if not Path(dataset).expanduser().is_dir():
        raise FileNotFoundError(f"dataset {dataset!r}: no such folder (give a GraspNet-layout root or 'synthetic')")
    if not select_scenes(str(Path(dataset).expanduser()), scenes, num_scenes):
        raise ValueError(f"dataset {dataset}: no scenes to run (no scenes/scene_NNNN folders)")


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
