"""graspnetAPI's reading of the evaluation (``evaluate.mode = graspnetapi``, docs/evaluate.md §3.3).

Written from the published definitions in graspnetAPI (github.com/graspnet/graspnetAPI:
``graspnet_eval.GraspNetEval.eval_scene``, ``utils/eval_utils.py``: ``eval_grasp``,
``collision_detection``, ``get_grasp_score``, ``create_table_points``, ``voxel_sample_points``) and
the Dex-Net code it calls (``ParallelJawPtGrasp3D.close_fingers`` / ``find_contact``,
``Contact3D``, ``PointGraspMetrics3D.force_closure``). Per grasp, widths already clipped:

1. **Model points**: each object's mesh surface, sampled densely (``model_samples_per_voxel`` per
   voxel area, seeded) in the object frame and voxel-downsampled at ``model_voxel_size_m``
   (Open3D ``voxel_down_sample``: one centroid per occupied voxel), then posed. graspnetAPI
   voxelises the vertices of its dense scanned models instead; surface samples make coarse
   meshes (a box has 8 vertices) fill every surface voxel too.
2. **Owner**: the object of the model point nearest (Euclidean, no cap) the grasp *translation*.
3. **Contacts on the owner only**: Dex-Net grasp centre c = translation + depth · approach, axis =
   the closing axis; jaw 1 starts at c − (w/2) a and moves +a to c, jaw 2 starts at c + (w/2) a and
   moves −a; the first surface of the owner met within w/2 is the contact (a ray cast against
   the owner's mesh alone: other objects are transparent, as they are to Dex-Net's per-object SDF).
4. **Normals**: the gradient of the owner's distance field at the contact moved back
   ``sdf_normal_offset_m`` along the jaw's travel: the unit vector from the closest surface point
   to that query, or, when the query lies on the surface (offset 0, the default), the closest
   face's normal (the hit face's). Oriented against the travel (Dex-Net's ``Contact3D``).
5. **Force closure**: Dex-Net's two-contact test with |n · v| (:func:`.force_closure.force_closure`);
   ``get_grasp_score`` tries μ from the largest down: −1 when the largest μ fails, else the
   smallest μ of the list that works (the test is monotone in μ, so this is the first failure's
   predecessor of graspnetAPI's descending loop).
6. **Points collision** (``collision_detection``): scene points = every object's model points plus
   the table grid (``create_table_points``, not downsampled), cropped to the owner's model-point
   bounds ± ``workspace_margin_m`` (strict); in gripper coordinates p' = Rᵀ(p − t), with all
   inequalities strict, a grasp collides when a point lies in the slab |z| < h/2 and in the left
   finger (−db < x < d, −(w/2 + fw) < y < −w/2), the right finger (−db < x < d, w/2 < y < w/2 + fw)
   or the palm (−db − fw < x < −db, |y| < w/2 + fw); it is *empty* when fewer than
   ``empty_threshold_points`` points lie in |z| < h/2, −db < x < d, |y| ≤ w/2.
7. **Score** = −1 for colliding or empty grasps, else step 5's.

Pure: numpy, scipy, trimesh and Open3D; no files.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from nvsgrasp.evaluate.contacts import JawContacts, contact_columns
from nvsgrasp.evaluate.force_closure import force_closure
from nvsgrasp.evaluate.scene import MeshIndex, SceneMesh
from nvsgrasp.geometry import transform_points
from nvsgrasp.grasps import GraspSet

if TYPE_CHECKING:  # annotations only (as in nvsgrasp.views)
    from nvsgrasp.config import EvaluateConfig

__all__ = [
    "PointCollision",
    "ScenePoints",
    "assign_nearest",
    "empty_grasps",
    "evaluate_poses",
    "model_points",
    "owner_contacts",
    "point_collision",
    "scene_points",
    "table_points",
]

#: Grasps per batch of the point test (bounds the candidate-point arrays).
_BATCH = 1024


@dataclass(frozen=True)
class ScenePoints:
    """graspnetAPI's point scene (scene frame): every object's model points, then the table grid.

    Attributes:
        points: (P, 3) float64, m.
        source: (P,) int64 position of each point's object in the objects list; -1 for table points.
        n_model: the first ``n_model`` points are model points (the owner search uses only these).
        lo, hi: (K, 3) float64 bounds of each object's model points, m.
    """

    points: np.ndarray
    source: np.ndarray
    n_model: int
    lo: np.ndarray
    hi: np.ndarray


@dataclass(frozen=True)
class PointCollision:
    """graspnetAPI's point test per grasp.

    Attributes:
        collision: (N,) bool a scene point lies in a finger or the palm (graspnetAPI's
            ``collision_mask`` before it ORs in the empty mask).
        with_table, with_object: (N,) bool which kind of point fired.
        n_inner: (N,) int64 scene points between the fingers.
        empty: (N,) bool ``n_inner < empty_threshold_points``.
    """

    collision: np.ndarray
    with_table: np.ndarray
    with_object: np.ndarray
    n_inner: np.ndarray
    empty: np.ndarray


def model_points(mesh: SceneMesh, voxel_size: float, samples_per_voxel: float = 20.0, seed: int = 0) -> np.ndarray:
    """An object's model points, scene frame (M, 3) float64 (module step 1).

    The surface is sampled uniformly by area (``ceil(samples_per_voxel · area / voxel_size²)``
    points, ``seed``) in the object frame, voxel-downsampled there (Open3D, centroid per voxel, as
    graspnetAPI's ``voxel_sample_points``) and moved to the scene by the object's pose.
    """
    import open3d as o3d
    import trimesh

    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    area = float(tm.area)
    if area > 0:
        count = max(1, math.ceil(samples_per_voxel * area / voxel_size**2))
        pts, _ = trimesh.sample.sample_surface(tm, count, seed=seed)
        pts = np.asarray(pts, dtype=np.float64)
    else:  # degenerate mesh: its vertices are all there is
        pts = mesh.vertices
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(pts)
    down = np.asarray(cloud.voxel_down_sample(voxel_size).points, dtype=np.float64)
    return transform_points(mesh.pose, down)


def table_points(half_extent: float, thickness: float, grid: float) -> np.ndarray:
    """graspnetAPI's table points (``create_table_points``), scene frame (T, 3) float64.

    x, y over [−half_extent, half_extent] and z over [−thickness, 0], ``int(extent / grid)`` points
    per axis including both ends (np.linspace): with the defaults 125 × 125 × 6 points, 8.06 mm
    apart in x and y and 10 mm in z, the top layer at z = 0. Not downsampled (as there).
    """
    lx = 2.0 * half_extent
    xs = np.linspace(0.0, lx, int(lx / grid)) - half_extent
    zs = np.linspace(0.0, thickness, int(thickness / grid)) - thickness
    x, y, z = np.meshgrid(xs, xs, zs, indexing="xy")
    return np.stack([x, y, z], axis=-1).reshape(-1, 3)


def scene_points(meshes: Sequence[SceneMesh], cfg: EvaluateConfig) -> ScenePoints:
    """Model points of every mesh (:func:`model_points`) followed by the table (:func:`table_points`)."""
    models = [model_points(m, cfg.model_voxel_size_m, cfg.model_samples_per_voxel, cfg.model_sample_seed)
              for m in meshes]
    table = table_points(cfg.table_half_extent_m, cfg.table_thickness_m, cfg.table_grid_m)
    source = np.concatenate([np.full(len(p), k, dtype=np.int64) for k, p in enumerate(models)]
                            + [np.full(len(table), -1, dtype=np.int64)])
    return ScenePoints(
        points=np.concatenate([*models, table]), source=source, n_model=sum(len(p) for p in models),
        lo=np.stack([p.min(axis=0) for p in models]), hi=np.stack([p.max(axis=0) for p in models]),
    )


def assign_nearest(translation: np.ndarray, scene: ScenePoints) -> np.ndarray:
    """(N,) int64 position (in the objects list) of the object owning each grasp: the one whose model
    point is nearest the grasp translation (graspnetAPI ``eval_grasp``; no distance cap)."""
    from scipy.spatial import cKDTree

    t = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    _, nearest = cKDTree(scene.points[: scene.n_model]).query(t)
    return scene.source[nearest]


def owner_contacts(
    tip_centers: np.ndarray,
    closing: np.ndarray,
    width: np.ndarray,
    owner: np.ndarray,
    index: MeshIndex,
    normal_offset: float = 0.0,
) -> JawContacts:
    """Close both jaws of N grasps on each grasp's owner mesh only (module steps 3 and 4).

    Args:
        tip_centers: (N, 3) Dex-Net grasp centres (translation + depth · approach), m.
        closing: (N, 3) closing axes (normalised here).
        width: (N,) opening, m (clipped by the caller).
        owner: (N,) position of each grasp's owner in ``index.meshes``.
        index: the scene's meshes.
        normal_offset: distance-field query offset behind the contact along the travel, m.

    Returns:
        JawContacts; ``object_id`` is the owner's id where a jaw found a contact.
    """
    import open3d as o3d

    c = np.asarray(tip_centers, dtype=np.float64).reshape(-1, 3)
    n = len(c)
    a = np.asarray(closing, dtype=np.float64).reshape(-1, 3)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    half = 0.5 * np.asarray(width, dtype=np.float64).reshape(-1)
    owner = np.asarray(owner, dtype=np.int64).reshape(-1)
    found = np.zeros((n, 2), dtype=bool)
    point = np.full((n, 2, 3), np.nan)
    normal = np.full((n, 2, 3), np.nan)
    oid = np.full((n, 2), -1, dtype=np.int64)
    for k in np.unique(owner):
        rows = np.flatnonzero(owner == k)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(index.world_vertices[k].astype(np.float32)),
                            o3d.core.Tensor(index.meshes[k].faces.astype(np.uint32)))
        for jaw, sign in ((0, 1.0), (1, -1.0)):
            d = sign * a[rows]
            o = c[rows] - half[rows, None] * d
            ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], axis=1).astype(np.float32)))
            t = ans["t_hit"].numpy().astype(np.float64)
            ok = np.isfinite(t) & (t <= half[rows]) & (half[rows] > 0)
            p = o + np.where(ok, t, 0.0)[:, None] * d
            nrm = ans["primitive_normals"].numpy().astype(np.float64)
            if normal_offset > 0 and ok.any():
                q = p - normal_offset * d
                cl = scene.compute_closest_points(o3d.core.Tensor(q.astype(np.float32)))
                gap = q - cl["points"].numpy().astype(np.float64)
                dist = np.linalg.norm(gap, axis=1)
                off_surface = dist > 1e-3 * normal_offset
                nrm = np.where(off_surface[:, None], gap / np.maximum(dist, 1e-300)[:, None],
                               cl["primitive_normals"].numpy().astype(np.float64))
            nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
            nrm = np.where((np.einsum("ij,ij->i", nrm, d) > 0)[:, None], -nrm, nrm)  # against the travel
            found[rows, jaw] = ok
            point[rows[ok], jaw] = p[ok]
            normal[rows[ok], jaw] = nrm[ok]
            oid[rows[ok], jaw] = index.object_ids[k]
    return JawContacts(found=found, point=point, normal=normal, object_id=oid)


def point_collision(
    rotation: np.ndarray,
    translation: np.ndarray,
    width: np.ndarray,
    depth: np.ndarray,
    owner: np.ndarray,
    scene: ScenePoints,
    cfg: EvaluateConfig,
) -> PointCollision:
    """graspnetAPI's point collision and empty test of N grasps (module step 6).

    Args:
        rotation: (N, 3, 3), translation: (N, 3), width: (N,) clipped, depth: (N,): scene frame, m.
        owner: (N,) position of each grasp's owner (its workspace crop).
        scene: the point scene.
        cfg: ``finger_width_m``, ``gripper_height_m``, ``depth_base_m``, ``workspace_margin_m``,
            ``empty_threshold_points``.
    """
    from scipy.spatial import cKDTree

    R = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(width, dtype=np.float64).reshape(-1)
    d = np.asarray(depth, dtype=np.float64).reshape(-1)
    owner = np.asarray(owner, dtype=np.int64).reshape(-1)
    n = len(t)
    fw, db, h = cfg.finger_width_m, cfg.depth_base_m, cfg.gripper_height_m
    collision = np.zeros(n, dtype=bool)
    with_table = np.zeros(n, dtype=bool)
    with_object = np.zeros(n, dtype=bool)
    n_inner = np.zeros(n, dtype=np.int64)
    if n == 0:
        return PointCollision(collision, with_table, with_object, n_inner, n_inner < cfg.empty_threshold_points)
    tree = cKDTree(scene.points)
    # Every region lies in |x| < max(db + fw, |d|), |y| < w/2 + fw, |z| < h/2: a ball around t holds it.
    radius = np.sqrt(np.maximum(db + fw, np.abs(d)) ** 2 + (w / 2 + fw) ** 2 + (h / 2) ** 2) * (1 + 1e-9) + 1e-9
    lo = scene.lo - cfg.workspace_margin_m
    hi = scene.hi + cfg.workspace_margin_m
    for start in range(0, n, _BATCH):
        rows = np.arange(start, min(start + _BATCH, n))
        cand = tree.query_ball_point(t[rows], radius[rows], return_sorted=False)
        lengths = np.fromiter((len(x) for x in cand), dtype=np.int64, count=len(rows))
        if lengths.sum() == 0:
            continue
        flat = np.concatenate([np.asarray(x, dtype=np.int64) for x in cand])
        g = np.repeat(rows, lengths)
        p = scene.points[flat]
        keep = np.all((p > lo[owner[g]]) & (p < hi[owner[g]]), axis=1)  # the owner's workspace
        flat, g, p = flat[keep], g[keep], p[keep]
        q = np.einsum("mi,mij->mj", p - t[g], R[g])  # gripper coordinates Rᵀ(p − t)
        x, y, z = q[:, 0], q[:, 1], q[:, 2]
        hw, dg = w[g] / 2, d[g]
        slab = (z > -h / 2) & (z < h / 2)
        along = (x > -db) & (x < dg)
        left = slab & along & (y > -(hw + fw)) & (y < -hw)
        right = slab & along & (y < hw + fw) & (y > hw)
        bottom = slab & (y > -(hw + fw)) & (y < hw + fw) & (x > -(db + fw)) & (x < -db)
        inner = slab & along & (y >= -hw) & (y <= hw)
        hit = left | right | bottom
        table = scene.source[flat] < 0
        with_table |= np.bincount(g[hit & table], minlength=n).astype(bool)
        with_object |= np.bincount(g[hit & ~table], minlength=n).astype(bool)
        n_inner += np.bincount(g[inner], minlength=n)
    collision = with_table | with_object
    return PointCollision(collision, with_table, with_object, n_inner, n_inner < cfg.empty_threshold_points)


def evaluate_poses(g: GraspSet, width: np.ndarray, index: MeshIndex, cfg: EvaluateConfig) -> dict[str, object]:
    """graspnetAPI-mode columns of the evaluation table (all but ``set``), one row per grasp of ``g``.

    ``evaluate_grasps`` calls this with the distinct gripper poses and expands the rows to the
    input order.

    Args:
        g: grasps (scene frame). width: (N,) their widths clipped to [0, max_width_m].
        index: the scene's meshes.
        cfg: ``graspnetapi_friction_coefficients`` and the point-scene / gripper settings.

    Returns:
        column name -> (N,) array, the names of ``TABLE_COLUMNS`` except ``set``.
    """
    scene = scene_points(index.meshes, cfg)
    owner = assign_nearest(g.translation, scene)
    contacts = owner_contacts(g.tip_centers, g.closing, width, owner, index, cfg.sdf_normal_offset_m)
    fc = force_closure(contacts.point[:, 0], contacts.normal[:, 0], contacts.point[:, 1], contacts.normal[:, 1],
                       cfg.graspnetapi_friction_coefficients, valid=contacts.both_found)
    # get_grasp_score: −1 unless force-closed at the largest μ; then the smallest μ that works.
    score = np.where(fc.fc_at[:, -1], fc.min_mu, -1.0)
    pc = point_collision(g.rotation, g.translation, width, g.depth, owner, scene, cfg)
    score = np.where(pc.collision | pc.empty, -1.0, score)
    good = score > 0
    data: dict[str, object] = {
        "owner_object_id": index.object_ids[owner],
        "min_mu": np.where(good, score, np.nan),
        "fc": good,
        "collision": pd.array(pc.collision, dtype="boolean"),
        "fc_collision_free": pd.array(good, dtype="boolean"),
        "contacts_found": contacts.both_found,
        "contacts_same_object": contacts.same_object,
    }
    data.update(contact_columns(contacts, fc.angles))
    data["collision_table"] = pd.array(pc.with_table, dtype="boolean")
    data["collision_object"] = pd.array(pc.with_object, dtype="boolean")
    data["empty_grasp"] = pd.array(pc.empty, dtype="boolean")
    return data


def empty_grasps(grasps: GraspSet, objects: Sequence[SceneMesh], cfg: EvaluateConfig) -> np.ndarray:
    """(N,) bool: graspnetAPI's "empty" flag of every grasp (fewer than ``empty_threshold_points``
    scene points between the fingers), recomputed as the graspnetapi mode computes it.

    The evaluation table has no column for it (its schema is the same in both modes): an empty
    grasp shows there as ``fc`` False, ``min_mu`` NaN and, unless it also collides, ``collision``
    False (docs/evaluate.md §3.3).
    """
    if len(grasps) == 0:
        return np.zeros(0, dtype=bool)
    index = MeshIndex(objects)
    width = np.clip(grasps.width, 0.0, cfg.max_width_m)
    scene = scene_points(index.meshes, cfg)
    owner = assign_nearest(grasps.translation, scene)
    return point_collision(grasps.rotation, grasps.translation, width, grasps.depth, owner, scene, cfg).empty
