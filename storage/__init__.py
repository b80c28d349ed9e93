"""The artifact store (docs/storage.md): keys, manifests, atomic writes, codecs, run.json.

This package owns every artifact path and file format. It imports neither Prefect nor torch.
The functions below back the ``nvsgrasp artifacts ls|show|path|gc`` commands.
"""

from __future__ import annotations

import os
import warnings
from datetime import datetime
from typing import Any

from storage.keys import InvalidName, artifact_key, hash_key, scene_dir_name, validate_key
from storage.runs import (
    list_runs,
    make_run_key,
    read_run,
    report_dir,
    run_created,
    run_dir,
    scan_runs,
    write_report_files,
    write_run,
)
from storage.schema import parse_timestamp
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


class UnreadableRunWarning(UserWarning):
    """gc went on past a run.json or sweep.json it could not read (``ignore_unreadable_runs``)."""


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


def gc(
    root: str | os.PathLike | ArtifactStore, keep_runs: int = 1, dry_run: bool = False,
    ignore_unreadable_runs: bool = False,
) -> list[str]:
    """Delete what no kept run uses and nothing that a run newer than the newest recorded one may use.

    The rule (docs/storage.md, "gc"). Let the *horizon* be the ``created`` time of the newest readable
    run.json. Removed are exactly:

    * the readable runs older than the newest ``keep_runs`` (their folders);
    * artifacts no kept run names whose age is before the horizon: for a valid artifact the
      manifest's ``created``, for a corrupt one the latest modification time of its files;
    * ``.tmp-``/``.trash-`` folders of interrupted writes last modified before the horizon.

    With no readable run there is no horizon and no artifact or folder is removed. Anything whose
    age is unknown counts as new. A run folder whose run.json is missing, unreadable or not of the
    schema stops gc before anything is removed, since the artifacts that run uses cannot be known;
    so does a sweep folder whose sweep.json is. With ``ignore_unreadable_runs`` gc warns
    (:class:`UnreadableRunWarning`) and goes on as if that run or sweep named no artifact, and never
    removes its folder. Before removing anything, every
    folder involved is checked for write permission (local roots), so that gc does not stop half-way.

    Returns:
        the paths (or URLs) removed, or that would be removed when ``dry_run``.

    Raises:
        ArtifactError: an unreadable run or sweep (without ``ignore_unreadable_runs``), or a path that cannot be
            removed; the message starts with the path.
    """
    if keep_runs < 0:
        raise ValueError(f"keep_runs must be >= 0, got {keep_runs}")
    store = _store(root)
    # Every sweep is kept (storage.sweeps): its points' artifacts with those of the kept runs. An
    # unreadable sweep.json could name any artifact, so it stops gc exactly as an unreadable run.json.
    from storage.sweeps import scan_sweeps

    runs, run_problems = scan_runs(store)
    sweeps, sweep_problems = scan_sweeps(store)
    problems = [(p, "run") for p in run_problems] + [(p, "sweep") for p in sweep_problems]
    if problems and not ignore_unreadable_runs:
        first, kind = problems[0]
        more = f" (and {len(problems) - 1} more unreadable run(s) or sweep(s))" if len(problems) > 1 else ""
        raise ArtifactError(f"{first}{more}; gc removed nothing: repair or delete that {kind} folder, "
                            "or pass --ignore-unreadable-runs")
    for problem, kind in problems:
        warnings.warn(f"{problem}; gc goes on without this {kind} (ignore_unreadable_runs): its folder is kept, "
                      "the artifacts it uses are not protected", UnreadableRunWarning, stacklevel=2)
    if not runs:
        return []
    horizon = max(run_created(d) for d in runs)
    kept = runs[len(runs) - keep_runs:] if keep_runs else []
    keep: set[tuple[str, str, str]] = set()
    for doc in kept:  # the scenes' artifacts and those of the run's other readings
        for scenes in [doc["scenes"], *(r["scenes"] for r in doc.get("readings", []))]:
            for sid, entry in scenes.items():
                for st, art in entry["artifacts"].items():
                    keep.add((sid, st, art["key"]))
    for doc in sweeps:
        for point in doc["points"]:
            for sid, entry in point["scenes"].items():
                for st, art in entry["artifacts"].items():
                    keep.add((sid, st, art["key"]))
    for sid, st, key in list(keep):  # a kept detect artifact's per-view detections (tasks.stages.DETECT_VIEW)
        if st == "detect" and store.check(st, sid, key, verify_hash=False).state == "valid":
            for vkey in store.manifest(store.ref(st, sid, key)).get("summary", {}).get("view_keys", []):
                keep.add((sid, "detect-view", vkey))
    doomed = [run_dir(store, d["run_key"]) for d in runs if d not in kept]

    def older(t: datetime | None) -> bool:
        return t is not None and t < horizon

    for sc, st, key in store.iter_artifacts():
        if (sc, st, key) in keep:
            continue
        adir = store.artifact_dir(st, sc, key)
        created = None
        if store.check(st, sc, key, verify_hash=False).state == "valid":
            try:
                created = parse_timestamp(store.manifest(store.ref(st, sc, key))["created"])
            except ArtifactError:  # changed since the check: judged as corrupt
                pass
        if created is None:
            created = store.modified(adir)
        if older(created):
            doomed.append(adir)
    doomed += [p for p in store.leftovers() if older(store.modified(p))]
    if not dry_run:
        for path in doomed:
            problem = store.unwritable(path)
            if problem:
                raise ArtifactError(f"{problem}; gc removed nothing (cannot remove {store.uri_of(path)})")
        for i, path in enumerate(doomed):
            try:
                store.remove(path)
            except OSError as exc:
                raise ArtifactError(f"{store.uri_of(path)}: cannot remove ({exc.strerror or exc}); "
                                    f"gc removed {i} of {len(doomed)} paths before it") from None
    return [store.uri_of(p) for p in doomed]
