"""The checks a run or sweep makes before Prefect starts, and the scenes it covers: no Prefect import
here, so ``nvsgrasp run`` with a bad input fails in well under a second instead of after Prefect loads."""

from __future__ import annotations

import os

from storage import ArtifactStore
from storage.store import ArtifactError

__all__ = ["check_inputs", "select_scenes"]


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
    from nvsgrasp.data.graspnet import dataset_root

    root = dataset_root(dataset)
    if not select_scenes(str(root), scenes, num_scenes):
        raise ValueError(f"dataset {dataset}: no scenes to run (no scenes/scene_NNNN folders)")
