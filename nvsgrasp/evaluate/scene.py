"""Object meshes at their true poses, and the ray-casting / collision structures built from them once.

The scene frame is the table frame (docs/architecture.md): the table top is the plane z = 0, and the
table itself is GraspNet's evaluation slab x, y ∈ [-0.5, 0.5] m, z ∈ [-0.05, 0] m (docs/dataset.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nvsgrasp.geometry import as_pose, transform_points

__all__ = ["MeshIndex", "SceneMesh", "scene_meshes"]


@dataclass(frozen=True, eq=False)
class SceneMesh:
    """One object's triangle mesh and its pose in the scene (table) frame.

    Attributes:
        object_id: 0-based object id (GraspNet's), reported as the grasp owner.
        vertices: (V, 3) float64 vertex positions in the object frame, m.
        faces: (F, 3) int64 vertex indices of each triangle (counter-clockwise = outward).
        pose: (4, 4) float64 T_table←obj.
    """

    object_id: int
    vertices: np.ndarray
    faces: np.ndarray
    pose: np.ndarray

    def __post_init__(self) -> None:
        name = f"SceneMesh(object_id={self.object_id})"
        v = np.asarray(self.vertices, dtype=np.float64)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"{name}.vertices: expected shape (V, 3) with V > 0, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}.vertices: contains non-finite values")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"{name}.faces: expected shape (F, 3) with F > 0, got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"{name}.faces: expected integer vertex indices, got dtype {f.dtype}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"{name}.faces: vertex index out of range [0, {len(v)}) (min {f.min()}, max {f.max()})")
        object.__setattr__(self, "object_id", int(self.object_id))
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f.astype(np.int64))
        object.__setattr__(self, "pose", as_pose(self.pose, name=f"{name}.pose"))

    @property
    def world_vertices(self) -> np.ndarray:
        """(V, 3) float64 vertices in the scene frame."""
        return transform_points(self.pose, self.vertices)

    @classmethod
    def from_trimesh(cls, object_id: int, mesh, pose: np.ndarray) -> SceneMesh:
        """From a ``trimesh.Trimesh`` in the object frame and its pose T_table←obj (4, 4)."""
        return cls(object_id=object_id, vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces), pose=pose)


def scene_meshes(objects: Sequence) -> list[SceneMesh]:
    """Load the meshes of a scene's objects (``nvsgrasp.data.graspnet.Scene.objects``) with trimesh.

    Args:
        objects: records with ``object_id``, ``mesh_path`` (a mesh file in the object frame, m) and
            ``pose`` (T_table←obj).

    Raises:
        ValueError: naming the mesh file if it cannot be read as a triangle mesh.
    """
    import trimesh

    out = []
    for o in objects:
        try:
            mesh = trimesh.load(o.mesh_path, force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types; name the file and keep the cause
            raise ValueError(f"{o.mesh_path}: cannot read mesh: {exc}") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise ValueError(f"{o.mesh_path}: not a triangle mesh with faces")
        out.append(SceneMesh.from_trimesh(o.object_id, mesh, o.pose))
    return out


class MeshIndex:
    """All objects of a scene in the scene frame, ready for ray casting, closest points and collision.

    Built once per evaluation: an Open3D ``RaycastingScene`` over every object's triangles, the
    objects' axis-aligned bounding boxes (broad phase) and, on first use, one python-fcl BVH per
    object plus the table box.

    Attributes:
        object_ids: (K,) int64 object id of each mesh, in input order.
        aabb_min, aabb_max: (K, 3) float64 scene-frame bounds of each object.
        obb_rotation, obb_center, obb_lo, obb_hi: (K, 3, 3), (K, 3), (K, 3), (K, 3) an oriented
            bounding box per object: vertices v satisfy obb_lo <= R^T (v - center) <= obb_hi.
    """

    def __init__(self, meshes: Sequence[SceneMesh]):
        import open3d as o3d

        meshes = list(meshes)
        if not meshes:
            raise ValueError("objects: at least one SceneMesh is needed to evaluate grasps")
        ids = [m.object_id for m in meshes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"objects: duplicate object ids {sorted({i for i in ids if ids.count(i) > 1})}")
        self.meshes = meshes
        self.object_ids = np.asarray(ids, dtype=np.int64)
        self.world_vertices = [m.world_vertices for m in meshes]
        self.aabb_min = np.stack([v.min(axis=0) for v in self.world_vertices])
        self.aabb_max = np.stack([v.max(axis=0) for v in self.world_vertices])
        # A second, tighter bound for the collision broad phase: a box along each object's
        # principal axes (any orientation bounds the vertices; PCA's is usually tight).
        self.obb_rotation = np.zeros((len(meshes), 3, 3))
        self.obb_center = np.zeros((len(meshes), 3))
        self.obb_lo = np.zeros((len(meshes), 3))
        self.obb_hi = np.zeros((len(meshes), 3))
        for k, v in enumerate(self.world_vertices):
            mu = v.mean(axis=0)
            _, _, vt = np.linalg.svd(v - mu, full_matrices=False)
            axes = vt.T if len(vt) == 3 else np.eye(3)
            if np.linalg.det(axes) < 0:
                axes[:, 2] *= -1
            p = (v - mu) @ axes
            self.obb_rotation[k], self.obb_center[k] = axes, mu
            self.obb_lo[k], self.obb_hi[k] = p.min(axis=0), p.max(axis=0)
        self._o3d = o3d
        self.raycaster = o3d.t.geometry.RaycastingScene()
        gids = []
        for v, m in zip(self.world_vertices, meshes):
            gids.append(
                self.raycaster.add_triangles(
                    o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32))
                )
            )
        # geometry id -> position in `meshes`; -1 for "no hit" (INVALID_ID is the max uint32).
        self._gid_to_index = np.full(max(gids) + 1, -1, dtype=np.int64)
        self._gid_to_index[np.asarray(gids)] = np.arange(len(gids))
        self._fcl_objects = None

    def _index_of(self, gids: np.ndarray) -> np.ndarray:
        gids = gids.astype(np.int64)
        out = np.full(gids.shape, -1, dtype=np.int64)
        ok = (gids >= 0) & (gids < len(self._gid_to_index))
        out[ok] = self._gid_to_index[gids[ok]]
        return out

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits of rays (M, 3) origins along unit (M, 3) directions, scene frame.

        Returns:
            t: (M,) float64 hit distance, m (inf if none); index: (M,) int64 mesh index (-1 if none);
            normal: (M, 3) float64 unit face normal at the hit (as wound, outward for a proper mesh).
        """
        o3d = self._o3d
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        ans = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        index = self._index_of(ans["geometry_ids"].numpy())
        normal = ans["primitive_normals"].numpy().astype(np.float64)
        norm = np.linalg.norm(normal, axis=1, keepdims=True)
        normal = np.divide(normal, norm, out=np.zeros_like(normal), where=norm > 0)
        return t, index, normal

    def nearest_object(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mesh index (M,) and distance (M,) m of the object surface nearest each point (M, 3)."""
        o3d = self._o3d
        ans = self.raycaster.compute_closest_points(o3d.core.Tensor(np.asarray(points, dtype=np.float32)))
        index = self._index_of(ans["geometry_ids"].numpy())
        dist = np.linalg.norm(ans["points"].numpy().astype(np.float64) - points, axis=1)
        return index, dist

    def inside(self, points: np.ndarray, nsamples: int = 3) -> np.ndarray:
        """(M,) bool: the point lies inside an object (ray parity, majority of ``nsamples`` rays).

        Exact for watertight, non-intersecting meshes (Open3D's assumption).
        """
        o3d = self._o3d
        occ = self.raycaster.compute_occupancy(o3d.core.Tensor(np.asarray(points, dtype=np.float32)), nsamples=nsamples)
        return occ.numpy().astype(bool)

    def fcl_objects(self) -> list:
        """One python-fcl CollisionObject (OBBRSS BVH over world-frame triangles) per mesh."""
        if self._fcl_objects is None:
            import fcl

            objs = []
            for v, m in zip(self.world_vertices, self.meshes):
                bvh = fcl.BVHModel()
                bvh.beginModel(len(v), len(m.faces))
                bvh.addSubModel(v, m.faces)
                bvh.endModel()
                objs.append(fcl.CollisionObject(bvh, fcl.Transform()))
            self._fcl_objects = objs
        return self._fcl_objects
