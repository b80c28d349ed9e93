"""Gripper collision: graspnetAPI's evaluation gripper as three boxes, against every object and the table.

The gripper (docs/evaluate.md §3, in gripper coordinates x = approach, y = closing, z = height; w =
width, d = depth, fw = finger width 0.01 m, db = depth base 0.02 m, h = height 0.02 m; the
grasp's own ``height`` column is not used, as in graspnetAPI):

=========  ===================  ===========================  ============
box        x                    y                            z
=========  ===================  ===========================  ============
left       [-db, d]             [-(w/2 + fw), -w/2]          [-h/2, h/2]
right      [-db, d]             [w/2, w/2 + fw]              [-h/2, h/2]
bottom     [-(db + fw), -db]    [-(w/2 + fw), w/2 + fw]      [-h/2, h/2]
=========  ===================  ===========================  ============

graspnetAPI counts scene *points* (model vertices and a table point grid) inside these boxes; we
test the solid boxes against the meshes' triangles with python-fcl (exact; no sampling), and
against the table as a solid slab (x, y ∈ [-0.5, 0.5], z ∈ [-0.05, 0]) with a vectorised exact
separating-axis test that a test proves equal to fcl's box-box result. A triangle mesh in fcl is a surface,
so a box wholly inside an object meets no triangle: the box centres are also tested for being
inside an object (ray parity), so that a finger buried in an object counts as a collision.

A broad phase on each object's axis-aligned and then oriented bounding box (vectorised, exact
separating-axis tests) leaves fcl only the (grasp, box, object) triples whose bounds overlap, and
a grasp's remaining triples are skipped once it collides.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from nvsgrasp.evaluate.scene import MeshIndex

if TYPE_CHECKING:  # annotations only (as in nvsgrasp.views)
    from nvsgrasp.config import EvaluateConfig

__all__ = ["CollisionResult", "gripper_boxes", "gripper_collision", "obb_overlaps_aabb"]

#: Box order in :func:`gripper_boxes`.
BOX_NAMES = ("left", "right", "bottom")


@dataclass(frozen=True)
class CollisionResult:
    """Per grasp: does the evaluation gripper collide?

    Attributes:
        collision: (N,) bool with any object or the table.
        with_table: (N,) bool with the table slab.
        with_object: (N,) bool with an object mesh (surface intersection or a box centre inside).
    """

    collision: np.ndarray
    with_table: np.ndarray
    with_object: np.ndarray


def gripper_boxes(
    rotation: np.ndarray, translation: np.ndarray, width: np.ndarray, depth: np.ndarray, cfg: EvaluateConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Scene-frame centres and side lengths of the three gripper boxes of N grasps (module table).

    Args:
        rotation: (N, 3, 3) grasp rotations (columns approach, closing, height), scene frame.
        translation: (N, 3) grasp centres, m.
        width: (N,) jaw opening, m. depth: (N,) finger-tip depth, m.
        cfg: gripper dimensions (``finger_width_m``, ``gripper_height_m``, ``depth_base_m``).

    Returns:
        centers: (N, 3, 3) [grasp, box (left, right, bottom), xyz], m; sizes: (N, 3, 3) full side
        lengths along the gripper axes (x, y, z), m. Each box's orientation is the grasp rotation.
    """
    w = np.asarray(width, dtype=np.float64)
    d = np.asarray(depth, dtype=np.float64)
    n = len(w)
    fw, db, h = cfg.finger_width_m, cfg.depth_base_m, cfg.gripper_height_m
    local = np.zeros((n, 3, 3))
    sizes = np.zeros((n, 3, 3))
    finger_len = np.maximum(d + db, 0.0)
    for k, sign in ((0, -1.0), (1, 1.0)):
        local[:, k, 0] = (d - db) / 2
        local[:, k, 1] = sign * (w / 2 + fw / 2)
        sizes[:, k] = np.stack([finger_len, np.full(n, fw), np.full(n, h)], axis=1)
    local[:, 2, 0] = -db - fw / 2
    sizes[:, 2] = np.stack([np.full(n, fw), w + 2 * fw, np.full(n, h)], axis=1)
    R = np.asarray(rotation, dtype=np.float64)
    centers = np.asarray(translation, dtype=np.float64)[:, None, :] + np.einsum("nij,nbj->nbi", R, local)
    return centers, sizes


def _box_aabbs(rotation: np.ndarray, centers: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Half extents of an oriented box along the scene axes: |R| @ (size / 2).
    half = np.einsum("nij,nbj->nbi", np.abs(rotation), sizes / 2)
    return centers - half, centers + half


def obb_overlaps_aabb(
    centers: np.ndarray, rotation: np.ndarray, half_sizes: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> np.ndarray:
    """Exact overlap of oriented boxes with one axis-aligned box (separating-axis theorem, 15 axes).

    Args:
        centers: (N, B, 3) box centres; rotation: (N, 3, 3) shared by the B boxes of a row (columns =
            box axes); half_sizes: (N, B, 3) half side lengths along those axes.
        lo, hi: (3,) corners of the axis-aligned box.

    Returns:
        (N, B) bool, True where the closed boxes intersect (touching counts).
    """
    R = np.asarray(rotation, dtype=np.float64)
    c_a = (np.asarray(lo, dtype=np.float64) + np.asarray(hi, dtype=np.float64)) / 2
    h_a = (np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)) / 2
    d = np.asarray(centers, dtype=np.float64) - c_a  # (N, B, 3)
    h_b = np.asarray(half_sizes, dtype=np.float64)
    # Candidate axes: the 3 world axes, the 3 box axes and their 9 cross products, all (N, 15, 3).
    eye = np.broadcast_to(np.eye(3), R.shape)
    box_axes = np.swapaxes(R, 1, 2)  # rows = box axes
    cross = np.cross(eye[:, :, None, :], box_axes[:, None, :, :]).reshape(-1, 9, 3)
    axes = np.concatenate([eye, box_axes, cross], axis=1)
    # Projection radii: AABB sum_k h_a[k] |L_k|; OBB sum_k h_b[k] |L . R[:, k]|.
    r_a = np.abs(axes) @ h_a  # (N, 15)
    proj_b = np.abs(axes @ R)  # (N, 15, 3)
    r_b = proj_b @ np.swapaxes(h_b, 1, 2)  # (N, 15, B)
    dist = np.abs(axes @ np.swapaxes(d, 1, 2))  # (N, 15, B)
    # A degenerate cross product (parallel axes) has zero length: it separates nothing.
    separated = dist > r_a[:, :, None] + r_b + 1e-12
    return ~separated.any(axis=1)


def gripper_collision(
    rotation: np.ndarray,
    translation: np.ndarray,
    width: np.ndarray,
    depth: np.ndarray,
    index: MeshIndex,
    cfg: EvaluateConfig,
) -> CollisionResult:
    """Collision of the evaluation gripper of N grasps with the objects and the table (python-fcl).

    Args:
        rotation: (N, 3, 3), translation: (N, 3), width: (N,), depth: (N,): the grasps, scene frame, m.
        index: the scene's meshes.
        cfg: gripper and table dimensions.

    Returns:
        :class:`CollisionResult`.
    """
    import fcl

    R = np.asarray(rotation, dtype=np.float64)
    n = len(R)
    centers, sizes = gripper_boxes(R, translation, width, depth, cfg)
    lo, hi = _box_aabbs(R, centers, sizes)
    present = sizes.min(axis=2) > 0  # a zero-length finger (depth <= -depth_base) is no box

    # Table: an exact separating-axis test (box vs axis-aligned slab), vectorised; equal to fcl's
    # box-box result (tests/evaluate/test_eval_collision.py compares them).
    half = cfg.table_half_extent_m
    t_lo = np.array([-half, -half, -cfg.table_thickness_m])
    t_hi = np.array([half, half, 0.0])
    table_hit = present & np.all((lo <= t_hi) & (hi >= t_lo), axis=2)  # bounds first: most boxes are above
    rows = np.flatnonzero(table_hit.any(axis=1))
    table_hit[rows] &= obb_overlaps_aabb(centers[rows], R[rows], sizes[rows] / 2, t_lo, t_hi)
    with_table = table_hit.any(axis=1)

    # Objects: buried box centres (ray parity), then bounds broad phase and fcl box-vs-BVH.
    with_object = np.zeros(n, dtype=bool)
    if cfg.collision_inside_test and n:
        inside = index.inside(centers.reshape(-1, 3)).reshape(n, 3) & present
        with_object |= inside.any(axis=1)
    overlap = present[:, :, None] & np.all(
        (lo[:, :, None, :] <= index.aabb_max[None, None]) & (hi[:, :, None, :] >= index.aabb_min[None, None]), axis=3
    )  # (N, 3, K)
    overlap &= ~with_object[:, None, None]
    # Refine with each object's oriented bounding box (exact SAT in the box's own frame).
    for k in range(len(index.object_ids)):
        rows = np.flatnonzero(overlap[:, :, k].any(axis=1))
        if len(rows) == 0:
            continue
        Rk = index.obb_rotation[k]
        c_k = np.einsum("ji,nbj->nbi", Rk, centers[rows] - index.obb_center[k])
        R_k = np.einsum("ji,njl->nil", Rk, R[rows])
        overlap[rows, :, k] &= obb_overlaps_aabb(c_k, R_k, sizes[rows] / 2, index.obb_lo[k], index.obb_hi[k])
    objs = index.fcl_objects()
    request = fcl.CollisionRequest()
    for g, b, k in zip(*np.nonzero(overlap)):
        if with_object[g]:
            continue
        box = fcl.CollisionObject(fcl.Box(*sizes[g, b]), fcl.Transform(R[g], centers[g, b]))
        if fcl.collide(box, objs[k], request, fcl.CollisionResult()):
            with_object[g] = True
    return CollisionResult(collision=with_table | with_object, with_table=with_table, with_object=with_object)
