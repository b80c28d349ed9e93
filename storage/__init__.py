"""The artifact store (DESIGN.md §4): keys, manifests, atomic writes, codecs, run.json.

This package owns every artifact path and file format. It imports neither Prefect nor torch.
The functions below back the ``nvsgrasp artifacts ls|show|path|gc`` commands.
"""

from __future__ import annotations

import os
from typing import Any

from storage.keys import InvalidName, artifact_key, hash_key, scene_dir_name, validate_key, validate_scene_id
from storage.runs import list_runs, make_run_key, read_run, report_dir, run_dir, write_report_files, write_run
from storage.store import (
    MANIFEST,
    ArtifactError,
    ArtifactRef,
    ArtifactStatus,
    ArtifactStore,
    CorruptArtifactWarning,
)

__all__ = [
    "ArtifactError", "ArtifactRef", "ArtifactStatus", "ArtifactStore", "CorruptArtifactWarning", "InvalidName",
    "artifact_key", "artifact_path", "gc", "hash_key", "list_artifacts", "list_runs", "make_run_key",
    "read_run", "report_dir", "run_dir", "scene_dir_name", "show_artifact", "write_report_files", "write_run",
]


def _store(root: str | os.PathLike | ArtifactStore) -> ArtifactStore:
    return root if isinstance(root, ArtifactStore) else ArtifactStore(root)


def list_artifacts(
    root: str | os.PathLike | ArtifactStore, scene: str | None = None, stage: str | None = None
) -> list[dict]:
    """Every artifact directory under the root, optionally filtered, sorted by scene, stage, created.

    Sizes are checked against the manifest (cheap); ``show_artifact`` verifies the sha256.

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
            doc = store.manifest(store.ref(st, sc, key))
            row.update(created=doc.get("created"), duration_s=doc.get("duration_s"),
                       size=sum(int(f["size"]) for f in doc["files"].values()))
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
    """Path (or URL) of an artifact's folder, or of one of its payload files when ``file`` is given."""
    store = _store(root)
    key = _resolve_key(store, stage, scene, key_or_latest)
    adir = store.artifact_dir(stage, scene, key)
    return store.uri_of(store._file(adir, file) if file else adir)


def gc(root: str | os.PathLike | ArtifactStore, keep_runs: int = 1, dry_run: bool = False) -> list[str]:
    """Delete what the newest ``keep_runs`` runs do not use.

    Removed: run folders older than the newest ``keep_runs``; artifacts no kept run.json refers to;
    corrupt artifacts; temporary/trash folders of interrupted writes. Do not run it while a flow
    writes to the same root (a writer's temporary folder would be deleted under it).

    Returns:
        the paths (or URLs) removed, or that would be removed when ``dry_run``.
    """
    if keep_runs < 0:
        raise ValueError(f"keep_runs must be >= 0, got {keep_runs}")
    store = _store(root)
    runs = list_runs(store)
    kept = runs[len(runs) - keep_runs:] if keep_runs else []
    keep: set[tuple[str, str, str]] = set()
    for doc in kept:
        for sid, entry in doc.get("scenes", {}).items():
            for st, art in entry.get("artifacts", {}).items():
                keep.add((sid, st, art.get("key")))
    doomed = [run_dir(store, d["run_key"]) for d in runs if d not in kept]
    for sc, st, key in store.iter_artifacts():
        if (sc, st, key) not in keep or store.check(st, sc, key, verify_hash=False).state != "valid":
            doomed.append(store.artifact_dir(st, sc, key))
    doomed += store.leftovers()
    if not dry_run:
        for path in doomed:
            store.remove(path)
    return [store.uri_of(p) for p in doomed]
