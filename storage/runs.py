"""run.json and the run's report folder: ``<root>/runs/<run_key>/{run.json, report/}`` (DESIGN.md §4).

run.json has exactly this schema::

    {"run_key": str, "created": ISO-8601 UTC, "dataset": str, "profile": str, "config": {...},
     "scenes": {scene_id: {"status": "completed" | "failed", "error": null | str,
                           "artifacts": {stage: {"key": str, "path": str}}}},
     "report": str | null}

The run key is a hash of what defines the run (dataset identity, scene ids, profile, resolved
config), so running the same thing again updates the same run folder instead of adding one.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

from storage.keys import hash_key, validate_file_name, validate_key, validate_scene_id, validate_stage
from storage.store import ArtifactError, ArtifactStore, sha256_hex

RUN_JSON = "run.json"
REPORT_DIR = "report"
RUN_FIELDS = ("run_key", "created", "dataset", "profile", "config", "scenes", "report")
SCENE_STATUSES = ("completed", "failed")


def make_run_key(dataset: str, scenes: list[str], profile: str, config: Mapping[str, Any]) -> str:
    """16 hex digits identifying a run by its inputs (no time in it, so a rerun is the same run)."""
    return hash_key({"dataset": dataset, "scenes": sorted(scenes), "profile": profile, "config": config})


def run_dir(store: ArtifactStore, run_key: str) -> str:
    return store._join("runs", validate_key(run_key, "run key"))


def report_dir(store: ArtifactStore, run_key: str) -> str:
    return store._join("runs", validate_key(run_key, "run key"), REPORT_DIR)


def run_json_path(store: ArtifactStore, run_key: str) -> str:
    return store._join("runs", validate_key(run_key, "run key"), RUN_JSON)


def validate_run(doc: Mapping[str, Any]) -> None:
    """Raise ValueError if ``doc`` is not a run.json document of the schema above."""
    keys = set(doc)
    if keys != set(RUN_FIELDS):
        raise ValueError(f"run.json: expected fields {sorted(RUN_FIELDS)}, got {sorted(keys)}")
    validate_key(doc["run_key"], "run.json run_key")
    if not isinstance(doc["scenes"], Mapping):
        raise ValueError("run.json: 'scenes' must be a mapping of scene id -> entry")
    for sid, entry in doc["scenes"].items():
        validate_scene_id(sid)
        if set(entry) != {"status", "error", "artifacts"}:
            raise ValueError(f"run.json: scene {sid}: expected fields status, error, artifacts; got {sorted(entry)}")
        if entry["status"] not in SCENE_STATUSES:
            raise ValueError(f"run.json: scene {sid}: status {entry['status']!r} not in {SCENE_STATUSES}")
        if entry["status"] == "failed" and not entry["error"]:
            raise ValueError(f"run.json: scene {sid}: a failed scene needs its error text")
        for stage, art in entry["artifacts"].items():
            validate_stage(stage)
            if set(art) != {"key", "path"}:
                raise ValueError(f"run.json: scene {sid}, stage {stage}: expected fields key, path")
            validate_key(art["key"], f"run.json scene {sid} stage {stage} key")


def write_run(store: ArtifactStore, doc: Mapping[str, Any]) -> str:
    """Validate and atomically write run.json; returns its path (or URL)."""
    validate_run(doc)
    path = run_json_path(store, doc["run_key"])
    store.write_file(path, json.dumps(doc, indent=2, sort_keys=False).encode())
    return store.uri_of(path)


def read_run(store: ArtifactStore, run_key: str) -> dict:
    path = run_json_path(store, run_key)
    try:
        doc = json.loads(store.fs.cat_file(path))
    except FileNotFoundError:
        raise ArtifactError(f"{store.uri_of(path)}: no such run") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{store.uri_of(path)}: not valid JSON ({exc})") from None
    return doc


def list_runs(store: ArtifactStore) -> list[dict]:
    """Every readable run.json under the root, oldest first (by ``created``)."""
    out = []
    for name in store._ls_dirs(store.runs_dir()):
        try:
            validate_key(name)
            out.append(read_run(store, name))
        except (ValueError, ArtifactError):
            continue
    return sorted(out, key=lambda d: d.get("created", ""))


REPORT_MANIFEST = "manifest.json"


def write_report_files(
    store: ArtifactStore, run_key: str, files: Mapping[str, bytes], report_key: str | None = None
) -> dict[str, str]:
    """Write the report under ``runs/<run_key>/report/``, then its manifest.json last.

    Names may have '/'-separated safe parts (``scenes/0000/grasps_nms.png``). Files of an earlier
    report that this one does not have are removed, so the folder always holds one report.

    Args:
        report_key: hash of everything the report was built from; :func:`current_report` compares it.

    Returns:
        relative name -> path (or URL) written.
    """
    base = report_dir(store, run_key)
    if REPORT_MANIFEST in files:
        raise ValueError(f"report file name {REPORT_MANIFEST!r} is reserved")
    out = {}
    for rel, data in files.items():
        parts = [validate_file_name(p) for p in rel.split("/")]
        path = os.path.join(base, *parts) if store.local else "/".join([base, *parts])
        store.write_file(path, data)
        out[rel] = store.uri_of(path)
    prefix = base.rstrip("/") + "/"
    for existing in store.fs.find(base):
        rel = existing[len(prefix):] if existing.startswith(prefix) else None
        if rel is not None and rel not in files and rel != REPORT_MANIFEST:
            store.fs.rm_file(existing)
    manifest = {"report_key": report_key,
                "files": {rel: {"size": len(b), "sha256": sha256_hex(b)} for rel, b in files.items()}}
    mpath = os.path.join(base, REPORT_MANIFEST) if store.local else f"{base}/{REPORT_MANIFEST}"
    store.write_file(mpath, json.dumps(manifest, indent=2, sort_keys=True).encode())
    return out


def current_report(store: ArtifactStore, run_key: str, report_key: str) -> dict[str, bytes] | None:
    """The report's files (relative name -> bytes) if it was built from ``report_key`` and is intact, else None."""
    base = report_dir(store, run_key)
    sep = os.sep if store.local else "/"
    try:
        manifest = json.loads(store.fs.cat_file(f"{base}{sep}{REPORT_MANIFEST}"))
    except (FileNotFoundError, ValueError):
        return None
    if manifest.get("report_key") != report_key:
        return None
    out = {}
    for rel, meta in manifest.get("files", {}).items():
        try:
            data = store.fs.cat_file(sep.join([base, *rel.split("/")]))
        except FileNotFoundError:
            return None
        if sha256_hex(data) != meta.get("sha256"):
            return None
        out[rel] = data
    return out
