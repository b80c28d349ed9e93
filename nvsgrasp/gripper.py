"""The parallel-jaw gripper drawn for a grasp: four boxes (two fingers, palm, approach stem) as a mesh.

Geometry in gripper coordinates (GraspNet convention, nvsgrasp.grasps: x = approach, y = closing,
z = height; the origin is the grasp centre, the finger tips reach x = depth). With w = the grasp's
width, d = its depth and the :class:`GripperShape` sizes fw (finger width), h (height), db (depth
base) and L (stem length):

=========  =============================  ===========================  ============
box        x                              y                            z
=========  =============================  ===========================  ============
left       [-(db + fw), d]                [-(w/2 + fw), -w/2]          [-h/2, h/2]
right      [-(db + fw), d]                [w/2, w/2 + fw]              [-h/2, h/2]
palm       [-(db + fw), -db]              [-w/2, w/2]                  [-h/2, h/2]
stem       [-(db + fw + L), -(db + fw)]   [-fw/2, fw/2]                [-h/2, h/2]
=========  =============================  ===========================  ============

so the jaws' inner faces are w apart and the whole gripper spans d + db + fw + L along the
approach, w + 2 fw along the closing axis and h along the height axis. The layout and the default
sizes (fw = h = 0.004 m, db = 0.02 m, L = 0.04 m) are those of graspnetAPI's drawing gripper
(graspnetAPI, graspnetAPI/utils/utils.py, ``plot_gripper_pro_max``); this is a picture, not the
evaluation gripper of nvsgrasp.evaluate.collision (thicker, no stem).

Colours say what the evaluation found (:func:`grasp_categories`): green = force closure and
collision-free, orange = force closure but the evaluation gripper collides, blue = force closure
with collision not checked, red = not force closure. The same meshes and colours serve the
report's pictures and ``nvsgrasp show``'s glTF scene (nvsgrasp.viz).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from nvsgrasp.grasps import GraspSet

__all__ = [
    "BOX_NAMES", "CATEGORIES", "CATEGORY_COLORS", "CATEGORY_LABELS", "DEFAULT_SHAPE", "GRIPPER_FACES", "GripperShape",
    "grasp_categories", "grasp_colors", "gripper_boxes", "gripper_mesh", "gripper_meshes", "gripper_vertices",
]

#: Box order in :func:`gripper_boxes` and in the vertex array (8 vertices per box).
BOX_NAMES = ("left", "right", "palm", "stem")


@dataclass(frozen=True)
class GripperShape:
    """Sizes of the drawn gripper, m (defaults: graspnetAPI's ``plot_gripper_pro_max``).

    Attributes:
        finger_width: finger thickness along the closing axis; also the palm's thickness along the
            approach axis and the stem's along the closing axis.
        height: extent of every box along the height axis.
        depth_base: the fingers reach this far behind the grasp centre (before the palm).
        stem_length: length of the approach stem behind the palm.
    """

    finger_width: float = 0.004
    height: float = 0.004
    depth_base: float = 0.02
    stem_length: float = 0.04

    def __post_init__(self) -> None:
        for name in ("finger_width", "height", "depth_base", "stem_length"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0 or (v == 0 and name != "depth_base"):
                raise ValueError(f"GripperShape.{name}: expected a positive length in m, got {v}")


#: The default drawing gripper (graspnetAPI's sizes).
DEFAULT_SHAPE = GripperShape()

# Corner k of a box has coordinate lo or hi on axis a according to bit a of k: (x, y, z) bits (1, 2, 4).
_CORNER_BITS = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)], dtype=bool)
# Twelve triangles per box, counter-clockwise seen from outside (outward normals).
_BOX_FACES = np.array([
    [0, 2, 3], [0, 3, 1],  # z = lo (normal -z)
    [4, 5, 7], [4, 7, 6],  # z = hi (+z)
    [0, 1, 5], [0, 5, 4],  # y = lo (-y)
    [2, 6, 7], [2, 7, 3],  # y = hi (+y)
    [0, 4, 6], [0, 6, 2],  # x = lo (-x)
    [1, 3, 7], [1, 7, 5],  # x = hi (+x)
], dtype=np.int64)
#: (48, 3) triangles of one gripper into its 32 vertices (:func:`gripper_vertices`), outward normals.
GRIPPER_FACES = np.concatenate([_BOX_FACES + 8 * b for b in range(len(BOX_NAMES))])


def gripper_boxes(width: np.ndarray | float, depth: np.ndarray | float,
                  shape: GripperShape = DEFAULT_SHAPE) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corners of the four boxes in gripper coordinates (module table).

    Args:
        width: (N,) or scalar jaw opening, m. depth: (N,) or scalar finger-tip depth, m.

    Returns:
        lo, hi: (N, 4, 3) float64, boxes in :data:`BOX_NAMES` order, axes (approach, closing, height).
    """
    w, d = np.broadcast_arrays(np.atleast_1d(np.asarray(width, np.float64)), np.atleast_1d(np.asarray(depth, np.float64)))
    n = len(w)
    fw, h, db, stem = shape.finger_width, shape.height, shape.depth_base, shape.stem_length
    back = np.full(n, -(db + fw))
    lo = np.zeros((n, 4, 3))
    hi = np.zeros((n, 4, 3))
    lo[:, 0] = np.stack([back, -(w / 2 + fw), np.full(n, -h / 2)], axis=1)
    hi[:, 0] = np.stack([d, -w / 2, np.full(n, h / 2)], axis=1)
    lo[:, 1] = np.stack([back, w / 2, np.full(n, -h / 2)], axis=1)
    hi[:, 1] = np.stack([d, w / 2 + fw, np.full(n, h / 2)], axis=1)
    lo[:, 2] = np.stack([back, -w / 2, np.full(n, -h / 2)], axis=1)
    hi[:, 2] = np.stack([np.full(n, -db), w / 2, np.full(n, h / 2)], axis=1)
    lo[:, 3] = np.stack([back - stem, np.full(n, -fw / 2), np.full(n, -h / 2)], axis=1)
    hi[:, 3] = np.stack([back, np.full(n, fw / 2), np.full(n, h / 2)], axis=1)
    return lo, hi


def gripper_vertices(grasps: GraspSet, shape: GripperShape = DEFAULT_SHAPE) -> np.ndarray:
    """(N, 32, 3) float64 vertices of each grasp's gripper in the grasps' frame (faces: :data:`GRIPPER_FACES`)."""
    lo, hi = gripper_boxes(grasps.width, grasps.depth, shape) if len(grasps) else (np.zeros((0, 4, 3)),) * 2
    local = np.where(_CORNER_BITS[None, None], hi[:, :, None, :], lo[:, :, None, :]).reshape(len(grasps), 32, 3)
    return np.einsum("nij,nvj->nvi", grasps.rotation, local) + grasps.translation[:, None, :]


# ---------------------------------------------------------------------- colours
#: Evaluation outcome categories, in drawing order (bottom to top).
CATEGORIES = ("not_fc", "fc_unchecked", "fc_colliding", "fc_free")
CATEGORY_LABELS = {
    "fc_free": "force closure, collision-free",
    "fc_colliding": "force closure, gripper collides",
    "fc_unchecked": "force closure, collision not checked",
    "not_fc": "not force closure",
}
#: RGBA uint8 per category (matplotlib's tab10 green, orange, blue, red).
CATEGORY_COLORS = {
    "fc_free": (44, 160, 44, 255),
    "fc_colliding": (255, 127, 14, 255),
    "fc_unchecked": (31, 119, 180, 255),
    "not_fc": (214, 39, 40, 255),
}


def _known_bool(values: Any, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(value, known) of a possibly nullable boolean column (None, NaN and pandas NA = unknown)."""
    if values is None:
        return np.zeros(n, bool), np.zeros(n, bool)
    obj = np.asarray(values, dtype=object).reshape(-1)
    if len(obj) != n:
        raise ValueError(f"expected {n} collision values, got {len(obj)}")
    known = ~np.asarray(pd.isna(obj), dtype=bool)
    value = np.array([bool(v) if k else False for v, k in zip(obj, known)], dtype=bool)
    return value, known


def grasp_categories(fc: Sequence[bool] | np.ndarray, collision: Sequence[Any] | np.ndarray | None = None) -> np.ndarray:
    """(N,) category name of each grasp (:data:`CATEGORIES`) from force closure and gripper collision.

    Args:
        fc: (N,) bool force closure. collision: (N,) bool or null (not checked), or None for all unchecked.
    """
    fc = np.asarray(fc, dtype=bool).reshape(-1)
    coll, known = _known_bool(collision, len(fc))
    out = np.full(len(fc), "not_fc", dtype=object)
    out[fc & known & ~coll] = "fc_free"
    out[fc & known & coll] = "fc_colliding"
    out[fc & ~known] = "fc_unchecked"
    return out


def grasp_colors(fc: Sequence[bool] | np.ndarray, collision: Sequence[Any] | np.ndarray | None = None) -> np.ndarray:
    """(N, 4) uint8 RGBA of each grasp's category (:data:`CATEGORY_COLORS`)."""
    cats = grasp_categories(fc, collision)
    return np.array([CATEGORY_COLORS[c] for c in cats], dtype=np.uint8).reshape(-1, 4)


# ---------------------------------------------------------------------- meshes
def gripper_mesh(grasps: GraspSet, index: int = 0, color: Sequence[int] | None = None,
                 shape: GripperShape = DEFAULT_SHAPE):
    """One grasp's gripper as a ``trimesh.Trimesh`` (32 vertices, 48 triangles) in the grasps' frame.

    Args:
        grasps: the set; ``index`` picks the grasp.
        color: RGBA uint8 for every face (default: light grey).
    """
    if not 0 <= index < len(grasps):
        raise ValueError(f"index {index} out of range for {len(grasps)} grasp(s)")
    return gripper_meshes(grasps.subset([index]), None if color is None else np.asarray(color)[None], shape)[0]


def gripper_meshes(grasps: GraspSet, colors: np.ndarray | None = None, shape: GripperShape = DEFAULT_SHAPE) -> list:
    """One ``trimesh.Trimesh`` per grasp, in the grasps' frame, each in one colour.

    The colour is given per vertex, as glTF stores it: a .glb of these meshes has the same bytes as
    with the colour per face, and trimesh's export skips converting faces' colours to vertices'
    (2.5x faster for 500 grippers, docs/measurements.md, Report).

    Args:
        colors: (N, 4) uint8 RGBA per grasp (e.g. :func:`grasp_colors`); default light grey.
    """
    import trimesh

    n = len(grasps)
    cols = np.tile(np.array([[200, 200, 200, 255]], np.uint8), (n, 1)) if colors is None else np.asarray(colors)
    if cols.shape != (n, 4):
        raise ValueError(f"colors: expected shape ({n}, 4), got {cols.shape}")
    verts = gripper_vertices(grasps, shape)
    return [trimesh.Trimesh(vertices=verts[i], faces=GRIPPER_FACES, process=False,
                            vertex_colors=np.tile(cols[i].astype(np.uint8), (len(verts[i]), 1)))
            for i in range(n)]
