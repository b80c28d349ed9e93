"""Grasp openings and centres: re-estimated from the cloud (:func:`reestimate_width_centre`, on the
surface components of :func:`surface_components`) or the network's own (:func:`network_width_centre`)."""

from __future__ import annotations

import numpy as np

from nvsgrasp.detect.base import bound_points, neighbour_batches
from nvsgrasp.detect.contact_graspnet.model import GRIPPER_DEPTH_M

#: Neighbour pairs held at once by the radius searches when no config is given
#: (``DetectConfig.neighbour_batch_pairs``'s default).
NEIGHBOUR_BATCH_PAIRS = 1_000_000


#: Points whose neighbours are counted to estimate a cloud's linked pairs (see ``max_pairs``).
_PAIR_PROBE = 4096


def _first_occurrence_order(labels: np.ndarray) -> np.ndarray:
    """The same partition, components numbered in order of their first point (as scipy numbers them)."""
    _, first, inv = np.unique(labels, return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inv.reshape(-1)]


def _link_components(P: np.ndarray, link_m: float, batch_pairs: int, stats: dict, tree=None) -> np.ndarray:
    """Exact components of ``P`` (points within ``link_m`` linked), pairs found in bounded batches."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(P)
    tree = cKDTree(P) if tree is None else tree
    # Neighbours per point (itself included), counted without listing them: memory O(n).
    counts = tree.query_ball_point(P, link_m, return_length=True)
    pairs = int(counts.sum() - n) // 2
    stats.update(points=n, pairs=pairs, max_point_pairs=int(counts.max(initial=0)))
    if pairs <= batch_pairs:  # all pairs fit at once: one search
        ij = tree.query_pairs(link_m, output_type="ndarray")
        g = coo_matrix((np.ones(len(ij), bool), (ij[:, 0], ij[:, 1])), shape=(n, n))
        stats.update(batches=1, max_batch_pairs=len(ij))
        return connected_components(g, directed=False)[1].astype(np.int64)
    # Batches of about batch_pairs (point, neighbour) entries, the points taken in the tree's leaf
    # order (each batch a compact region, whatever the cloud's order); after each batch the
    # components found so far are merged (lab maps a point to its current component).
    order = np.asarray(tree.indices, dtype=np.int64)
    lab = np.arange(n, dtype=np.int64)
    batches = neighbour_batches(counts[order], batch_pairs)
    held = 0
    for i0, i1 in batches:
        rows = order[i0:i1]
        sd = cKDTree(P[rows]).sparse_distance_matrix(tree, link_m, output_type="ndarray")
        held = max(held, len(sd))
        src, dst = rows[sd["i"]], sd["j"].astype(np.int64)
        del sd
        m = src < dst
        g = coo_matrix((np.ones(int(m.sum()), bool), (lab[src[m]], lab[dst[m]])), shape=(n, n))
        del src, dst, m
        lab = connected_components(g, directed=False)[1].astype(np.int64)[lab]
    stats.update(batches=len(batches), max_batch_pairs=held)
    return _first_occurrence_order(lab)


def surface_components(
    cloud: np.ndarray, link_m: float = 0.01, max_points: int | None = None, max_pairs: int | None = None,
    batch_pairs: int = NEIGHBOUR_BATCH_PAIRS, seed: int = 0, stats: dict | None = None,
) -> np.ndarray:
    """Connected-component label of each point (N,) int: points closer than ``link_m`` are linked.

    With the table removed, each object's visible surface is one component (objects that touch
    merge, which only makes the opening estimate more conservative). Components are numbered in
    order of their first point.

    Memory and time are bounded by the arguments, not by the cloud's size or density:

    * the linked pairs are found in batches of about ``batch_pairs`` (point, neighbour) entries
      (one search when all pairs fit); the labels do not depend on the batch size;
    * the pair search runs on at most ``max_points`` points, and on few enough that their linked
      pairs number about ``max_pairs`` at most (estimated from the neighbour counts of 4096 random
      points; pairs grow with the square of the points kept). Above either bound it runs on a
      seeded random subsample (a :class:`~nvsgrasp.detect.base.CloudSubsampledWarning` says so);
      every other point takes the label of its nearest sampled point within ``link_m``, or a label
      of its own if there is none. Two sampled pieces linked only through left-out points may then
      stay apart.

    Args:
        stats: if a dict, filled with ``points`` (what the pair search saw), ``pairs`` (linked pairs
            among them), ``batches``, ``max_batch_pairs`` (the most entries held at once) and
            ``max_point_pairs`` (the most neighbours of one point, itself included).
    """
    from scipy.spatial import cKDTree

    stats = {} if stats is None else stats
    P = np.asarray(cloud, np.float64)
    n = len(P)
    if n == 0:
        stats.update(points=0, pairs=0, batches=0, max_batch_pairs=0, max_point_pairs=0)
        return np.zeros(0, dtype=np.int64)
    keep = bound_points(n, max_points, seed, "surface_components", "contact_graspnet.reestimate_max_points")
    S = P if keep is None else P[keep]
    tree = cKDTree(S)
    if max_pairs is not None and len(S) > 1:
        probe = np.random.default_rng(seed).choice(len(S), size=min(_PAIR_PROBE, len(S)), replace=False)
        est = (tree.query_ball_point(S[probe], link_m, return_length=True).mean() - 1.0) * len(S) / 2.0
        if est > max_pairs:
            m = max(2, int(len(S) * np.sqrt(max_pairs / est)))
            step = f"surface_components, ~{est / 1e6:,.0f} M pairs within {100 * link_m:g} cm"
            sub = bound_points(len(S), m, seed + 1, step, "contact_graspnet.reestimate_max_pairs")
            keep = sub if keep is None else keep[sub]
            S = S[sub]
            tree = cKDTree(S)
    lab_s = _link_components(S, link_m, batch_pairs, stats, tree)
    if keep is None:
        return lab_s
    labels = np.empty(n, dtype=np.int64)
    labels[keep] = lab_s
    rest = np.ones(n, bool)
    rest[keep] = False
    rest = np.flatnonzero(rest)
    fresh = int(lab_s.max()) + 1
    step = max(1, int(batch_pairs))
    for r0 in range(0, len(rest), step):  # nearest sampled point, in bounded chunks
        idx = rest[r0 : r0 + step]
        d, j = tree.query(P[idx], distance_upper_bound=link_m)
        near = np.isfinite(d)
        lab = np.empty(len(idx), dtype=np.int64)
        lab[near] = lab_s[j[near]]
        lab[~near] = fresh + np.arange(int((~near).sum()))
        fresh += int((~near).sum())
        labels[idx] = lab
    return _first_occurrence_order(labels)


def reestimate_width_centre(
    contact: np.ndarray, approach: np.ndarray, closing: np.ndarray, cloud: np.ndarray,
    labels: np.ndarray | None = None, finger_half_width_m: float = 0.01, finger_length_m: float = 0.04,
    tip_slack_m: float = 0.005, link_m: float = 0.01, margin_m: float = 0.01, max_width_m: float = 0.1,
    max_points: int | None = None, max_pairs: int | None = None, batch_pairs: int = NEIGHBOUR_BATCH_PAIRS,
    seed: int = 0, stats: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Opening and closing-line centre of each grasp, measured on the cloud along ± the closing axis.

    Rule: the jaws sweep the *closing volume* of the grasp: |Δ·h| ≤ ``finger_half_width_m`` across
    the fingers (h = approach × closing), from ``finger_length_m`` behind the contact to
    ``tip_slack_m`` beyond it along the approach, and |Δ·closing| ≤ ``max_width_m``. The cloud
    points in that volume that belong to the contact's surface component (:func:`surface_components`,
    so a neighbouring object across a gap is ignored) give the interval [lo, hi] of s = Δ·closing
    (with s = 0, the contact itself). The opening is (hi − lo) + 2·``margin_m`` and the centre is
    contact + (lo + hi)/2 · closing, which is independent of the closing axis' sign. A grasp whose
    opening exceeds ``max_width_m`` cannot close on what the camera saw and is flagged invalid.
    What the camera did not see (the far side of an object) cannot be measured: the opening then
    covers only the visible part plus the margins.

    Memory: a cloud of more than ``max_points`` points is replaced by a seeded random subsample of
    that many (with a :class:`~nvsgrasp.detect.base.CloudSubsampledWarning`) before the component
    search and the neighbour lists; the component search keeps its linked pairs to about
    ``max_pairs`` (:func:`surface_components`); the grasps' neighbour lists are fetched in batches
    of about ``batch_pairs`` entries (the results do not depend on the batch size).

    Args:
        contact, approach, closing: (M, 3) contact points and unit axes.
        cloud: (N, 3) points of the same frame, without the table top.
        labels: optional (N,) component labels of ``cloud`` (computed if None).
        max_points, max_pairs, batch_pairs, seed: the memory bounds above and the subsamples' seed.
        stats: if a dict, filled with ``points`` (the cloud points measured on) and, when the labels
            are computed here, ``components``: the component search's figures (:func:`surface_components`).

    Returns:
        width (M,), centre (M, 3), ok (M,) bool.
    """
    from scipy.spatial import cKDTree

    c = np.asarray(contact, np.float64)
    a = np.asarray(approach, np.float64)
    b = np.asarray(closing, np.float64)
    h = np.cross(a, b)
    stats = {} if stats is None else stats
    P = np.asarray(cloud)
    keep = bound_points(len(P), max_points, seed, "contact_graspnet width re-estimation", "contact_graspnet.reestimate_max_points")
    if keep is not None:
        P = P[keep]
        labels = None if labels is None else np.asarray(labels)[keep]
    P = np.asarray(P, np.float64)
    stats["points"] = len(P)
    M = len(c)
    width = np.full(M, 2 * margin_m)
    centre = c.copy()
    ok = np.ones(M, bool)
    if M == 0 or len(P) == 0:
        return width, centre, ok
    if labels is None:
        stats["components"] = {}
        labels = surface_components(P, link_m, max_pairs=max_pairs, batch_pairs=batch_pairs, seed=seed,
                                    stats=stats["components"])
    tree = cKDTree(P)
    d_own, own = tree.query(c)
    reach = float(np.sqrt(max_width_m**2 + finger_length_m**2 + finger_half_width_m**2))
    # Grasps in batches of about batch_pairs neighbours (a grasp's ball holds up to all N points).
    counts = tree.query_ball_point(c, reach, return_length=True)
    for i0, i1 in neighbour_batches(counts, batch_pairs):
        for i, nb in zip(range(i0, i1), tree.query_ball_point(c[i0:i1], reach, return_sorted=True)):
            nb = np.asarray(nb, dtype=np.int64)
            if d_own[i] <= link_m:  # only the contact's own surface component counts
                nb = nb[labels[nb] == labels[own[i]]]
            if len(nb) == 0:
                continue
            d = P[nb] - c[i]
            along = d @ a[i]
            sel = (np.abs(d @ h[i]) <= finger_half_width_m) & (along >= -finger_length_m) & (along <= tip_slack_m)
            s = d[sel] @ b[i]
            s = s[np.abs(s) <= max_width_m]
            lo, hi = min(0.0, s.min(initial=0.0)), max(0.0, s.max(initial=0.0))
            width[i] = (hi - lo) + 2 * margin_m
            centre[i] = c[i] + 0.5 * (lo + hi) * b[i]
            ok[i] = width[i] <= max_width_m
    return width, centre, ok


def network_width_centre(panda: dict[str, np.ndarray], max_width_m: float = 0.1,
                         depth_m: float = GRIPPER_DEPTH_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The network's own opening and closing-line centre (``detect.contact_graspnet.widths=network``).

    As cgn-pytorch's ``forward`` converts them (:func:`assemble_panda_poses`): w = the width head
    clamped to [-2g, g] (g = ``WIDTH_CLAMP_M``), opening = max(w, 0) with no margin, hand base
    t = c - depth·a + (w/2)·b, so the centre of the closing line (``depth_m`` ahead of the hand base)
    is c + (w/2)·b, b the network's own closing axis: the contact is one finger's point, the other
    finger at c + w·b. A w < 0 (opening 0) puts the centre behind the contact, as ``forward`` does.

    Args:
        panda: :func:`assemble_panda_poses`' output.
        max_width_m: openings wider than this are flagged invalid (as in the re-estimation).

    Returns:
        width (M,), centre (M, 3), ok (M,) bool.
    """
    width = np.asarray(panda["width"], np.float64)
    centre = np.asarray(panda["t"], np.float64) + depth_m * np.asarray(panda["approach"], np.float64)
    return width.copy(), centre, width <= max_width_m
