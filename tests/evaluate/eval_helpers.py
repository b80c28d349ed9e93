"""Helpers shared by the evaluation tests (imported by name; tests/evaluate is on sys.path): grasp frames,
primitive meshes at poses, one-set grasp sets."""

from __future__ import annotations

import numpy as np
import trimesh

from nvsgrasp.evaluate import SceneMesh
from nvsgrasp.geometry import make_pose
from nvsgrasp.grasps import GraspSet


def frame(approach, closing) -> np.ndarray:
    """Grasp rotation with columns approach, closing (orthogonalised), approach x closing."""
    a = np.asarray(approach, float)
    a = a / np.linalg.norm(a)
    b = np.asarray(closing, float)
    b = b - a * (a @ b)
    b = b / np.linalg.norm(b)
    return np.stack([a, b, np.cross(a, b)], axis=1)


def box(object_id=0, extents=(0.04, 0.04, 0.04), center=(0, 0, 0.02), R=None) -> SceneMesh:
    R = np.eye(3) if R is None else R
    return SceneMesh.from_trimesh(object_id, trimesh.creation.box(extents=extents), make_pose(R, center))


def cylinder(object_id=0, radius=0.03, height=0.1, center=(0, 0, 0.05), sections=256) -> SceneMesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    return SceneMesh.from_trimesh(object_id, m, make_pose(np.eye(3), center))


def grasps(R, t, width=0.08, depth=0.02, set_name="real", **kw) -> GraspSet:
    R = np.asarray(R, float).reshape(-1, 3, 3)
    g = GraspSet.create(rotation=R, translation=np.asarray(t, float).reshape(-1, 3), width=width, depth=depth, **kw)
    return g.with_extra(set=np.full(len(g), set_name, dtype=object))
