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


def box_on_table(n_box: int, n_table: int) -> np.ndarray:
    """A 5 x 5 x 10 cm box standing on a 40 cm table patch, as a float32 cloud (seeded)."""
    import trimesh

    box = trimesh.creation.box(extents=(0.05, 0.05, 0.1))
    box.apply_translation((0, 0, 0.05))
    table = np.c_[np.random.default_rng(0).uniform(-0.2, 0.2, (n_table, 2)), np.zeros(n_table)]
    return np.concatenate([trimesh.sample.sample_surface(box, n_box, seed=0)[0], table]).astype(np.float32)
