"""Analytic antipodal grasp detector (no learning): a baseline and the fast detector of the tests.

Algorithm (deterministic for a given seed):

1. Voxel-downsample the cloud (``cfg.antipodal.voxel_m``) and estimate normals with open3d
   (hybrid radius / 30-neighbour search). Normals are treated as unoriented lines: a single
   view does not tell inside from outside reliably. Points whose normal disagrees with its 10
   nearest neighbours' (mean |n·n_j| < ``cfg.antipodal.min_normal_consistency``: edges,
   corners, noise) are not used as contacts.
   The cloud is split into connected pieces (open3d DBSCAN, neighbours within 2.5 voxels): a
   pair must lie on one piece, so the outer faces of two neighbouring objects (whose normals
   also look antipodal) never make one grasp around both.
2. Pick ``cfg.antipodal.num_seeds`` surface points at random (seeded) as first contacts p.
3. For each p, candidate second contacts q within ``cfg.max_width_m − 2·width_margin_m``: the
   contact line d = (q − p)/|q − p| must lie inside the friction cone of both normals,
   |n_p·d| ≥ cos θ and |n_q·d| ≥ cos θ with θ = ``cfg.antipodal.cone_deg``, and |q − p| ≥
   ``cfg.antipodal.min_width_m``. Among those, keep the best-scoring q.
4. Score = min(|n_p·d|, |n_q·d|) · (1 − ½·|q − p| / max width): better alignment first, then
   narrower grasps.
5. Grasp (GraspNet convention): closing axis y = d, approach x = gravity (−z) projected onto the
   plane ⊥ d (a grasp from above; any ⊥ direction if d is vertical), centre = (p + q)/2, width =
   |q − p| + 2·``width_margin_m``, translation = centre − ``grasp_depth_m``·x.

Memory: after the voxel downsampling at most ``cfg.antipodal.max_points`` points are kept (seeded
random subsample, with a :class:`~nvsgrasp.detect.base.CloudSubsampledWarning`), so the normals,
the neighbour consistency, the connected pieces and the contact search are bounded by the settings
(the voxel count would otherwise grow with the cloud's extent); the seeds' neighbour lists are
fetched in batches of about ``cfg.neighbour_batch_pairs`` entries (same results for any batch size).
"""

from __future__ import annotations

import numpy as np

from nvsgrasp.grasps import GraspSet

__all__ = ["AntipodalDetector", "estimate_normals"]


def estimate_normals(
    points: np.ndarray, voxel_m: float, radius_m: float, max_points: int | None = None, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-downsampled points and their unit normals (open3d), both (M, 3) float64.

    With more than ``max_points`` voxels left, a seeded random subsample of ``max_points`` of them
    (warns with :class:`~nvsgrasp.detect.base.CloudSubsampledWarning`), so M <= ``max_points``.
    """
    import open3d as o3d

    from nvsgrasp.detect.base import bound_points

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if voxel_m > 0:
        pc = pc.voxel_down_sample(voxel_m)
    keep = bound_points(len(pc.points), max_points, seed, "antipodal normals", "antipodal.max_points")
    if keep is not None:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pc.points)[keep]))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=30))
    return np.asarray(pc.points), np.asarray(pc.normals)


def _connected_pieces(points: np.ndarray, eps_m: float) -> np.ndarray:
    """(M,) int piece label per point (DBSCAN with radius ``eps_m``); -1 = isolated noise."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    return np.asarray(pc.cluster_dbscan(eps=eps_m, min_points=3, print_progress=False), dtype=np.int64)


def _approach_from_above(d: np.ndarray) -> np.ndarray:
    """Unit approach axes ⊥ d (N, 3), as close to straight down (−z) as possible."""
    down = np.array([0.0, 0.0, -1.0])
    x = down - (d @ down)[:, None] * d
    n = np.linalg.norm(x, axis=1)
    bad = n < 1e-6
    if np.any(bad):  # d vertical: any horizontal direction is perpendicular
        alt = np.array([1.0, 0.0, 0.0])
        x[bad] = alt - (d[bad] @ alt)[:, None] * d[bad]
        n[bad] = np.linalg.norm(x[bad], axis=1)
    return x / n[:, None]


class AntipodalDetector:
    """Antipodal contact pairs on estimated normals (see module docstring)."""

    name = "antipodal"
    keep_table = False
    min_points = 0

    def detect(self, points: np.ndarray, colors: np.ndarray | None, cfg, T_scene_cam: np.ndarray | None = None) -> GraspSet:
        """Grasps on ``points`` (N, 3) float32 m, z-up frame; ``colors`` and ``T_scene_cam`` unused."""
        from nvsgrasp.detect.base import check_points

        pts = check_points(points)
        if len(pts) < 10:
            return GraspSet.empty()
        surface = _flat_surface(pts, cfg)
        if surface is None:
            return GraspSet.empty()
        P, Nrm, piece = surface
        rng = np.random.default_rng(cfg.seed)
        seeds = rng.choice(len(P), size=min(cfg.antipodal.num_seeds, len(P)), replace=False)
        seeds.sort()  # deterministic processing order
        pi_l, qi_l, sc_l = _best_partners(P, Nrm, piece, seeds, cfg)
        if not pi_l:
            return GraspSet.empty()
        p, q, score = P[np.array(pi_l)], P[np.array(qi_l)], np.array(sc_l)
        # A pair found from both ends is one grasp: keep one copy (unordered pair key).
        key = np.sort(np.stack([pi_l, qi_l], 1), axis=1)
        _, first = np.unique(key, axis=0, return_index=True)
        first.sort()
        p, q, score = p[first], q[first], score[first]
        v = q - p
        w = np.linalg.norm(v, axis=1)
        y = v / w[:, None]
        x = _approach_from_above(y)
        z = np.cross(x, y)
        R = np.stack([x, y, z], axis=2)
        centre = 0.5 * (p + q)
        width = np.clip(w + 2 * cfg.width_margin_m, 0.0, cfg.max_width_m)
        keep = score >= cfg.min_score
        gs = GraspSet.create(
            rotation=R[keep], translation=(centre - cfg.grasp_depth_m * x)[keep], width=width[keep],
            score=score[keep], depth=cfg.grasp_depth_m, height=0.02, detector=self.name,
        )
        return gs.sorted_by_score().subset(np.arange(min(len(gs), cfg.max_grasps_per_view)))


def _flat_surface(pts: np.ndarray, cfg) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(points, unit normals, connected-piece label) of the voxelised cloud where the normal agrees with
    its neighbours'; None when fewer than two such points remain."""
    from scipy.spatial import cKDTree

    P, Nrm = estimate_normals(pts, cfg.antipodal.voxel_m, cfg.antipodal.normal_radius_m,
                              max_points=cfg.antipodal.max_points, seed=cfg.seed)
    ok_n = np.linalg.norm(Nrm, axis=1) > 0.5
    P, Nrm = P[ok_n], Nrm[ok_n]
    if len(P) < 11:
        return None
    tree = cKDTree(P)
    # Normals are blurred across edges and corners: keep only points whose normal agrees with
    # its neighbours' (mean |n·n_j| over the 10 nearest).
    _, knn = tree.query(P, k=11)
    consistency = np.abs(np.einsum("nkj,nj->nk", Nrm[knn[:, 1:]], Nrm)).mean(1)
    flat = consistency >= cfg.antipodal.min_normal_consistency
    if flat.sum() < 2:
        return None
    piece = _connected_pieces(P, 2.5 * max(cfg.antipodal.voxel_m, 1e-3))
    return P[flat], Nrm[flat], piece[flat]


def _best_partners(P: np.ndarray, Nrm: np.ndarray, piece: np.ndarray, seeds: np.ndarray, cfg
                   ) -> tuple[list[int], list[int], list[float]]:
    """Per seed point, its best antipodal partner on the same piece within the opening: (seed indices,
    partner indices, scores), seeds without one left out."""
    from scipy.spatial import cKDTree

    from nvsgrasp.detect.base import neighbour_batches

    max_span = cfg.max_width_m - 2 * cfg.width_margin_m
    cos_t = np.cos(np.deg2rad(cfg.antipodal.cone_deg))
    tree = cKDTree(P)
    counts = tree.query_ball_point(P[seeds], max_span, return_length=True)
    nbrs = (  # seeds in batches of about neighbour_batch_pairs neighbours
        nb
        for i0, i1 in neighbour_batches(counts, cfg.neighbour_batch_pairs)
        for nb in tree.query_ball_point(P[seeds[i0:i1]], max_span, return_sorted=True)
    )
    pi_l, qi_l, sc_l = [], [], []
    for s, nb in zip(seeds, nbrs):
        nb = np.asarray(nb, dtype=np.int64)
        v = P[nb] - P[s]
        dist = np.linalg.norm(v, axis=1)
        good = (dist >= max(cfg.antipodal.min_width_m, 1e-9)) & (piece[nb] == piece[s]) & (piece[s] >= 0)
        if not np.any(good):
            continue
        nb, v, dist = nb[good], v[good], dist[good]
        d = v / dist[:, None]
        align = np.minimum(np.abs(d @ Nrm[s]), np.abs((d * Nrm[nb]).sum(1)))
        cand = align >= cos_t
        if not np.any(cand):
            continue
        score = align * (1.0 - 0.5 * dist / cfg.max_width_m)
        score[~cand] = -1.0
        j = int(np.argmax(score))
        pi_l.append(s)
        qi_l.append(nb[j])
        sc_l.append(score[j])
    return pi_l, qi_l, sc_l
