"""Helpers shared by the detection tests (imported by name; tests/detect is on sys.path)."""

from __future__ import annotations

import numpy as np


def object_signed_distance(scene, points: np.ndarray) -> np.ndarray:
    """Signed distance (m, negative inside) of scene-frame ``points`` to the union of the objects."""
    import open3d as o3d
    import trimesh

    rc = o3d.t.geometry.RaycastingScene()
    for obj in scene.objects:
        m = trimesh.load(obj.mesh_path, force="mesh")
        m.apply_transform(obj.pose)
        rc.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                         o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
    q = o3d.core.Tensor(np.asarray(points, np.float32))
    return rc.compute_signed_distance(q).numpy()
