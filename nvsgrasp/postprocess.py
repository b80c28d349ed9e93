"""The post-processing branches (raw, pose-NMS at 15° and at 30°, cluster), each applied to G_real, G_nvs, G_real+nvs.

Every branch is a pure function ``GraspSet -> GraspSet`` with the same signature, registered in
:data:`BRANCHES`; :func:`postprocess` applies one branch to each of the three sets separately and
concatenates the results with a ``set`` column (so a grasp can appear once per set it belongs to).
With ``oracle=True`` it does the same for the real-view upper bound's sets G_oracle and
G_real+oracle (docs/evaluate.md, The real-view upper bound).

Definitions (docs/evaluate.md has the long form):

* **nms** -- graspnetAPI's ``GraspGroup.nms`` / graspnms's ``nms_grasp`` (docs/evaluate.md §2.2):
  walk the grasps in descending score; keep the current grasp unless an earlier *kept* grasp is
  closer than ``t`` in translation **and** than ``r`` in geodesic rotation angle (both strict, no
  jaw-symmetry folding). Suppression only; kept rows come out in descending score order.
  Rotation threshold 15°, the paper's text (it calls 15° GraspNet's default).
* **nms30** -- the same at graspnetAPI's own default rotation threshold, 30° (``GraspGroup.nms``):
  the two readings of "GraspNet's default" side by side.
* **cluster** -- keep the top ``cluster_top_fraction`` by score (``ceil(f * N)`` grasps); greedy
  leader clustering in score order with the cluster radii (the first unassigned grasp opens a
  cluster, and every later unassigned grasp closer than both radii *to that leader* joins it);
  in every cluster keep the best grasp of each viewpoint (``view_id``), then the best of those.
* **raw** -- identity.

Ties in score are broken by input order (stable sort); graspnetAPI's C++ ``std::sort`` leaves
the order of equal scores unspecified, so only tie-free inputs are guaranteed identical to it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from nvsgrasp.config import PostprocessConfig
from nvsgrasp.geometry import is_rotation
from nvsgrasp.grasps import SET_VIEW_KINDS, VIEW_KINDS, GraspSet, concat, sets_for

__all__ = [
    "BRANCHES",
    "ClusterResult",
    "close_pairs",
    "cluster_filter",
    "cluster_grasps",
    "greedy_leaders",
    "leader_labels",
    "nms_indices",
    "pose_nms",
    "pose_nms30",
    "postprocess",
    "raw",
    "split_sets",
]

def split_sets(grasps: GraspSet, oracle: bool = False) -> dict[str, GraspSet]:
    """The grasp sets, each in input order, keyed in :func:`nvsgrasp.grasps.sets_for` order.

    G_real = view_kind 'real', G_nvs = 'novel', G_real+nvs = 'real' or 'novel'; with ``oracle``
    also G_oracle = 'oracle' and G_real+oracle = 'real' or 'oracle'
    (:data:`nvsgrasp.grasps.SET_VIEW_KINDS`). Without ``oracle``, grasps of kind 'oracle' are
    accepted and left out of every set. A set may be empty.

    Raises:
        ValueError: if a grasp's view_kind is not one of :data:`nvsgrasp.grasps.VIEW_KINDS`.
    """
    kinds = grasps.view_kind.astype(str)
    bad = ~np.isin(kinds, VIEW_KINDS)
    if np.any(bad):
        found = sorted(set(kinds[bad].tolist()))
        raise ValueError(
            f"grasps.view_kind: expected one of {list(VIEW_KINDS)}, found {found} in {int(bad.sum())} grasp(s)"
        )
    return {name: grasps.subset(np.isin(kinds, SET_VIEW_KINDS[name])) for name in sets_for(oracle)}


# ---------------------------------------------------------------------------------------- core


class _JointIndex:
    """A k-d tree over grasps in a joint 7-D translation + quaternion space (candidate search only).

    Each grasp becomes (t / t_thr, q / rho) with q its unit quaternion on the w >= 0 hemisphere and
    rho = 2 sin(r / 4): rotations closer than r have quaternions closer than rho (up to sign), so a
    pair that passes both tests lies within sqrt(2) in the joint space. Quaternions with w < rho
    are also inserted negated, which covers the sign ambiguity at the hemisphere's rim. A
    translation-only search would return every rotation-distinct neighbour on an object's surface
    (millions of pairs for 50 k grasps); this one returns few more than the true pairs. Margins
    absorb rounding and slightly non-orthonormal inputs; callers apply the exact tests.
    """

    RADIUS = math.sqrt(2.0) * 1.001

    def __init__(self, t: np.ndarray, R: np.ndarray, translation_thresh_m: float, rotation_thresh_rad: float):
        n = len(t)
        rho = 2.0 * math.sin(min(rotation_thresh_rad, math.pi) / 4.0)
        q = Rotation.from_matrix(R).as_quat()  # (x, y, z, w)
        q[q[:, 3] < 0] *= -1.0
        rim = np.flatnonzero(q[:, 3] < rho * 1.01 + 1e-6)
        self.points = np.concatenate([t / translation_thresh_m, q / rho], axis=1)
        rim_points = np.concatenate([t[rim] / translation_thresh_m, -q[rim] / rho], axis=1)
        self.owner = np.concatenate([np.arange(n), rim])  # tree row -> grasp
        self.tree = cKDTree(np.concatenate([self.points, rim_points]))
        self.n = n

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Candidate pairs (i < j, unique, sorted by i then j)."""
        pairs = self.tree.query_pairs(r=self.RADIUS, output_type="ndarray")
        i, j = self.owner[pairs[:, 0]], self.owner[pairs[:, 1]]
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        code = np.unique(lo[lo != hi] * self.n + hi[lo != hi])
        return code // self.n, code % self.n

    def neighbours(self, items: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Candidate neighbours of ``items``: flat (src position in items, grasp) arrays."""
        lists = self.tree.query_ball_point(self.points[items], r=self.RADIUS, return_sorted=False, workers=-1)
        lengths = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        flat = np.fromiter(itertools.chain.from_iterable(lists), dtype=np.int64, count=int(lengths.sum()))
        return np.repeat(np.arange(len(items)), lengths), self.owner[flat]


def _exact_close(
    t: np.ndarray, R9: np.ndarray, i: np.ndarray, j: np.ndarray, translation_thresh_m: float, rotation_thresh_rad: float
) -> np.ndarray:
    # graspnms's tests (docs/evaluate.md §2.2): Euclidean distance and arccos of the clamped
    # (trace(R_i R_j^T) - 1) / 2, both strict.
    d = np.sqrt(((t[i] - t[j]) ** 2).sum(axis=1))
    trace = np.einsum("pk,pk->p", R9[i], R9[j])
    angle = np.arccos(np.clip((trace - 1.0) / 2.0, -1.0, 1.0))
    return (d < translation_thresh_m) & (angle < rotation_thresh_rad)


def close_pairs(
    translation: np.ndarray, rotation: np.ndarray, translation_thresh_m: float, rotation_thresh_rad: float
) -> tuple[np.ndarray, np.ndarray]:
    """All pairs ``i < j`` with translation distance < t and geodesic angle < r (both strict).

    The distance and angle are computed as graspnms's ``nms_grasp`` does (docs/evaluate.md §2.2):
    Euclidean distance of the translations and arccos((trace(R_i R_j^T) - 1) / 2), trace clamped.
    A k-d tree in a joint translation + quaternion space finds the candidates (see
    :class:`_JointIndex`), so the cost grows with the number of close pairs, not with N².

    Args:
        translation: (N, 3) float64, m.
        rotation: (N, 3, 3) float64.
        translation_thresh_m: t, m.
        rotation_thresh_rad: r, radians.

    Returns:
        (i, j): (P,) int64 each, ``i < j``, sorted by i then j.
    """
    n = len(translation)
    if n < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    t = np.asarray(translation, dtype=np.float64)
    R = np.asarray(rotation, dtype=np.float64).reshape(n, 3, 3)
    i, j = _JointIndex(t, R, translation_thresh_m, rotation_thresh_rad).pairs()
    near = _exact_close(t, R.reshape(n, 9), i, j, translation_thresh_m, rotation_thresh_rad)
    return i[near], j[near]


def greedy_leaders(n: int, i: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Greedy leader assignment over items 0..n-1 already in priority order.

    Item k becomes a leader unless an earlier leader is adjacent to it; a non-leader belongs to the
    earliest adjacent leader. This is NMS (leaders = kept grasps) and leader clustering at once.

    Args:
        n: number of items.
        i, j: (P,) adjacency pairs with i < j, sorted by i (as :func:`close_pairs` returns).

    Returns:
        (n,) int64 leader index of every item (``labels[k] == k`` for leaders).
    """
    labels = np.full(n, -1, dtype=np.int64)
    starts = np.searchsorted(i, np.arange(n + 1))
    for k in range(n):
        if labels[k] >= 0:
            continue
        labels[k] = k
        a, b = starts[k], starts[k + 1]
        if a == b:
            continue
        nb = j[a:b]
        nb = nb[labels[nb] < 0]
        labels[nb] = k
    return labels


def leader_labels(
    translation: np.ndarray, rotation: np.ndarray, translation_thresh_m: float, rotation_thresh_rad: float
) -> np.ndarray:
    """:func:`greedy_leaders` over :func:`close_pairs` of grasps already in priority order, without all pairs.

    Same result, but only the leaders' neighbourhoods are searched, in batches (one vectorised
    k-d tree query and one vectorised exact test per batch, then a short sequential pass). Dense
    detector output has far fewer leaders than close pairs, sparse output few pairs per leader.

    Args:
        translation: (N, 3) float64, m, in priority order (best first).
        rotation: (N, 3, 3) float64, same order.
        translation_thresh_m, rotation_thresh_rad: the strict closeness thresholds.

    Returns:
        (N,) int64 leader position of every item (``labels[k] == k`` for leaders).
    """
    n = len(translation)
    labels = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return labels
    t = np.asarray(translation, dtype=np.float64)
    R = np.asarray(rotation, dtype=np.float64).reshape(n, 3, 3)
    R9 = R.reshape(n, 9)
    index = _JointIndex(t, R, translation_thresh_m, rotation_thresh_rad)
    batch, pos = 256, 0
    while True:
        free = np.flatnonzero(labels[pos:] < 0)
        if len(free) == 0:
            break
        cand = free[:batch] + pos
        pos = int(cand[-1]) + 1
        src, nb = index.neighbours(cand)
        later = nb > cand[src]
        src, nb = src[later], nb[later]
        near = _exact_close(t, R9, cand[src], nb, translation_thresh_m, rotation_thresh_rad)
        src, nb = src[near], nb[near]
        order = np.argsort(src, kind="stable")
        src, nb = src[order], nb[order]
        starts = np.searchsorted(src, np.arange(len(cand) + 1))
        n_lead = 0
        for k in range(len(cand)):
            c = cand[k]
            if labels[c] >= 0:
                continue
            labels[c] = c
            n_lead += 1
            a, b = starts[k], starts[k + 1]
            if a < b:
                js = nb[a:b]
                labels[js[labels[js] < 0]] = c
        # Grow the batch while most candidates survive (sparse), shrink it when they are suppressed
        # by their own batch's leaders (dense), which wastes their queries.
        batch = min(batch * 2, 16384) if n_lead > 0.5 * len(cand) else max(batch // 2, 64)
    return labels


def _check_inputs(translation: np.ndarray, rotation: np.ndarray, score: np.ndarray) -> None:
    # The candidate search goes through quaternions, which is exact only for true rotations.
    ok = is_rotation(np.asarray(rotation).reshape(-1, 3, 3), atol=1e-4) if len(rotation) else np.ones(0, bool)
    if not np.all(ok):
        raise ValueError(f"grasps.rotation: {int((~np.asarray(ok)).sum())} matrix(es) are not rotations (orthonormal, det +1)")
    for name, arr in (("translation", translation), ("score", score)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"grasps.{name}: contains non-finite values")


def _score_order(score: np.ndarray) -> np.ndarray:
    # Descending score, ties in input order.
    return np.argsort(-np.asarray(score, dtype=np.float64), kind="stable")


def nms_indices(
    translation: np.ndarray,
    rotation: np.ndarray,
    score: np.ndarray,
    translation_thresh_m: float,
    rotation_thresh_rad: float,
) -> np.ndarray:
    """Indices of the grasps pose-NMS keeps, in descending score order (graspnetAPI's kept set).

    Args:
        translation: (N, 3) float64, m.
        rotation: (N, 3, 3) float64.
        score: (N,) float64.
        translation_thresh_m: suppress when distance < this, m.
        rotation_thresh_rad: ... and angle < this, radians.

    Returns:
        (K,) int64 indices into the inputs.
    """
    if translation_thresh_m <= 0 or rotation_thresh_rad <= 0:
        raise ValueError(
            f"NMS thresholds must be > 0, got translation {translation_thresh_m} m, rotation {rotation_thresh_rad} rad"
        )
    _check_inputs(translation, rotation, score)
    order = _score_order(score)
    labels = leader_labels(translation[order], rotation[order], translation_thresh_m, rotation_thresh_rad)
    return order[labels == np.arange(len(order))]


def pose_nms(grasps: GraspSet, cfg: PostprocessConfig) -> GraspSet:
    """Pose-NMS with ``cfg.nms_translation_m`` and ``cfg.nms_rotation_deg``; kept grasps by descending score."""
    keep = nms_indices(
        grasps.translation, grasps.rotation, grasps.score, cfg.nms_translation_m, math.radians(cfg.nms_rotation_deg)
    )
    return grasps.subset(keep)


def pose_nms30(grasps: GraspSet, cfg: PostprocessConfig) -> GraspSet:
    """Pose-NMS at graspnetAPI's default rotation threshold (``cfg.nms30_rotation_deg``, 30°); same translation."""
    keep = nms_indices(
        grasps.translation, grasps.rotation, grasps.score, cfg.nms_translation_m, math.radians(cfg.nms30_rotation_deg)
    )
    return grasps.subset(keep)


@dataclass(frozen=True)
class ClusterResult:
    """Every step of the cluster branch, for inspection and tests (indices into the input set).

    Attributes:
        top: (T,) int64 the top-fraction grasps in descending score order (the clustering order).
        labels: (T,) int64 cluster of each of ``top``: the input index of the cluster's leader.
        view_best: (B,) int64 per cluster and viewpoint, the best grasp (descending score order).
        kept: (K,) int64 the best grasp of every cluster (descending score order); one per cluster.
    """

    top: np.ndarray
    labels: np.ndarray
    view_best: np.ndarray
    kept: np.ndarray


def cluster_grasps(grasps: GraspSet, cfg: PostprocessConfig) -> ClusterResult:
    """The cluster branch step by step (module docstring; docs/evaluate.md §cluster).

    1. top = the ``ceil(cfg.cluster_top_fraction * N)`` best grasps by score (ties: input order).
    2. Greedy leader clustering of ``top`` in score order: the best unassigned grasp opens a
       cluster and every later unassigned grasp whose translation is < ``cluster_translation_m``
       and rotation < ``cluster_rotation_deg`` from that leader joins it.
    3. Per (cluster, view_id): the best-scoring member.
    4. Per cluster: the best of step 3 (with score as the ranking this is the leader).
    """
    _check_inputs(grasps.translation, grasps.rotation, grasps.score)
    n = len(grasps)
    n_top = min(n, math.ceil(cfg.cluster_top_fraction * n - 1e-9))
    order = _score_order(grasps.score)[:n_top]
    local = leader_labels(
        grasps.translation[order], grasps.rotation[order], cfg.cluster_translation_m,
        math.radians(cfg.cluster_rotation_deg),
    )
    labels = order[local]
    # `order` is descending score, so the first row of every (cluster, view) group is its best.
    views = grasps.view_id[order]
    _, first = np.unique(np.stack([local, views], axis=1), axis=0, return_index=True)
    first = np.sort(first)
    view_best = order[first]
    _, first_c = np.unique(local[first], return_index=True)
    kept = view_best[np.sort(first_c)]
    return ClusterResult(top=order, labels=labels, view_best=view_best, kept=kept)


def cluster_filter(grasps: GraspSet, cfg: PostprocessConfig) -> GraspSet:
    """Cluster branch: one grasp per cluster of the top-fraction grasps, by descending score."""
    return grasps.subset(cluster_grasps(grasps, cfg).kept)


def raw(grasps: GraspSet, cfg: PostprocessConfig) -> GraspSet:
    """Identity branch (the grasps as detected)."""
    return grasps


#: Post-processing branches by name; each maps a grasp set to a grasp set with the same columns.
BRANCHES: dict[str, Callable[[GraspSet, PostprocessConfig], GraspSet]] = {
    "raw": raw,
    "nms": pose_nms,
    "nms30": pose_nms30,
    "cluster": cluster_filter,
}


def postprocess(grasps: GraspSet, branch: str, cfg: PostprocessConfig, oracle: bool = False) -> GraspSet:
    """Apply ``branch`` to each set of :func:`split_sets` separately; concatenate with a ``set`` column.

    Note that nms(real+nvs) is in general *not* nms(real) ∪ nms(nvs): a novel-view grasp can
    suppress a real one (and vice versa) only when both are in the same set (the same holds for
    real+oracle).

    Args:
        grasps: detected grasps (scene frame) with view_kind 'real', 'novel' or 'oracle'.
        branch: a key of :data:`BRANCHES`.
        cfg: post-processing settings.
        oracle: also the sets G_oracle and G_real+oracle; without it 'oracle' grasps are not used.

    Returns:
        The results, in :func:`nvsgrasp.grasps.sets_for` order, with ``extra['set']`` naming each
        row's set (an empty set contributes no rows).

    Raises:
        ValueError: unknown branch, bad view_kind, or the input already has a ``set`` column.

    Example:
        >>> g = GraspSet.create(rotation=np.tile(np.eye(3), (2, 1, 1)), translation=[[0, 0, 0], [0.01, 0, 0]],
        ...                     score=[0.9, 0.5], view_kind=np.array(["real", "novel"], dtype=object))
        >>> out = postprocess(g, "nms", PostprocessConfig())
        >>> list(out.extra["set"]), out.score.tolist()
        (['real', 'nvs', 'real+nvs'], [0.9, 0.5, 0.9])
    """
    if branch not in BRANCHES:
        raise ValueError(f"branch: unknown post-processing branch {branch!r}; choose one of {sorted(BRANCHES)}")
    if "set" in grasps.extra:
        raise ValueError("grasps: already has a 'set' column (post-processed grasps cannot be post-processed again)")
    fn = BRANCHES[branch]
    parts: list[GraspSet] = []
    for name, subset in split_sets(grasps, oracle).items():
        out = fn(subset, cfg)
        parts.append(out.with_extra(set=np.full(len(out), name, dtype=object)))
    return concat(parts)
