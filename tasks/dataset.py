"""The dataset step: resolve a GraspNet-layout root, or generate the synthetic one on demand."""

from __future__ import annotations

import json
import os
from pathlib import Path

from prefect import task

from nvsgrasp.config import DatasetConfig
from storage import ArtifactStore, hash_key
from tasks.common import RETRY_OPTIONS, STAGE_TASK_OPTIONS, logger


def _synthetic_params(cfg: DatasetConfig) -> dict:
    """What names a synthetic dataset: the generator's parameters, and with depth noise the noise
    model's signature (so a dataset made with another noise model is neither found nor reused)."""
    from nvsgrasp.data.depth_noise import DepthNoiseModel
    from nvsgrasp.data.synthetic import GENERATOR_VERSION

    params = {"generator_version": GENERATOR_VERSION, "seed": cfg.synthetic_seed, "width": cfg.synthetic_width,
              "height": cfg.synthetic_height, "num_views": cfg.synthetic_views,
              "depth_noise": cfg.synthetic_depth_noise}
    if cfg.synthetic_depth_noise:  # only then: exact datasets keep their names
        params["depth_noise_model"] = DepthNoiseModel().signature()
    return params


def synthetic_dataset_name(cfg: DatasetConfig) -> str:
    """``synthetic-<hash of the generator parameters>``; the scene count is not in it, because the
    generator makes scene k independent of how many scenes are asked for (more scenes extend it)."""
    return f"synthetic-{hash_key(_synthetic_params(cfg))}"


def _complete(out: str, cfg: DatasetConfig, num_scenes: int) -> bool:
    """True if ``out`` already holds scenes 0..num_scenes-1 made with these parameters.

    The generator checks the same itself, but only after building its shape library (seconds);
    this keeps a fully cached rerun fast. Scene folders are renamed into place complete, so their
    presence means they are whole.
    """
    try:
        params = json.loads((Path(out) / "synthetic.json").read_text())["params"]
    except (OSError, ValueError, KeyError, TypeError):
        return False
    want = _synthetic_params(cfg)
    if any(params.get(k) != v for k, v in want.items()):
        return False
    return all((Path(out) / "scenes" / f"scene_{i:04d}").is_dir() for i in range(num_scenes))


@task(name="dataset", task_run_name="dataset", **STAGE_TASK_OPTIONS, **RETRY_OPTIONS)
def dataset_task(artifacts: str, dataset: str, cfg: DatasetConfig, num_scenes: int) -> str:
    """The dataset root to read: ``dataset`` itself, or for ``synthetic`` the generated dataset.

    The synthetic dataset lives under the store's datasets folder and is generated (or extended
    to ``num_scenes`` scenes) only when missing; the generator is idempotent and renames each
    scene into place, so a killed run leaves nothing half-written.

    Raises:
        FileNotFoundError: ``dataset`` is neither ``synthetic`` nor an existing folder.
    """
    if dataset != "synthetic":
        from nvsgrasp.data.graspnet import dataset_root

        return str(dataset_root(dataset))
    from nvsgrasp.data.synthetic import generate_dataset

    out = os.path.join(ArtifactStore(artifacts).local_datasets_dir(), synthetic_dataset_name(cfg))
    log = logger()
    if _complete(out, cfg, num_scenes):
        log.info("%s: all %d scene(s) present", out, num_scenes)
        return os.path.abspath(out)
    generate_dataset(out, num_scenes=num_scenes, seed=cfg.synthetic_seed, width=cfg.synthetic_width,
                     height=cfg.synthetic_height, num_views=cfg.synthetic_views,
                     depth_noise=cfg.synthetic_depth_noise, progress=log.info)
    return os.path.abspath(out)
