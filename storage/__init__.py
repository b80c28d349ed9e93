"""The artifact store (docs/storage.md): keys, manifests, atomic writes, codecs, run.json.

This package owns every artifact path and file format. It imports neither Prefect nor torch.
The functions below back the ``nvsgrasp artifacts ls|show|path|gc`` commands.
"""

from __future__ import annotations

import os
from typing import Any

from storage.gc import UnreadableRunWarning, gc
from storage.keys import InvalidName, artifact_key, hash_key, scene_dir_name, validate_key
from storage.runs import (
    list_runs,
    make_run_key,
    read_run,
    report_dir,
    run_dir,
    scan_runs,
    write_report_files,
    write_run,
)
from storage.store import (
    ArtifactError,
    ArtifactRef,
    ArtifactStatus,
    ArtifactStore,
    CorruptArtifactWarning,
    warn_corrupt,
)

__all__ = [
    "ArtifactError",
    "ArtifactRef",
    "ArtifactStatus",
    "ArtifactStore",
    "CorruptArtifactWarning",
    "InvalidName",
    "UnreadableRunWarning",
    "artifact_key",
    "artifact_path",
    "gc",
    "hash_key",
    "latest_run_key",
    "list_artifacts",
    "list_runs",
    "make_run_key",
    "read_run",
    "report_dir",
    "run_dir",
    "scan_runs",
    "scene_dir_name",
    "show_artifact",
    "write_report_files",
    "write_run",
]


def _store(root: str | os.PathLike | ArtifactStore) -> ArtifactStore:
    return root if isinstance(root, ArtifactStore) else ArtifactStore(root)


def list_artifacts(
    root: str | os.PathLike | ArtifactStore, scene: str | None = None, stage: str | None = None
) -> list[dict]:
    """Every artifact directory under the root, optionally filtered, sorted by scene, stage, created.

    Sizes are checked against the manifest (cheap); ``show_artifact`` verifies the sha256. An artifact
    whose manifest is missing, unreadable or not of the schema is listed as corrupt, with the problem.

    Returns:
        dicts with scene, stage, key, status (valid/corrupt), created, duration_s, size (bytes of payload), path
        and problem (None unless corrupt).
    """
    store = _store(root)
    out = []
    for sc, st, key in store.iter_artifacts(scene=scene, stage=stage):
        status = store.check(st, sc, key, verify_hash=False)
        row: dict[str, Any] = {
            "scene": sc, "stage": st, "key": key, "status": status.state, "created": None,
            "duration_s": None, "size": None, "path": store.uri_of(store.artifact_dir(st, sc, key)),
            "problem": status.problem,
        }
        if status.state == "valid":
            try:
                doc = store.manifest(store.ref(st, sc, key))
            except ArtifactError as exc:  # changed since the check
                row.update(status="corrupt", problem=str(exc))
            else:
                row.update(created=doc["created"], duration_s=doc.get("duration_s"),
                           size=sum(f["size"] for f in doc["files"].values()))
        out.append(row)
    return sorted(out, key=lambda r: (r["scene"], r["stage"], r["created"] or ""))


def _resolve_key(store: ArtifactStore, stage: str, scene: str, key_or_latest: str) -> str:
    if key_or_latest != "latest":
        return validate_key(key_or_latest)
    rows = [r for r in list_artifacts(store, scene=scene, stage=stage) if r["status"] == "valid"]
    if not rows:
        raise ArtifactError(f"{store.uri_of(store.stage_dir(scene, stage))}: no valid {stage} artifact for scene {scene}")
    return max(rows, key=lambda r: r["created"] or "")["key"]


def show_artifact(root: str | os.PathLike | ArtifactStore, stage: str, scene: str, key_or_latest: str = "latest") -> dict:
    """The manifest of one artifact plus ``path``, ``status`` (sha256 verified) and ``problem``.

    Args:
        key_or_latest: a 16-hex key, or ``latest`` for the most recently created valid artifact.

    Raises:
        ArtifactError: no such artifact (the message names the folder).
    """
    store = _store(root)
    key = _resolve_key(store, stage, scene, key_or_latest)
    status = store.check(stage, scene, key)
    adir = store.artifact_dir(stage, scene, key)
    if status.state == "missing":
        raise ArtifactError(f"{store.uri_of(adir)}: no such artifact")
    doc: dict[str, Any] = {}
    try:
        doc = store.manifest(store.ref(stage, scene, key))
    except (ArtifactError, OSError, FileNotFoundError):
        pass
    doc.update(path=store.uri_of(adir), status=status.state, problem=status.problem)
    return doc


def artifact_path(
    root: str | os.PathLike | ArtifactStore, stage: str, scene: str, key_or_latest: str = "latest",
    file: str | None = None,
) -> str:
    """Path (or URL) of an artifact's folder, or of one of its payload files when ``file`` is given.

    The artifact is verified (sha256 of every payload against the manifest); a corrupt one is still
    located, with a :class:`CorruptArtifactWarning` naming the problem.

    Raises:
        ArtifactError: no such artifact (the message names the folder).
    """
    store = _store(root)
    key = _resolve_key(store, stage, scene, key_or_latest)
    adir = store.artifact_dir(stage, scene, key)
    status = store.check(stage, scene, key)
    if status.state == "missing":
        raise ArtifactError(f"{store.uri_of(adir)}: no such artifact")
    if status.state == "corrupt":
        warn_corrupt(f"corrupt artifact: {status.problem}")
    return store.uri_of(store._file(adir, file) if file else adir)


def latest_run_key(root: str | os.PathLike | ArtifactStore) -> str:
    """The key of the newest run (by ``created``).

    Raises:
        ArtifactError: there is no run, or some run.json cannot be read (naming it), so that which run
            is the newest cannot be known.
    """
    store = _store(root)
    runs = list_runs(store)
    if not runs:
        raise ArtifactError(f"{store.uri_of(store.runs_dir())}: no runs (no runs/<run_key>/run.json)")
    return runs[-1]["run_key"]
