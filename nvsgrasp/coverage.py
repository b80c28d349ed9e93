"""Greedy next-best-view by surface coverage, estimated from rendered depth (docs/views.md, coverage).

A view *shows* the object surface voxels its depth map hits squarely: its valid depth pixels,
back-projected to the scene frame, above the table plane (z = 0) by more than
``coverage_min_height_m``, whose surface normal (estimated from the depth map itself) lies within
``coverage_max_incidence_deg`` of the ray back to the camera, voxelised at ``coverage_voxel_m``.
:func:`choose_coverage` starts from the voxels the real views show and adds, one at a time, the
candidate that shows the most voxels not yet shown (the standard greedy heuristic for maximum
coverage). Depth comes from a :class:`DepthRenderer`: in the pipeline the fitted splat's own
rendered depth, so no ground truth decides the choice.

Pure numpy; no file paths, no orchestration.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from nvsgrasp.geometry import backproject, transform_points

if TYPE_CHECKING:  # annotations only (as in nvsgrasp.views)
    from nvsgrasp.config import ViewsConfig

__all__ = ["CoverageChoice", "DepthRenderer", "choose_coverage", "surface_voxels", "voxel_ids"]

# Voxel keys are packed into one int64: 21 bits per axis, offset so that keys in
# [-2**20, 2**20) are non-negative (at 5 mm voxels, +-5 km: far beyond any table scene).
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


class DepthRenderer(Protocol):
    """Depth maps of the scene at given camera poses (in the pipeline: the fitted splat's depth).

    ``K`` (3, 3), ``width`` and ``height`` describe the images it renders (the caller applies
    ``views.coverage_image_scale`` when it builds one). Calling it with (P, 4, 4) T_scene←cam poses,
    OpenCV convention, returns ``depth`` (P, H, W) float32 metres along the optical axis (0 = none)
    and ``valid`` (P, H, W) bool.
    """

    K: np.ndarray
    width: int
    height: int

    def __call__(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class CoverageChoice:
    """The result of :func:`choose_coverage`.

    Attributes:
        order: (k,) int64 indices into the candidates, in the order chosen, k = min(n, C).
        gains: (k,) int64 voxels each chosen view added to those shown before it (non-increasing).
        seen_real: voxels the real views show together.
        candidate_voxels: (C,) int64 voxels each candidate shows on its own.
    """

    order: np.ndarray
    gains: np.ndarray
    seen_real: int
    candidate_voxels: np.ndarray

    @property
    def seen_total(self) -> int:
        """Voxels shown by the real views and all chosen views together."""
        return int(self.seen_real + self.gains.sum())


def voxel_ids(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Sorted unique int64 ids of the voxels of edge ``voxel_m`` holding ``points`` (N, 3).

    Points whose voxel key falls outside the packable range (+-2**20 voxels per axis) are dropped.
    """
    keys = np.floor(np.asarray(points, dtype=np.float64) / voxel_m)
    inside = np.all((keys >= -_OFFSET) & (keys < _OFFSET), axis=1)
    k = keys[inside].astype(np.int64) + _OFFSET
    ids = (k[:, 0] << (2 * _BITS)) | (k[:, 1] << _BITS) | k[:, 2]
    return np.unique(ids)


def _one_sided(P: np.ndarray, ok: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel difference of the points ``P`` (H, W, 3) along image ``axis`` (1 = u, 0 = v).

    Uses the forward neighbour (P[i+1] - P[i]) or the backward one (P[i] - P[i-1]), whichever is
    valid and closer in depth (so a pixel on a silhouette takes its neighbour on the same surface).
    Returns the (H, W, 3) difference and an (H, W) mask of pixels that have one.
    """
    fwd = np.zeros_like(P)
    bwd = np.zeros_like(P)
    ok_f = np.zeros_like(ok)
    ok_b = np.zeros_like(ok)
    lo = [slice(None), slice(None)]
    hi = [slice(None), slice(None)]
    lo[axis], hi[axis] = slice(None, -1), slice(1, None)
    lo, hi = tuple(lo), tuple(hi)
    fwd[lo] = P[hi] - P[lo]
    ok_f[lo] = ok[hi] & ok[lo]
    bwd[hi] = P[hi] - P[lo]
    ok_b[hi] = ok[hi] & ok[lo]
    use_f = ok_f & (~ok_b | (np.abs(fwd[..., 2]) <= np.abs(bwd[..., 2])))
    return np.where(use_f[..., None], fwd, bwd), ok_f | ok_b


def surface_voxels(
    depth: np.ndarray, valid: np.ndarray, K: np.ndarray, T_scene_cam: np.ndarray, cfg: ViewsConfig
) -> np.ndarray:
    """Sorted unique int64 ids (:func:`voxel_ids`) of the object surface voxels one view shows.

    A pixel counts where its depth is valid (``valid``, finite, > 0), its point lies above the table
    (scene z > ``cfg.coverage_min_height_m``), it has a valid neighbour along each image axis (for
    its normal: the cross product of the two neighbour differences, see :func:`_one_sided`), and the
    angle between that normal and the ray back to the camera is at most
    ``cfg.coverage_max_incidence_deg``.

    Args:
        depth: (H, W) depth along the optical axis, metres; 0 = none.
        valid: (H, W) bool.
        K: (3, 3) intrinsics of the depth map (GraspNet back-projection, no +0.5 offset).
        T_scene_cam: (4, 4) camera pose, OpenCV convention.
        cfg: the views config (the ``coverage_*`` fields).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2 or np.shape(valid) != depth.shape:
        raise ValueError(f"depth {depth.shape} and valid {np.shape(valid)}: expected the same (H, W)")
    H, W = depth.shape
    pts, idx = backproject(depth, K, mask=np.asarray(valid, dtype=bool))
    P = np.zeros((H * W, 3))  # camera frame, on the pixel grid
    P[idx] = pts
    P = P.reshape(H, W, 3)
    ok = np.zeros(H * W, dtype=bool)
    ok[idx] = True
    ok = ok.reshape(H, W)
    du, ok_u = _one_sided(P, ok, axis=1)
    dv, ok_v = _one_sided(P, ok, axis=0)
    normal = np.cross(du, dv)
    keep = ok & ok_u & ok_v
    n, p = normal[keep], P[keep]
    n_len = np.linalg.norm(n, axis=1)
    p_len = np.linalg.norm(p, axis=1)
    good = (n_len > 0) & (p_len > 0)
    n, p, n_len, p_len = n[good], p[good], n_len[good], p_len[good]
    # The camera is at the origin: the ray back to it is -p. A depth map only shows the side facing
    # the camera, so the normal's sign (which depends on the pixel order) is irrelevant.
    cos_inc = np.abs(np.einsum("ij,ij->i", n, p)) / (n_len * p_len)
    square = cos_inc >= np.cos(np.radians(cfg.coverage_max_incidence_deg))
    pts = transform_points(np.asarray(T_scene_cam, dtype=np.float64), p[square])
    pts = pts[pts[:, 2] > cfg.coverage_min_height_m]
    return voxel_ids(pts, cfg.coverage_voxel_m)


def _render_voxels(
    poses: np.ndarray, renderer: DepthRenderer, cfg: ViewsConfig, batch: int
) -> list[np.ndarray]:
    """:func:`surface_voxels` of every pose in ``poses`` (P, 4, 4), rendering ``batch`` poses per call."""
    out: list[np.ndarray] = []
    K = np.asarray(renderer.K, dtype=np.float64)
    shape = (int(renderer.height), int(renderer.width))
    for s in range(0, len(poses), batch):
        chunk = poses[s : s + batch]
        depth, valid = renderer(chunk)
        depth, valid = np.asarray(depth), np.asarray(valid)
        want = (len(chunk), *shape)
        if depth.shape != want or valid.shape != want:
            raise ValueError(
                f"depth renderer: expected depth and valid of shape {want} (P, height, width), "
                f"got {depth.shape} and {valid.shape}"
            )
        out += [surface_voxels(depth[i], valid[i], K, chunk[i], cfg) for i in range(len(chunk))]
    return out


def choose_coverage(
    candidate_poses: np.ndarray,
    real_poses: np.ndarray,
    renderer: DepthRenderer,
    n: int,
    cfg: ViewsConfig,
    batch: int = 16,
) -> CoverageChoice:
    """Greedy max-coverage choice of ``n`` candidate views (docs/views.md, coverage).

    Starts from the voxels the real views show (rendered by ``renderer`` at ``real_poses``); then,
    ``min(n, C)`` times, picks the remaining candidate showing the most voxels not yet shown (ties:
    the lowest index) and adds its voxels. Once no candidate adds anything the best gain is 0 and
    the rule still picks the lowest remaining index, so ``min(n, C)`` views always come back (their
    gains 0). Deterministic; the choice for ``n`` is a prefix of the choice for any larger ``n``.

    Args:
        candidate_poses: (C, 4, 4) T_scene←cam, OpenCV convention.
        real_poses: (M, 4, 4) the real views' poses.
        renderer: the depth maps (:class:`DepthRenderer`).
        n: views to choose.
        cfg: the views config (the ``coverage_*`` fields).
        batch: poses per renderer call (bounds the renderer's memory).
    """
    cand = np.asarray(candidate_poses, dtype=np.float64).reshape(-1, 4, 4)
    real = np.asarray(real_poses, dtype=np.float64).reshape(-1, 4, 4)
    if n < 0 or batch < 1:
        raise ValueError(f"choose_coverage: n={n} must be >= 0 and batch={batch} >= 1")
    seen = np.zeros(0, dtype=np.int64)
    for ids in _render_voxels(real, renderer, cfg, batch):
        seen = np.union1d(seen, ids)
    shown = _render_voxels(cand, renderer, cfg, batch)
    counts = np.array([len(s) for s in shown], dtype=np.int64)
    # new[i]: candidate i's voxels not shown yet; shrinks as views are chosen.
    new = [s[~np.isin(s, seen, assume_unique=True)] for s in shown]
    left = list(range(len(cand)))
    order: list[int] = []
    gains: list[int] = []
    for _ in range(min(n, len(cand))):
        g = np.array([len(new[i]) for i in left], dtype=np.int64)
        best = left.pop(int(np.argmax(g)))  # argmax: first maximum, so the lowest index wins ties
        added = new[best]
        order.append(best)
        gains.append(len(added))
        if len(added):
            for i in left:
                new[i] = new[i][~np.isin(new[i], added, assume_unique=True)]
    return CoverageChoice(
        order=np.array(order, dtype=np.int64),
        gains=np.array(gains, dtype=np.int64),
        seen_real=len(seen),
        candidate_voxels=counts,
    )
