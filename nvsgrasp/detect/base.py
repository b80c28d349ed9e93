"""The Detector protocol and the input preparation every detector shares.

A detector maps a cloud in a gravity-aligned, z-up frame (metres) to grasps in that same frame,
in GraspNet's 17-column convention (:class:`~nvsgrasp.grasps.GraspSet`). The pipeline calls
:func:`detect_views` with every rendered view of a scene; ``nvsgrasp detect --cloud`` calls
:func:`detect_cloud`.

Input preparation of a rendered RGB-D view (:func:`prepare_view_cloud`):

1. back-projection of the valid depth pixels (:func:`nvsgrasp.geometry.backproject`) and the lift
   to the scene (table) frame with ``T_scene_cam``;
2. the workspace crop (:func:`nvsgrasp.geometry.crop_workspace`, no ground-truth segmentation):
   points above the table plane and inside the table's extent. A detector that was trained with
   the table in view (``keep_table = True``: Contact-GraspNet) keeps a thin band of the table top
   instead of cutting it away;
3. a seeded random sample of ``cfg.num_points`` points in random order (without replacement;
   all points, shuffled, when there are fewer; duplicates only to reach a detector's minimum).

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
from nvsgrasp.detect.registry import get_detector
from nvsgrasp.geometry import as_pose, backproject, crop_workspace, transform_points
from nvsgrasp.grasps import VIEW_KINDS, GraspSet, concat

__all__ = [
    "CloudSubsampledWarning",
    "Detector",
    "bound_points",
    "check_points",
    "neighbour_batches",
    "prepare_view_cloud",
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


def prepare_view_cloud(
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    T_scene_cam: np.ndarray,
    cfg,
    valid: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project one RGB-D view, crop the workspace, and sample the detector's input.

    Args:
        rgb: (H, W, 3) uint8.
        depth: (H, W) float32 metres, 0 = no depth.
        K: (3, 3) intrinsics.
        T_scene_cam: (4, 4) camera pose in the scene (table) frame, OpenCV camera.
        cfg: DetectConfig (``detector``, ``num_points``, ``workspace_*``, ``keep_table_points``,
            ``table_band_m``, ``seed``).
        valid: optional (H, W) bool pixel mask (e.g. rendered alpha > threshold).

    Returns:
        points (P, 3) float32 scene frame, colors (P, 3) float32 in [0, 1]; P <= cfg.num_points
        (more only if the detector needs a minimum), in random order.
    """
    rgb = np.asarray(rgb)
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected (H, W), got shape {depth.shape}")
    if rgb.shape != (*depth.shape, 3):
        raise ValueError(f"rgb: expected shape {(*depth.shape, 3)} to match depth, got {rgb.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected (3, 3), got shape {K.shape}")
    T = as_pose(T_scene_cam, "T_scene_cam")
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
    pts_cam, pix = backproject(depth, K, valid)
    pts = transform_points(T, pts_cam).astype(np.float32)
    cols = rgb.reshape(-1, 3)[pix].astype(np.float32) / 255.0
    det = get_detector(cfg.detector)
    keep_table = det.keep_table if cfg.keep_table_points is None else cfg.keep_table_points
    min_h = -cfg.table_band_m if keep_table else cfg.workspace_min_height_m
    m = crop_workspace(pts, min_h, cfg.workspace_max_height_m, cfg.workspace_half_extent_m)
    pts, cols = pts[m], cols[m]
    rng = np.random.default_rng(cfg.seed)
    idx = sample_points(len(pts), cfg.num_points, rng, min_points=getattr(det, "min_points", 0))
    return pts[idx], cols[idx]


def with_provenance(gs: GraspSet, view_id: int, view_kind: str, detector: str) -> GraspSet:
    """The same grasps with their view id, view kind and detector name set."""
    if view_kind not in VIEW_KINDS and view_kind != "":
        raise ValueError(f"view_kinds: expected one of {VIEW_KINDS}, got {view_kind!r}")
    return GraspSet.create(
        rotation=gs.rotation, translation=gs.translation, width=gs.width, score=gs.score, depth=gs.depth,
        height=gs.height, object_id=gs.object_id, view_id=view_id, view_kind=view_kind, detector=detector,
        extra=gs.extra,
    )


def detect_views(
    rgbs: np.ndarray,
    depths: np.ndarray,
    K: np.ndarray,
    poses: np.ndarray,
    view_ids: np.ndarray,
    view_kinds,
    cfg,
    valids: np.ndarray | None = None,
) -> GraspSet:
    """Detect grasps in every view and return them together, in the scene frame.

    Args:
        rgbs: (V, H, W, 3) uint8 rendered colour.
        depths: (V, H, W) float32 rendered depth, metres (0 = none).
        K: (3, 3) intrinsics shared by the views.
        poses: (V, 4, 4) T_scene←cam per view.
        view_ids: (V,) int view ids (provenance).
        view_kinds: (V,) ``real`` / ``novel`` (provenance).
        cfg: DetectConfig.
        valids: optional (V, H, W) bool pixel masks.

    Returns:
        GraspSet, scene frame, views in the given order, each view's grasps best first, with
        ``view_id``, ``view_kind`` and ``detector`` set. Each view is sampled with its own seed
        (:func:`view_seed`), so its grasps do not depend on the other views.
    """
    rgbs = np.asarray(rgbs)
    depths = np.asarray(depths)
    poses = np.asarray(poses, dtype=np.float64)
    view_ids = np.asarray(view_ids).reshape(-1)
    kinds = [str(k) for k in np.asarray(view_kinds, dtype=object).reshape(-1)]
    V = len(depths)
    if depths.ndim != 3:
        raise ValueError(f"depths: expected (V, H, W), got shape {depths.shape}")
    if rgbs.shape != (*depths.shape, 3):
        raise ValueError(f"rgbs: expected shape {(*depths.shape, 3)}, got {rgbs.shape}")
    if poses.shape != (V, 4, 4):
        raise ValueError(f"poses: expected ({V}, 4, 4), got shape {poses.shape}")
    if len(view_ids) != V or len(kinds) != V:
        raise ValueError(f"view_ids/view_kinds: expected {V} entries each, got {len(view_ids)} and {len(kinds)}")
    if valids is not None and np.asarray(valids).shape != depths.shape:
        raise ValueError(f"valids: expected shape {depths.shape}, got {np.asarray(valids).shape}")
    det = get_detector(cfg.detector)
    out = []
    for v in range(V):
        vcfg = cfg.model_copy(update={"seed": view_seed(cfg.seed, int(view_ids[v]))})
        pts, cols = prepare_view_cloud(
            rgbs[v], depths[v], K, poses[v], vcfg, None if valids is None else np.asarray(valids)[v]
        )
        gs = det.detect(pts, cols, vcfg, T_scene_cam=poses[v]) if len(pts) else GraspSet.empty()
        out.append(with_provenance(gs, int(view_ids[v]), kinds[v], det.name))
    return concat(out)


def detect_cloud(
    points: np.ndarray, cfg, colors: np.ndarray | None = None, T_scene_cam: np.ndarray | None = None
) -> GraspSet:
    """Grasps for one user cloud (``nvsgrasp detect --cloud``), in the cloud's own z-up frame.

    Args:
        points: (N, 3) metres; a z-up frame, or a camera frame if ``T_scene_cam`` is given.
        cfg: DetectConfig.
        colors: optional (N, 3) float in [0, 1].
        T_scene_cam: optional (4, 4) pose lifting camera-frame points to a z-up scene frame (table at
            z = 0); the grasps are then returned in that scene frame.

    Without ``T_scene_cam`` the table height is unknown, so no table filtering is done
    (``table_height_m`` is set to None); no workspace crop is applied in either case. A cloud of
    more than ``cfg.max_input_points`` points is first subsampled to that many (seeded, with a
    :class:`CloudSubsampledWarning`), so the detector's memory does not grow with the file.

    Returns:
        GraspSet (view_id -1, view_kind "", detector set).
    """
    pts = check_points(points)
    if colors is not None:
        colors = np.asarray(colors, dtype=np.float32)
        if colors.shape != pts.shape:
            raise ValueError(f"colors: expected shape {pts.shape} to match points, got {colors.shape}")
    keep = bound_points(len(pts), cfg.max_input_points, cfg.seed, "the detector input", "max_input_points")
    if keep is not None:
        pts = pts[keep]
        colors = None if colors is None else colors[keep]
    if T_scene_cam is not None:
        T_scene_cam = as_pose(T_scene_cam, "T_scene_cam")
        pts = transform_points(T_scene_cam, pts).astype(np.float32)
    else:
        cfg = cfg.model_copy(update={"table_height_m": None})
    det = get_detector(cfg.detector)
    gs = det.detect(pts, colors, cfg, T_scene_cam=T_scene_cam) if len(pts) else GraspSet.empty()
    return with_provenance(gs, -1, "", det.name)
