"""gc: remove what no kept run or sweep uses (docs/storage.md, "gc"), through the store's public API."""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Iterator
from datetime import datetime

from storage.runs import run_created, run_dir, scan_runs
from storage.schema import parse_timestamp
from storage.store import ArtifactError, ArtifactStore
from storage.sweeps import scan_sweeps

__all__ = ["UnreadableRunWarning", "gc"]


class UnreadableRunWarning(UserWarning):
    """gc went on past a run.json or sweep.json it could not read (``ignore_unreadable_runs``)."""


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
    store = root if isinstance(root, ArtifactStore) else ArtifactStore(root)
    runs, sweeps = _readable_records(store, ignore_unreadable_runs)
    if not runs:
        return []
    horizon = max(run_created(d) for d in runs)
    kept = runs[len(runs) - keep_runs:] if keep_runs else []
    keep = _kept_artifacts(store, _scene_maps(kept, sweeps))
    doomed = [run_dir(store, d["run_key"]) for d in runs if d not in kept]
    doomed += _older_artifacts(store, keep, horizon)
    doomed += [p for p in store.leftovers() if _before(store.modified(p), horizon)]
    if not dry_run:
        _remove_all(store, doomed)
    return [store.uri_of(p) for p in doomed]


def _readable_records(store: ArtifactStore, ignore_unreadable: bool) -> tuple[list[dict], list[dict]]:
    """The readable runs (oldest first) and sweeps. Every sweep is kept (storage.sweeps), and an
    unreadable run.json or sweep.json could name any artifact: it stops gc unless ``ignore_unreadable``."""
    runs, run_problems = scan_runs(store)
    sweeps, sweep_problems = scan_sweeps(store)
    problems = [(p, "run") for p in run_problems] + [(p, "sweep") for p in sweep_problems]
    if problems and not ignore_unreadable:
        first, kind = problems[0]
        more = f" (and {len(problems) - 1} more unreadable run(s) or sweep(s))" if len(problems) > 1 else ""
        raise ArtifactError(f"{first}{more}; gc removed nothing: repair or delete that {kind} folder, "
                            "or pass --ignore-unreadable-runs")
    for problem, kind in problems:
        warnings.warn(f"{problem}; gc goes on without this {kind} (ignore_unreadable_runs): its folder is kept, "
                      "the artifacts it uses are not protected", UnreadableRunWarning, stacklevel=3)
    return runs, sweeps


def _scene_maps(runs: list[dict], sweeps: list[dict]) -> Iterator[dict]:
    """Every {scene: entry} map of these runs (the base reading's and the others') and sweeps (per point)."""
    for doc in runs:
        yield doc["scenes"]
        yield from (r["scenes"] for r in doc.get("readings", []))
    for doc in sweeps:
        yield from (p["scenes"] for p in doc["points"])


def _kept_artifacts(store: ArtifactStore, scene_maps: Iterable[dict]) -> set[tuple[str, str, str]]:
    """(scene, stage, key) of every artifact the entries name, and the per-view detections and
    network passes (tasks.stages.DETECT_VIEW, DETECT_NET) of every kept detect artifact."""
    keep: set[tuple[str, str, str]] = set()
    for scenes in scene_maps:
        for sid, entry in scenes.items():
            for st, art in entry["artifacts"].items():
                keep.add((sid, st, art["key"]))
    for sid, st, key in list(keep):
        if st == "detect" and store.check(st, sid, key, verify_hash=False).state == "valid":
            summary = store.manifest(store.ref(st, sid, key)).get("summary", {})
            keep.update((sid, "detect-view", vkey) for vkey in summary.get("view_keys", []))
            keep.update((sid, "detect-net", nkey) for nkey in summary.get("pass_keys", []))
    return keep


def _older_artifacts(store: ArtifactStore, keep: set[tuple[str, str, str]], horizon: datetime) -> list[str]:
    """The folders of the artifacts not kept whose age is before the horizon: a valid artifact's
    manifest ``created``, a corrupt one's latest file modification."""
    out = []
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
        if _before(created if created is not None else store.modified(adir), horizon):
            out.append(adir)
    return out


def _before(t: datetime | None, horizon: datetime) -> bool:
    return t is not None and t < horizon  # an unknown age counts as new


def _remove_all(store: ArtifactStore, doomed: list[str]) -> None:
    """Remove every path, after checking that each can be (so gc does not stop half-way)."""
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
