"""What every stage task shares: the key → reuse-or-compute → save protocol, versions, retry policy.

A stage task body is always the same five steps (docs/flow.md, Stage tasks): compute the artifact key, return
the existing artifact if it is valid, otherwise call one nvsgrasp function, save the payload
through storage, return an :class:`~storage.ArtifactRef`. :func:`run_stage` is those steps; the
task modules only say which nvsgrasp function to call and how to encode its output.
"""

from __future__ import annotations

import logging
import math
import os
import platform
import socket
import sys
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

from prefect import get_run_logger
from prefect.cache_policies import NO_CACHE
from prefect.exceptions import MissingContextError

from storage import ArtifactRef, ArtifactStore, artifact_key
from storage.store import timed
from tasks.graph import version_of

#: Options every stage task shares: the artifact store is the only cache (docs/flow.md), so Prefect
#: neither caches nor persists results; Prefect still records each task run and its state.
STAGE_TASK_OPTIONS: dict[str, Any] = {"cache_policy": NO_CACHE, "persist_result": False}


@dataclass(frozen=True)
class SceneInput:
    """Where a scene's input files are: the dataset root, the scene id and the camera."""

    dataset_root: str
    scene_id: int
    camera: str = "realsense"


def logger() -> logging.Logger | logging.LoggerAdapter:
    """Prefect's run logger inside a task or flow (shows in the UI), the 'tasks' logger outside."""
    try:
        return get_run_logger()
    except MissingContextError:
        return logging.getLogger("tasks")


def is_transient(exc: BaseException) -> bool:
    """Failures worth retrying: I/O timeouts, dropped connections, CUDA out-of-memory.

    A deterministic bug or bad input (ValueError, DatasetError, shape errors) is not: it fails
    once, loudly, with its message.
    """
    if isinstance(exc, (TimeoutError, ConnectionError)):
        return True
    text = str(exc).lower()
    return "cuda" in text and "out of memory" in text


def retry_if_transient(task: Any, task_run: Any, state: Any) -> bool:
    """Prefect ``retry_condition_fn``: retry only when :func:`is_transient` says so."""
    try:
        state.result()
    except BaseException as exc:  # noqa: BLE001 (the task's own exception, whatever it is, re-raised by Prefect)
        return is_transient(exc)
    return False


#: Retry settings for stage tasks (transient causes only).
RETRY_OPTIONS: dict[str, Any] = {"retries": 2, "retry_delay_seconds": 5, "retry_condition_fn": retry_if_transient}


@lru_cache(maxsize=1)
def code_versions() -> dict[str, str]:
    """Versions recorded in every manifest (what computed the artifact)."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("nvsgrasp", "numpy", "torch", "open3d", "pandas", "pyarrow"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return out


def _dask_worker() -> Any:
    """The Dask worker running this code, or None (distributed is imported only where one runs)."""
    dist = sys.modules.get("distributed")
    if dist is None:
        return None
    try:
        return dist.get_worker()
    except ValueError:  # not inside a worker's task
        return None


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def torch_threads_for(n: int) -> int:
    """The intra-op threads a torch stage uses for ``run.torch_threads = n`` (docs/flow.md, Task runners).

    In the flow's own process (the threads runner): ``n``. Inside a Dask worker, at most the
    worker's share of the cores per task: ``min(n, max(1, usable cores // worker nthreads))`` —
    a worker runs ``nthreads`` tasks at once in one process, and torch's thread count is
    process-global, so ``nthreads × threads`` never exceeds the cores the process may use
    (``os.sched_getaffinity``: a CPU set given with taskset or a cgroup counts).
    """
    worker = _dask_worker()
    if worker is None:
        return n
    return min(n, max(1, _usable_cores() // max(1, int(worker.state.nthreads))))


_threads_used = threading.local()


def set_torch_threads(n: int) -> None:
    """torch intra-op threads for this stage: :func:`torch_threads_for` ``(n)`` (process-global; every
    task of one process computes the same value). Recorded in the artifact's manifest (``computed_by``)."""
    import torch

    n = torch_threads_for(n)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    _threads_used.value = n


def computed_by() -> dict[str, Any]:
    """Where this task runs, for the manifest: host, process id, the Dask worker's address (when in one)."""
    worker = _dask_worker()
    out: dict[str, Any] = {"host": socket.gethostname(), "pid": os.getpid()}
    if worker is not None:
        out["dask_worker"] = str(worker.address)
    return out


def _plain(value: Any) -> Any:
    """Summary figures as strict JSON: numpy scalars to Python, NaN/inf to None (null)."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def run_stage(
    store: ArtifactStore,
    stage: str,
    scene: str,
    config: Mapping[str, Any],
    upstream: Mapping[str, ArtifactRef],
    compute: Callable[[], tuple[dict[str, bytes], dict[str, Any]]],
    fingerprint: str | None = None,
    inputs: Mapping[str, Any] | None = None,
    log_level: int = logging.INFO,
) -> ArtifactRef:
    """Return the valid artifact for these inputs, computing and saving it if needed.

    Args:
        stage: artifact name (``post-nms``); its version is its stage's in tasks.graph.
        config: the stage's own config as plain data (part of the key and of the manifest).
        upstream: upstream stage name -> ref (their keys are part of the key).
        fingerprint: the scene's input fingerprint, for the stage that reads the scene description
            (load); every later key chains to load's through ``upstream``.
        compute: called only when no valid artifact exists; returns (payload files, summary figures).
        inputs: extra facts for the manifest's ``inputs`` (not part of the key).
        log_level: of the "reusing" / "computed" lines (the per-view detections log theirs at DEBUG:
            dozens per scene; their stage's own line counts them).
    """
    version = version_of(stage)
    up_keys = {name: ref.key for name, ref in upstream.items()}
    key = artifact_key(stage, version, config, up_keys, fingerprint)
    log = logger()
    status = store.check(stage, scene, key)
    if status.state == "valid":
        log.log(log_level, "%s/%s: reusing artifact %s", scene, stage, key)
        return store.ref(stage, scene, key)
    if status.state == "corrupt":
        log.warning("%s/%s: corrupt artifact ignored and recomputed: %s", scene, stage, status.problem)
    _threads_used.value = None
    with timed() as t:
        files, summary = compute()
    where = computed_by()
    if getattr(_threads_used, "value", None) is not None:  # a torch stage: the threads it used
        where["torch_threads"] = _threads_used.value
    manifest = {
        "stage_version": version,
        "inputs": {"upstream": up_keys, **({"fingerprint": fingerprint} if fingerprint else {}), **dict(inputs or {})},
        "config": dict(config),
        "code_version": code_versions(),
        "duration_s": round(t.seconds, 4),
        "summary": _plain(summary),
        "computed_by": where,
    }
    ref = store.save(stage, scene, key, files, manifest)
    log.log(log_level, "%s/%s: computed artifact %s in %.2f s", scene, stage, key, t.seconds)
    return ref
