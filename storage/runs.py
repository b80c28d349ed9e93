"""run.json and the run's report folder: ``<root>/runs/<run_key>/{run.json, report/}`` (docs/storage.md).

run.json has exactly this schema (:class:`storage.schema.RunDoc`; checked on every read and write)::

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
from collections.abc import Mapping
from datetime import datetime
from typing import Any

from storage import schema
from storage.keys import InvalidName, hash_key, validate_file_name, validate_key
from storage.store import ArtifactError, ArtifactStore, sha256_hex

RUN_JSON = "run.json"
REPORT_DIR = "report"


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
    problem = schema.check(schema.RunDoc, doc)
    if problem:
        raise ValueError(f"run.json: {problem}")


def write_run(store: ArtifactStore, doc: Mapping[str, Any]) -> str:
    """Validate and atomically write run.json; returns its path (or URL)."""
    validate_run(doc)
    path = run_json_path(store, doc["run_key"])
    store.write_file(path, json.dumps(doc, indent=2, sort_keys=False).encode())
    return store.uri_of(path)


def read_run(store: ArtifactStore, run_key: str) -> dict:
    """run.json of one run, validated against the schema.

    Raises:
        ArtifactError: no such run, or run.json missing, unreadable, not JSON or not of the schema; the
            message starts with run.json's path.
    """
    path = run_json_path(store, run_key)
    where = store.uri_of(path)
    try:
        raw = store.fs.cat_file(path)
    except FileNotFoundError:
        if store.fs.isdir(run_dir(store, run_key)):
            raise ArtifactError(f"{where}: missing (a run still in progress, or one that stopped before "
                                "writing it)") from None
        raise ArtifactError(f"{where}: no such run") from None
    except OSError as exc:
        raise ArtifactError(f"{where}: cannot read ({exc.strerror or type(exc).__name__})") from None
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{where}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise ArtifactError(f"{where}: not a run.json (expected a JSON object, got {type(doc).__name__})")
    problem = schema.check(schema.RunDoc, doc)
    if problem:
        raise ArtifactError(f"{where}: not a valid run.json ({problem})")
    if doc["run_key"] != run_key:
        raise ArtifactError(f"{where}: describes run {doc['run_key']}, but lies in the folder of run {run_key}")
    return doc


def run_created(doc: Mapping[str, Any]) -> datetime:
    """A validated run's ``created`` as an aware datetime."""
    return schema.parse_timestamp(doc["created"])


def scan_runs(store: ArtifactStore) -> tuple[list[dict], list[str]]:
    """Every run folder under ``<root>/runs``: the readable run.json documents, oldest first (by
    ``created``), and one problem line (starting with the path) per run folder whose run.json is
    missing, unreadable or not of the schema. Folders whose names are not run keys are not runs."""
    runs, problems = [], []
    for name in store._ls_dirs(store.runs_dir()):
        try:
            validate_key(name)
        except InvalidName:
            continue
        try:
            runs.append(read_run(store, name))
        except ArtifactError as exc:
            problems.append(str(exc))
    return sorted(runs, key=run_created), problems


def list_runs(store: ArtifactStore) -> list[dict]:
    """Every run.json under the root, oldest first (by ``created``).

    Raises:
        ArtifactError: some run folder's run.json is missing, unreadable or not of the schema (naming
            it): which run is the newest cannot be known then.
    """
    runs, problems = scan_runs(store)
    if problems:
        more = f" (and {len(problems) - 1} more unreadable run(s))" if len(problems) > 1 else ""
        raise ArtifactError(problems[0] + more)
    return runs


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
    return write_files_in(store, report_dir(store, run_key), files, report_key)


def write_files_in(store: ArtifactStore, base: str, files: Mapping[str, bytes], report_key: str | None = None
                   ) -> dict[str, str]:
    """:func:`write_report_files` into any report folder ``base`` (a sweep's too, storage.sweeps)."""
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
    if schema.check(schema.ReportManifest, manifest) is not None:
        return None  # malformed: the report is rebuilt
    if manifest["report_key"] != report_key:
        return None
    out = {}
    for rel, meta in manifest["files"].items():
        try:
            data = store.fs.cat_file(sep.join([base, *rel.split("/")]))
        except FileNotFoundError:
            return None
        if sha256_hex(data) != meta["sha256"]:
            return None
        out[rel] = data
    return out
