"""sweep.json and a sweep's report folder: ``<root>/sweeps/<sweep_key>/{sweep.json, report/}`` (docs/storage.md).

A sweep (flows.sweep) runs the per-scene stage graph at every point of a grid of M real views, N
novel views and view strategies. Its artifacts live in the shared store like any run's; sweep.json
(:class:`storage.schema.SweepDoc`, checked on every read and write) records, per grid point and
scene, the artifacts it used, so ``nvsgrasp gc`` keeps them. The sweep key hashes the dataset, the
scenes, the profile, the config and the grid: rerunning the same sweep updates the same folder.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from storage import schema
from storage.keys import InvalidName, hash_key, validate_key
from storage.runs import REPORT_DIR, write_files_in
from storage.store import ArtifactError, ArtifactStore

SWEEP_JSON = "sweep.json"


def make_sweep_key(dataset: str, scenes: list[str], profile: str, config: Mapping[str, Any],
                   grid: Mapping[str, Any]) -> str:
    """16 hex digits identifying a sweep by its inputs (no time in it)."""
    return hash_key({"sweep": True, "dataset": dataset, "scenes": sorted(scenes), "profile": profile,
                     "config": config, "grid": grid})


def sweep_dir(store: ArtifactStore, sweep_key: str) -> str:
    return store.join("sweeps", validate_key(sweep_key, "sweep key"))


def sweep_report_dir(store: ArtifactStore, sweep_key: str) -> str:
    return store.join("sweeps", validate_key(sweep_key, "sweep key"), REPORT_DIR)


def write_sweep(store: ArtifactStore, doc: Mapping[str, Any]) -> str:
    """Validate and atomically write sweep.json; returns its path (or URL)."""
    problem = schema.check(schema.SweepDoc, doc)
    if problem:
        raise ValueError(f"sweep.json: {problem}")
    path = store.join("sweeps", validate_key(doc["sweep_key"], "sweep key"), SWEEP_JSON)
    store.write_file(path, json.dumps(doc, indent=2).encode())
    return store.uri_of(path)


def read_sweep(store: ArtifactStore, sweep_key: str) -> dict:
    """sweep.json of one sweep, validated.

    Raises:
        ArtifactError: missing, unreadable, not JSON or not of the schema (the message starts with its path).
    """
    path = store.join("sweeps", validate_key(sweep_key, "sweep key"), SWEEP_JSON)
    where = store.uri_of(path)
    try:
        doc = json.loads(store.fs.cat_file(path))
    except FileNotFoundError:
        raise ArtifactError(f"{where}: no such sweep (or one that stopped before writing it)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArtifactError(f"{where}: cannot read ({exc})") from None
    problem = schema.check(schema.SweepDoc, doc)
    if problem:
        raise ArtifactError(f"{where}: not a valid sweep.json ({problem})")
    return doc


def scan_sweeps(store: ArtifactStore) -> tuple[list[dict], list[str]]:
    """Every readable sweep.json (oldest first) and one problem line per unreadable sweep folder."""
    docs, problems = [], []
    for name in store.list_dirs(store.join("sweeps")):
        try:
            validate_key(name)
        except InvalidName:
            continue
        try:
            docs.append(read_sweep(store, name))
        except ArtifactError as exc:
            problems.append(str(exc))
    return sorted(docs, key=lambda d: d["created"]), problems


def write_sweep_report(store: ArtifactStore, sweep_key: str, files: Mapping[str, bytes]) -> dict[str, str]:
    """Write the sweep's report under ``sweeps/<key>/report/`` (manifest.json last; stale files removed)."""
    return write_files_in(store, sweep_report_dir(store, sweep_key), files)
