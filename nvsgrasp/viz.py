"""Grasps in 3D for people: a glTF scene (objects, fused real-view cloud, grippers) and camera projections.

Pure functions on arrays and meshes; the caller reads the artifacts and writes the bytes.

* :func:`fuse_views` back-projects RGB-D views into one coloured point cloud in the scene frame.
* :func:`grasp_scene` assembles a ``trimesh.Scene``: one node per object mesh at its pose
  (``object_<id>``), the cloud (``cloud``), one gripper per grasp (``grasp_<i>``, coloured by
  evaluation outcome, nvsgrasp.gripper); :func:`scene_glb` encodes it as binary glTF.
* :func:`project_grippers` gives the camera-facing gripper triangles of a set of grasps in pixel
  coordinates, far to near, for drawing over an image (the report's grasp pictures).
* :func:`score_colors` colours grasps by score (``nvsgrasp detect --rgbd``'s picture and .glb) where
  no evaluation outcome exists.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nvsgrasp.geometry import backproject, crop_workspace, invert, transform_points
from nvsgrasp.grasps import GraspSet
from nvsgrasp.gripper import (
    DEFAULT_SHAPE,
    GRIPPER_FACES,
    GripperShape,
    grasp_colors,
    gripper_meshes,
    gripper_vertices,
)

__all__ = ["OBJECT_COLOR", "SCORE_CMAP", "ProjectedTriangles", "fuse_views", "grasp_scene", "project_grippers",
           "scene_glb", "score_colors"]

#: RGBA of the object meshes in the glTF scene (neutral grey, so that the grasp colours stand out).
OBJECT_COLOR = (170, 170, 175, 255)
#: The matplotlib colour map of :func:`score_colors` (viridis: dark blue = low, yellow = high;
#: perceptually uniform and readable in grey and by colour-blind readers).
SCORE_CMAP = "viridis"


def score_colors(score: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """(N, 4) uint8 RGBA of each grasp's score on :data:`SCORE_CMAP`, ``vmin`` → 0 and ``vmax`` → 1.

    ``vmin`` / ``vmax`` default to the scores' range; scores outside are clipped; with no range
    (all scores equal) every grasp gets the top colour.
    """
    from matplotlib import colormaps

    s = np.asarray(score, np.float64).reshape(-1)
    if len(s) == 0:
        return np.zeros((0, 4), np.uint8)
    lo = float(np.nanmin(s)) if vmin is None else float(vmin)
    hi = float(np.nanmax(s)) if vmax is None else float(vmax)
    t = np.clip((s - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.ones_like(s)
    return np.round(colormaps[SCORE_CMAP](np.nan_to_num(t, nan=0.0)) * 255).astype(np.uint8)


def fuse_views(
    depths: Sequence[np.ndarray], rgbs: Sequence[np.ndarray], K: np.ndarray, poses: Sequence[np.ndarray],
    max_points: int = 200_000, crop: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """One coloured cloud from RGB-D views with known poses, in the scene frame.

    Args:
        depths: per view (H, W) float depth, m (0 = none). rgbs: per view (H, W, 3) uint8.
        K: (3, 3) intrinsics. poses: per view (4, 4) T_scene←cam.
        max_points: keep at most this many points (every k-th, deterministic).
        crop: keep only points on or above the table and within its extent (the table top is kept).

    Returns:
        points (P, 3) float32 m, colors (P, 3) uint8.
    """
    if not (len(depths) == len(rgbs) == len(poses)):
        raise ValueError(f"fuse_views: {len(depths)} depth, {len(rgbs)} colour images and {len(poses)} poses")
    pts, cols = [], []
    for depth, rgb, T in zip(depths, rgbs, poses):
        p, idx = backproject(np.asarray(depth, np.float32), np.asarray(K, np.float64))
        rgb = np.asarray(rgb)
        if rgb.shape[:2] != np.asarray(depth).shape:
            raise ValueError(f"fuse_views: colour image {rgb.shape[:2]} and depth {np.asarray(depth).shape} differ")
        pts.append(transform_points(np.asarray(T, np.float64), p.astype(np.float64)))
        cols.append(rgb.reshape(-1, 3)[idx])
    points = np.concatenate(pts) if pts else np.zeros((0, 3))
    colors = np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8)
    if crop and len(points):
        keep = crop_workspace(points, min_height_m=-0.005)
        points, colors = points[keep], colors[keep]
    if max_points > 0 and len(points) > max_points:
        step = int(np.ceil(len(points) / max_points))
        points, colors = points[::step], colors[::step]
    return points.astype(np.float32), colors.astype(np.uint8)


def grasp_scene(
    objects: Sequence[Any], grasps: GraspSet, fc: np.ndarray, collision: np.ndarray | None = None,
    cloud_points: np.ndarray | None = None, cloud_colors: np.ndarray | None = None,
    shape: GripperShape = DEFAULT_SHAPE, grasp_rgba: np.ndarray | None = None,
):
    """A ``trimesh.Scene`` of the objects, the cloud and the grasps' grippers, in the scene frame.

    Args:
        objects: meshes with ``object_id``, ``vertices``, ``faces`` and ``pose`` (T_scene←obj), e.g.
            nvsgrasp.evaluate.scene.SceneMesh; each becomes node ``object_<id>`` with its pose as the
            node transform.
        grasps: N grasps, scene frame; grasp i becomes node ``grasp_<i>`` coloured by
            nvsgrasp.gripper.grasp_colors(fc, collision).
        fc: (N,) bool. collision: (N,) bool or null per grasp, or None.
        cloud_points, cloud_colors: optional (P, 3) float m / (P, 3) uint8: node ``cloud``.
        grasp_rgba: optional (N, 4) uint8 colour per grasp (e.g. :func:`score_colors`) instead of
            the outcome colours of ``fc`` and ``collision``.
    """
    import trimesh

    fc = np.asarray(fc, dtype=bool).reshape(-1)
    if len(fc) != len(grasps):
        raise ValueError(f"fc: expected {len(grasps)} values (one per grasp), got {len(fc)}")
    scene = trimesh.Scene()
    for o in objects:
        mesh = trimesh.Trimesh(vertices=np.asarray(o.vertices), faces=np.asarray(o.faces), process=False,
                               vertex_colors=np.tile(np.array(OBJECT_COLOR, np.uint8), (len(o.vertices), 1)))
        name = f"object_{int(o.object_id)}"
        scene.add_geometry(mesh, node_name=name, geom_name=name, transform=np.asarray(o.pose, np.float64))
    if cloud_points is not None and len(cloud_points):
        colors = None
        if cloud_colors is not None:
            c = np.asarray(cloud_colors, np.uint8)
            colors = np.concatenate([c, np.full((len(c), 1), 255, np.uint8)], axis=1)
        scene.add_geometry(trimesh.PointCloud(np.asarray(cloud_points, np.float64), colors=colors),
                           node_name="cloud", geom_name="cloud")
    rgba = grasp_colors(fc, collision) if grasp_rgba is None else np.asarray(grasp_rgba, np.uint8)
    for i, mesh in enumerate(gripper_meshes(grasps, rgba, shape)):
        scene.add_geometry(mesh, node_name=f"grasp_{i}", geom_name=f"grasp_{i}")
    return scene


def scene_glb(scene) -> bytes:
    """A ``trimesh.Scene`` as binary glTF 2.0 (.glb) bytes."""
    return scene.export(file_type="glb")


@dataclass(frozen=True)
class ProjectedTriangles:
    """Camera-facing gripper triangles in pixels, ordered far to near.

    Attributes:
        uv: (T, 3, 2) float64 pixel coordinates (u = column, v = row) of each triangle's corners.
        depth: (T,) float64 mean camera depth of each triangle, m.
        grasp: (T,) int64 index of the grasp each triangle belongs to.
        shade: (T,) float64 in [0, 1]: |cos| of the angle between the face normal and the view ray.
    """

    uv: np.ndarray
    depth: np.ndarray
    grasp: np.ndarray
    shade: np.ndarray


def project_grippers(grasps: GraspSet, K: np.ndarray, T_scene_cam: np.ndarray,
                     shape: GripperShape = DEFAULT_SHAPE, near_m: float = 0.01) -> ProjectedTriangles:
    """Project the grippers of scene-frame grasps into a pinhole camera (back faces culled).

    A gripper with any vertex closer than ``near_m`` to the camera plane is left out.
    """
    n = len(grasps)
    if n == 0:
        return ProjectedTriangles(np.zeros((0, 3, 2)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0))
    T_cam_scene = invert(np.asarray(T_scene_cam, np.float64))
    v = transform_points(T_cam_scene, gripper_vertices(grasps, shape).reshape(-1, 3)).reshape(n, 32, 3)
    ok = (v[:, :, 2] > near_m).all(axis=1)
    tri = v[:, GRIPPER_FACES]  # (N, 48, 3 corners, xyz)
    normal = np.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0])
    centre = tri.mean(axis=2)
    facing = np.einsum("nfi,nfi->nf", normal, centre)  # < 0: the face looks at the camera (at the origin)
    norm = np.linalg.norm(normal, axis=2) * np.linalg.norm(centre, axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        shade = np.abs(facing) / norm
    keep = ok[:, None] & (facing < 0) & np.isfinite(shade)
    K = np.asarray(K, np.float64)
    z = tri[..., 2]
    u = K[0, 0] * tri[..., 0] / np.where(z > 0, z, 1.0) + K[0, 2]
    w = K[1, 1] * tri[..., 1] / np.where(z > 0, z, 1.0) + K[1, 2]
    uv = np.stack([u, w], axis=-1)[keep]
    depth = centre[..., 2][keep]
    grasp = np.broadcast_to(np.arange(n)[:, None], keep.shape)[keep]
    order = np.argsort(-depth, kind="stable")
    return ProjectedTriangles(uv[order], depth[order], grasp[order].astype(np.int64), shade[keep][order])
