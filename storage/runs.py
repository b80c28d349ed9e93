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

import contextlib
import json
import os
import secrets
import shutil
import tempfile
import time
from collections.abc import Mapping
from datetime import UTC, datetime
from typing import Any

from storage import schema
from storage.keys import InvalidName, hash_key, validate_file_name, validate_key
from storage.store import ArtifactError, ArtifactStore, DiskFull, is_disk_full, mib, sha256_hex

RUN_JSON = "run.json"
REPORT_DIR = "report"


def make_run_key(dataset: str, scenes: list[str], profile: str, config: Mapping[str, Any]) -> str:
    """16 hex digits identifying a run by its inputs (no time in it, so a rerun is the same run)."""
    return hash_key({"dataset": dataset, "scenes": sorted(scenes), "profile": profile, "config": config})


def run_dir(store: ArtifactStore, run_key: str) -> str:
    return store.join("runs", validate_key(run_key, "run key"))


def report_dir(store: ArtifactStore, run_key: str) -> str:
    return store.join("runs", validate_key(run_key, "run key"), REPORT_DIR)


def run_json_path(store: ArtifactStore, run_key: str) -> str:
    return store.join("runs", validate_key(run_key, "run key"), RUN_JSON)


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
    for name in store.list_dirs(store.runs_dir()):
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


LOGS_DIR = "logs"


def command_log_path(artifacts: str, command: str) -> str:
    """Where a command's log file goes (``nvsgrasp run``'s Prefect lines; docs/storage.md, Layout):
    ``<root>/logs/<command>-<UTC YYYYmmddTHHMMSS>-<pid>.log`` for a local root (the folder is created);
    for a root that is not local (an fsspec URL), or a local one where the folder cannot be made or
    written (a bad root is the run's own check to report), the same name under
    ``tempfile.gettempdir()/nvsgrasp-logs/``. The file itself is not created."""
    name = f"{validate_file_name(command)}-{datetime.now(UTC):%Y%m%dT%H%M%S}-{os.getpid()}.log"
    try:
        store = ArtifactStore(artifacts)
        if store.local:
            folder = store.join(LOGS_DIR)
            os.makedirs(folder, exist_ok=True)
            if os.access(folder, os.W_OK | os.X_OK):
                return os.path.join(folder, name)
    except (OSError, ArtifactError, ValueError):
        pass
    folder = os.path.join(tempfile.gettempdir(), "nvsgrasp-logs")
    os.makedirs(folder, exist_ok=True)
    return os.path.join(folder, name)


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
    """:func:`write_report_files` into any report folder ``base`` (a sweep's too, storage.sweeps).

    On a local root the report is written whole into a hidden sibling folder
    (``.<name>.partial-<pid>-<random>``) and renamed onto ``base`` (the previous report moved aside
    first and removed after), so a failed write (a full disk, an interrupt) leaves the previous
    report, or none, never half of one; the partial folder is removed on failure, and one left by
    a killed process is removed by the next write after an hour. On object stores each file is one
    PUT, the manifest last.
    """
    if REPORT_MANIFEST in files:
        raise ValueError(f"report file name {REPORT_MANIFEST!r} is reserved")
    rels = {rel: [validate_file_name(p) for p in rel.split("/")] for rel in files}
    manifest = json.dumps({"report_key": report_key,
                           "files": {rel: {"size": len(b), "sha256": sha256_hex(b)} for rel, b in files.items()}},
                          indent=2, sort_keys=True).encode()
    try:
        if not store.local:
            return _write_files_remote(store, base, files, rels, manifest)
        return _write_files_local(store, base, files, rels, manifest)
    except OSError as exc:
        if not is_disk_full(exc):
            raise
        size = sum(map(len, files.values())) + len(manifest)
        raise DiskFull(f"{store.uri_of(base)}: no space left on device writing the report ({mib(size)} to write, "
                       f"{mib(store.free_bytes())} free; the previous report, if any, is kept)", needed=size) from exc


def _write_files_local(store: ArtifactStore, base: str, files: Mapping[str, bytes], rels: Mapping[str, list[str]],
                       manifest: bytes) -> dict[str, str]:
    base = base.rstrip(os.sep)
    parent, name = os.path.split(base)
    os.makedirs(parent, exist_ok=True)
    _remove_stale_partials(parent, name)
    token = f"{os.getpid()}-{secrets.token_hex(4)}"
    tmp = os.path.join(parent, f".{name}{_PARTIAL}{token}")
    old = os.path.join(parent, f".{name}{_OLD}{token}")
    try:
        for rel, data in files.items():
            store.write_file(os.path.join(tmp, *rels[rel]), data)
        store.write_file(os.path.join(tmp, REPORT_MANIFEST), manifest)  # (also when there are no files)
        for _attempt in range(5):
            if os.path.exists(base):
                with contextlib.suppress(FileNotFoundError):  # (a concurrent writer moved it first)
                    os.rename(base, old if not os.path.exists(old) else f"{old}-{secrets.token_hex(2)}")
            try:
                os.rename(tmp, base)
                break
            except OSError:
                if not os.path.exists(base):
                    raise
                # a concurrent writer of the same report put its copy in place first: move it aside, retry
        else:
            raise ArtifactError(f"{base}: could not move the new report into place after 5 attempts")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if os.path.exists(old) and not os.path.exists(base):
            with contextlib.suppress(OSError):
                os.rename(old, base)  # the new report could not be put in place: keep the previous one
        for entry in os.listdir(parent):
            if entry.startswith(f".{name}{_OLD}{token}"):
                shutil.rmtree(os.path.join(parent, entry), ignore_errors=True)
    return {rel: store.uri_of(os.path.join(base, *rels[rel])) for rel in files}


_PARTIAL, _OLD = ".partial-", ".old-"
_STALE_PARTIAL_S = 3600.0


def _remove_stale_partials(parent: str, name: str) -> None:
    """Remove report folders of ``parent`` that a killed writer left (older than an hour)."""
    now = time.time()
    for entry in os.listdir(parent):
        if entry.startswith((f".{name}{_PARTIAL}", f".{name}{_OLD}")):
            path = os.path.join(parent, entry)
            with contextlib.suppress(OSError):
                if now - os.stat(path).st_mtime > _STALE_PARTIAL_S:
                    shutil.rmtree(path, ignore_errors=True)


def _write_files_remote(store: ArtifactStore, base: str, files: Mapping[str, bytes], rels: Mapping[str, list[str]],
                        manifest: bytes) -> dict[str, str]:
    """Object stores: each file one PUT, then the earlier report's extra files removed, the manifest last."""
    out = {}
    for rel, data in files.items():
        path = "/".join([base, *rels[rel]])
        store.write_file(path, data)
        out[rel] = store.uri_of(path)
    prefix = base.rstrip("/") + "/"
    for existing in store.fs.find(base):
        rel = existing[len(prefix):] if existing.startswith(prefix) else None
        if rel is not None and rel not in files and rel != REPORT_MANIFEST:
            store.fs.rm_file(existing)
    store.write_file(f"{base}/{REPORT_MANIFEST}", manifest)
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
