"""The Detector protocol and the helpers every detector shares (input checks, seeded sampling,
memory bounds, provenance). The entry points that choose a detector and feed it, ``detect_views``,
``detect_cloud`` and ``prepare_view_cloud``, are in :mod:`nvsgrasp.detect.pipeline`, above the
registry (so this module imports no detector, and the detectors import it).

A detector maps a cloud in a gravity-aligned, z-up frame (metres) to grasps in that same frame,
in GraspNet's 17-column convention (:class:`~nvsgrasp.grasps.GraspSet`).

Memory bounds: every step whose cost grows faster than its input (pair searches, neighbour lists)
sees at most a configured number of points (``cfg.max_input_points`` for a user cloud,
``cfg.contact_graspnet.reestimate_max_points`` and ``cfg.contact_graspnet.reestimate_max_pairs``, ``cfg.antipodal.max_points``) and
holds at most about ``cfg.neighbour_batch_pairs`` neighbour pairs at once. A step that subsamples its cloud says so
with a :class:`CloudSubsampledWarning` ("cloud of N points subsampled to M for <step>
(detect.<field>)"); below the bounds nothing changes.
"""

from __future__ import annotations

import warnings
from typing import Protocol, runtime_checkable

import numpy as np

from nvsgrasp.config import DetectConfig
from nvsgrasp.grasps import VIEW_KINDS, GraspSet

__all__ = [
    "CloudSubsampledWarning",
    "Detector",
    "bound_points",
    "check_points",
    "neighbour_batches",
    "sample_points",
    "view_seed",
    "with_provenance",
]


@runtime_checkable
class Detector(Protocol):
    """A 6-DoF grasp detector.

    Attributes:
        name: registry name, written to every grasp's ``detector`` column.
        keep_table: whether the input preparation keeps the table top (see module docstring).
    """

    name: str
    keep_table: bool

    def detect(
        self, points: np.ndarray, colors: np.ndarray | None, cfg: DetectConfig, T_scene_cam: np.ndarray | None = None
    ) -> GraspSet:
        """Grasps for ``points`` (N, 3) float32 m, z-up frame, ``colors`` (N, 3) float32 in [0, 1] or None.

        Args:
            cfg: :class:`nvsgrasp.config.DetectConfig`.
            T_scene_cam: (4, 4) pose of the camera that saw the cloud, if known; only detectors that
                work in a camera frame use it.

        Returns:
            GraspSet in the same frame, GraspNet convention, best first, at most
            ``cfg.max_grasps_per_view`` rows, provenance ``detector`` set (view fields left empty).
        """
        ...


def check_points(points: np.ndarray, name: str = "points") -> np.ndarray:
    """Validate an (N, 3) finite cloud and return it as float32."""
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array, got shape {p.shape}")
    if not np.issubdtype(p.dtype, np.number):
        raise ValueError(f"{name}: expected numbers, got dtype {p.dtype}")
    p = p.astype(np.float32, copy=False)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name}: contains {int((~np.isfinite(p)).any(1).sum())} non-finite point(s)")
    return p


class CloudSubsampledWarning(UserWarning):
    """A detection step saw a seeded random subsample of its cloud, to keep its memory bounded."""


def bound_points(n: int, max_points: int | None, seed: int, step: str, field: str) -> np.ndarray | None:
    """Indices (sorted) of a seeded random subsample of ``max_points`` of ``n`` points, or None if n fits.

    Used before every step whose memory grows faster than its cloud. When it subsamples it warns
    (:class:`CloudSubsampledWarning`): "cloud of N points subsampled to M for ``step`` (detect.``field``)".
    The sample is drawn from its own generator (``default_rng(seed)``), so a detector's other random
    choices are the same as without the bound; sorted, so the cloud keeps its order.
    """
    if max_points is None or n <= max_points:
        return None
    warnings.warn(
        f"cloud of {n:,} points subsampled to {max_points:,} for {step} (detect.{field})",
        CloudSubsampledWarning,
        stacklevel=3,
    )
    idx = np.random.default_rng(seed).choice(n, size=int(max_points), replace=False, shuffle=False)
    idx.sort()
    return idx.astype(np.int64, copy=False)


def neighbour_batches(counts: np.ndarray, max_pairs: int) -> list[tuple[int, int]]:
    """Split queries 0..len(counts) into consecutive ranges of at most ``max_pairs`` neighbours each.

    ``counts`` is each query's neighbour count; a range holds at least one query (so one query with
    more neighbours than ``max_pairs`` gets a range of its own). Neighbour lists fetched range by
    range then never hold much more than ``max_pairs`` entries at once, however dense the cloud.
    """
    counts = np.asarray(counts, dtype=np.int64)
    n = len(counts)
    cum = np.concatenate([[0], np.cumsum(counts)])
    out = []
    i = 0
    while i < n:
        j = int(np.searchsorted(cum, cum[i] + max_pairs, side="right")) - 1
        j = min(max(j, i + 1), n)
        out.append((i, j))
        i = j
    return out


def sample_points(n: int, num: int, rng: np.random.Generator, min_points: int = 0) -> np.ndarray:
    """Indices of a seeded random sample of ``num`` of ``n`` points, in random order.

    Without replacement when ``n >= num``; otherwise all ``n`` points shuffled, plus random
    duplicates only if ``n < min_points`` (a network that needs at least that many). Empty if n = 0.
    """
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if n >= num:
        return rng.choice(n, size=num, replace=False).astype(np.int64)
    idx = rng.permutation(n)
    if n < min_points:
        idx = np.concatenate([idx, rng.integers(0, n, size=min_points - n)])
    return idx.astype(np.int64)


def view_seed(seed: int, view_id: int) -> int:
    """Per-view seed, so that a view's grasps do not depend on which other views are processed."""
    return int(np.random.SeedSequence([int(seed), int(view_id) & 0x7FFFFFFF]).generate_state(1)[0])


def with_provenance(gs: GraspSet, view_id: int, view_kind: str, detector: str) -> GraspSet:
    """The same grasps with their view id, view kind and detector name set."""
    if view_kind not in VIEW_KINDS and view_kind != "":
        raise ValueError(f"view_kinds: expected one of {VIEW_KINDS}, got {view_kind!r}")
    return GraspSet.create(
        rotation=gs.rotation, translation=gs.translation, width=gs.width, score=gs.score, depth=gs.depth,
        height=gs.height, object_id=gs.object_id, view_id=view_id, view_kind=view_kind, detector=detector,
        extra=gs.extra,
    )
