"""Ray-cast RGB-D and label rendering of textured meshes on a table (open3d's RaycastingScene).

One open3d scene of the objects (in the table frame) is built once and every view's rays are cast
through it in large batches, so 256 views cost one pass over ~15 M rays at 320×180. The table top
is the square |x|, |y| <= 0.5 m of the plane z = 0, intersected analytically (exact depth, and
no ray slips through a tessellation vertex).

Image model (docs/architecture.md, Frames and conventions; docs/dataset.md, Pixels and back-projection):

* Pinhole camera, OpenCV axes (x right, y down, z forward). The ray of pixel (u, v) (column, row)
  passes through camera-frame direction ((u − cx)/fx, (v − cy)/fy, 1): integer pixel indices,
  no +0.5, so that :func:`nvsgrasp.geometry.backproject` of the depth lands exactly on the surface.
* Depth = z in the camera frame, metres; 0 where the ray hits nothing.
* Colour = albedo × (ambient + (1 − ambient) · max(0, n · l)): Lambertian with one directional
  light fixed in the table frame, so that the same surface point has the same colour in every view
  (what a photometric fit assumes). Object albedo is the mesh's vertex colours interpolated with
  the hit's barycentric coordinates; the table's comes from :func:`nvsgrasp.data.shapes.table_albedo`.
  No shadows, no specular highlights.
* Label = the value given per object (default index + 1); the table and empty pixels are 0.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numpy as np
import open3d as o3d
import trimesh

from nvsgrasp.data.shapes import table_albedo as _default_table_albedo

__all__ = [
    "AMBIENT",
    "LIGHT_DIR_TABLE",
    "TABLE_HALF_EXTENT_M",
    "PreparedScene",
    "RenderResult",
    "pixel_rays_cam",
    "prepare_scene",
    "render_scene_views",
    "render_views",
]

#: Direction towards the light in the table frame (unit): from above, a little to the side, so
#: that vertical faces get different shades.
LIGHT_DIR_TABLE = np.array([0.35, 0.25, 0.9]) / np.linalg.norm([0.35, 0.25, 0.9])
#: Ambient share of the shading in [0, 1]: faces turned away from the light keep this much albedo.
AMBIENT = 0.35
#: Half side of the square table top, metres (GraspNet's eval builds a 1 m × 1 m table: docs/dataset.md).
TABLE_HALF_EXTENT_M = 0.5
#: Texel spacing of the table texture, metres (sampled once per process, then looked up).
TABLE_TEXEL_M = 0.001
#: Rays per cast call: bounds the temporary memory (~60 B per ray) to a few hundred MB.
MAX_RAYS_PER_CAST = 1 << 22


@dataclass(frozen=True, eq=False)
class RenderResult:
    """Images of V views of one scene.

    Attributes:
        rgb: (V, H, W, 3) uint8 colour.
        depth: (V, H, W) float32 camera-frame z, metres; 0 where nothing was hit.
        label: (V, H, W) int32 label value of the object hit; 0 for the table and for no hit.
        incidence_cos: (V, H, W) float32 |cos| of the angle between the ray and the surface
            normal (1 = head-on, 0 = grazing; 0 where nothing was hit). Used by the depth-noise model
            (:func:`nvsgrasp.data.depth_noise.add_depth_noise`).
    """

    rgb: np.ndarray
    depth: np.ndarray
    label: np.ndarray
    incidence_cos: np.ndarray


def pixel_rays_cam(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Camera-frame ray directions (H, W, 3) float64 with z = 1, one per pixel (u = column, v = row)."""
    K = np.asarray(K, dtype=np.float64)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


def _check_scene_inputs(meshes, poses, labels) -> tuple[np.ndarray, np.ndarray]:
    if len(meshes) != len(poses):
        raise ValueError(f"poses_T_table_obj: {len(poses)} poses for {len(meshes)} meshes")
    P = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4) if len(poses) else np.zeros((0, 4, 4))
    if not np.all(np.isfinite(P)):
        raise ValueError("poses_T_table_obj: contains non-finite values")
    lab = np.arange(1, len(meshes) + 1) if labels is None else np.asarray(labels, dtype=np.int64)
    if lab.shape != (len(meshes),):
        raise ValueError(f"labels: expected {len(meshes)} values, got shape {lab.shape}")
    return P, lab


def _check_view_inputs(K, width, height, T_table_cam) -> tuple[np.ndarray, np.ndarray]:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K: expected (3, 3) intrinsics with positive focal lengths, got {K.tolist()}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width, height: must be positive, got {width}x{height}")
    T = np.asarray(T_table_cam, dtype=np.float64)
    if T.ndim == 2:
        T = T[None]
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_table_cam: expected finite (V, 4, 4) camera poses, got shape {T.shape}")
    return K, T


@dataclass(frozen=True, eq=False)
class PreparedScene:
    """Objects placed in the table frame with their ray-casting structure built, ready for many views.

    Make with :func:`prepare_scene`; render with :func:`render_views`. Holds state only (the
    open3d BVH and flat triangle tables), so that rendering in batches builds the BVH once.
    """

    scene: o3d.t.geometry.RaycastingScene
    offsets: np.ndarray  # (N + 1,) int64 first global face index per geometry id
    faces: np.ndarray  # (F, 3) int64 global vertex indices
    albedo: np.ndarray  # (Nv, 3) float32 per vertex, [0, 1]
    face_label: np.ndarray  # (F,) int32
    face_normal: np.ndarray  # (F, 3) float32 unit, table frame
    table_half_extent_m: float | None
    table_texture: np.ndarray | None  # (n + 1, n + 1, 3) float32


def prepare_scene(
    meshes: Sequence[trimesh.Trimesh],
    poses_T_table_obj: np.ndarray,
    *,
    labels: Sequence[int] | None = None,
    table_half_extent_m: float | None = TABLE_HALF_EXTENT_M,
    table_albedo: Callable[[np.ndarray], np.ndarray] = _default_table_albedo,
) -> PreparedScene:
    """Place meshes in the table frame and build the ray-casting structure (arguments as :func:`render_scene_views`)."""
    P, lab = _check_scene_inputs(meshes, poses_T_table_obj, labels)
    scene = o3d.t.geometry.RaycastingScene()
    offsets, n_verts = [0], 0
    F_all, C_all, L_all, V_all = [], [], [], []
    for m, T_obj, lv in zip(meshes, P, lab):
        v = np.asarray(m.vertices, dtype=np.float64) @ T_obj[:3, :3].T + T_obj[:3, 3]
        f = np.asarray(m.faces, dtype=np.int64)
        scene.add_triangles(v.astype(np.float32), f.astype(np.uint32))
        offsets.append(offsets[-1] + len(f))
        V_all.append(v)
        F_all.append(f + n_verts)
        C_all.append(_vertex_albedo(m))
        L_all.append(np.full(len(f), lv, dtype=np.int32))
        n_verts += len(v)
    if len(meshes):
        Va, Fa = np.concatenate(V_all), np.concatenate(F_all)
        fn = np.cross(Va[Fa[:, 1]] - Va[Fa[:, 0]], Va[Fa[:, 2]] - Va[Fa[:, 0]])
        Na = (fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)).astype(np.float32)
        Ca, La = np.concatenate(C_all), np.concatenate(L_all)
    else:
        Fa, Na = np.zeros((0, 3), np.int64), np.zeros((0, 3), np.float32)
        Ca, La = np.zeros((0, 3), np.float32), np.zeros(0, np.int32)
    ext = None if table_half_extent_m is None else float(table_half_extent_m)
    tex = None if ext is None else _table_texture(ext, table_albedo)
    return PreparedScene(scene, np.array(offsets, dtype=np.int64), Fa, Ca, La, Na, ext, tex)


def render_scene_views(
    meshes: Sequence[trimesh.Trimesh],
    poses_T_table_obj: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    T_table_cam: np.ndarray,
    *,
    labels: Sequence[int] | None = None,
    table_half_extent_m: float | None = TABLE_HALF_EXTENT_M,
    table_albedo: Callable[[np.ndarray], np.ndarray] = _default_table_albedo,
    light_dir_table: np.ndarray = LIGHT_DIR_TABLE,
    ambient: float = AMBIENT,
) -> RenderResult:
    """Render colour, depth and labels of textured meshes on a table from V cameras.

    Equivalent to ``render_views(prepare_scene(meshes, poses_T_table_obj, ...), K, width, height,
    T_table_cam, ...)``; use those two when rendering the same objects in several batches.

    Args:
        meshes: object meshes in their object frames, metres; vertex colours (``ColorVisuals``)
            give the albedo, meshes without them render mid-grey.
        poses_T_table_obj: (N, 4, 4) T_table←obj, one per mesh.
        K: (3, 3) intrinsics for an image of ``width`` × ``height`` px.
        width, height: image size, px.
        T_table_cam: (V, 4, 4) (or (4, 4)) camera poses T_table←cam, OpenCV axes.
        labels: label value per mesh (default 1..N); 0 is the table / nothing.
        table_half_extent_m: the table is the square |x|, |y| <= this at z = 0 of the table frame;
            None renders no table.
        table_albedo: maps table points (M, 2) (x, y) metres to albedo (M, 3) in [0, 1].
        light_dir_table: (3,) direction towards the light, table frame.
        ambient: ambient share of the shading in [0, 1].

    Returns:
        RenderResult with (V, H, W[, 3]) arrays.

    Example:
        >>> from nvsgrasp.geometry import look_at
        >>> box = trimesh.creation.box((0.1, 0.1, 0.1)); T = np.eye(4); T[2, 3] = 0.05
        >>> K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
        >>> r = render_scene_views([box], T[None], K, 64, 48, look_at([0.4, 0, 0.4], [0, 0, 0]))
        >>> r.depth.shape, int(r.label.max())
        ((1, 48, 64), 1)
    """
    _check_view_inputs(K, width, height, T_table_cam)  # fail before the BVH is built
    prep = prepare_scene(meshes, poses_T_table_obj, labels=labels, table_half_extent_m=table_half_extent_m,
                         table_albedo=table_albedo)
    return render_views(prep, K, width, height, T_table_cam, light_dir_table=light_dir_table, ambient=ambient)


def render_views(
    prep: PreparedScene,
    K: np.ndarray,
    width: int,
    height: int,
    T_table_cam: np.ndarray,
    *,
    light_dir_table: np.ndarray = LIGHT_DIR_TABLE,
    ambient: float = AMBIENT,
) -> RenderResult:
    """Render a :class:`PreparedScene` from V cameras (arguments as :func:`render_scene_views`)."""
    K, T = _check_view_inputs(K, width, height, T_table_cam)
    width, height = int(width), int(height)
    light = np.asarray(light_dir_table, dtype=np.float64)
    light = (light / np.linalg.norm(light)).astype(np.float32)
    d_cam = pixel_rays_cam(K, width, height).reshape(-1, 3)  # (HW, 3), z = 1
    inv_len = (1.0 / np.linalg.norm(d_cam, axis=1)).astype(np.float32)  # rotation keeps ray lengths
    rays = _Rays(d_cam.astype(np.float32), inv_len, light, np.float32(ambient))
    HW, V = len(d_cam), len(T)
    out = _Images(np.zeros((V * HW, 3), dtype=np.uint8), np.zeros(V * HW, dtype=np.float32),
                  np.zeros(V * HW, dtype=np.int32), np.zeros(V * HW, dtype=np.float32))
    per_cast = max(1, MAX_RAYS_PER_CAST // HW)
    for v0 in range(0, V, per_cast):
        _render_batch(prep, T[v0 : v0 + per_cast], rays, out, v0 * HW)
    shape = (V, height, width)
    return RenderResult(out.rgb.reshape(*shape, 3), out.depth.reshape(shape), out.label.reshape(shape),
                        out.inc.reshape(shape))


class _Rays(NamedTuple):
    """What every batch of :func:`render_views` shares: the camera-frame rays and the light."""

    d_cam: np.ndarray  # (HW, 3) float32 pixel rays, camera-frame z = 1
    inv_len: np.ndarray  # (HW,) float32 1 / |ray|
    light: np.ndarray  # (3,) float32 unit direction towards the light, table frame
    ambient: np.float32


class _Images(NamedTuple):
    """:func:`render_views`' flat output buffers (V HW pixels), written batch by batch."""

    rgb: np.ndarray
    depth: np.ndarray
    label: np.ndarray
    inc: np.ndarray


def _render_batch(prep: PreparedScene, Tc: np.ndarray, rays: _Rays, out: _Images, base: int) -> None:
    """Cast and shade the pixels of the cameras ``Tc`` (n, 4, 4) into ``out`` from pixel ``base`` on."""
    HW = len(rays.d_cam)
    n = len(Tc)
    r = np.empty((n, HW, 6), dtype=np.float32)
    r[..., :3] = Tc[:, None, :3, 3]
    r[..., 3:] = np.matmul(rays.d_cam[None], np.transpose(Tc[:, :3, :3], (0, 2, 1)).astype(np.float32))
    r = r.reshape(-1, 6)
    dirs = r[:, 3:]  # (n HW, 3) table frame
    hit = None
    if len(prep.faces) > 0:
        hit = prep.scene.cast_rays(o3d.core.Tensor(r))
        t_obj = hit["t_hit"].numpy().reshape(-1)  # inf where nothing is hit
    else:
        t_obj = np.full(n * HW, np.inf, dtype=np.float32)
    if prep.table_texture is not None:
        on_tab = _shade_table(prep, Tc, dirs, t_obj, rays, out, base)
        sel = np.flatnonzero(np.isfinite(t_obj) & ~on_tab)
    else:
        sel = np.flatnonzero(np.isfinite(t_obj))
    if len(sel):
        _shade_objects(prep, hit, sel, dirs, t_obj, rays, out, base)


def _shade_table(prep: PreparedScene, Tc: np.ndarray, dirs: np.ndarray, t_obj: np.ndarray, rays: _Rays,
                 out: _Images, base: int) -> np.ndarray:
    """Shade the rays that reach the textured table before any object; returns their mask (n HW,)."""
    HW, ext, amb = len(rays.d_cam), prep.table_half_extent_m, rays.ambient
    # The table plane z = 0, intersected analytically: t = -o_z / d_z for rays going down.
    oz = np.repeat(Tc[:, 2, 3].astype(np.float32), HW)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_tab = -oz / dirs[:, 2]
    on_tab = (dirs[:, 2] < 0) & (t_tab < t_obj)
    sel = np.flatnonzero(on_tab)
    view = sel // HW
    xy = Tc[view, :2, 3] + t_tab[sel, None].astype(np.float64) * dirs[sel, :2]
    inside = (np.abs(xy) <= ext).all(axis=1)
    sel, xy = sel[inside], xy[inside]
    on_tab[:] = False
    on_tab[sel] = True
    shade = amb + (1 - amb) * max(float(rays.light[2]), 0.0)
    px = base + sel
    out.rgb[px] = _to_u8(_sample(prep.table_texture, xy, ext) * shade)
    out.depth[px] = t_tab[sel]
    out.inc[px] = dirs[sel, 2] * -rays.inv_len[sel % HW]  # the table's normal is +z
    return on_tab


def _shade_objects(prep: PreparedScene, hit: dict, sel: np.ndarray, dirs: np.ndarray, t_obj: np.ndarray,
                   rays: _Rays, out: _Images, base: int) -> None:
    """Shade the rays ``sel`` that hit an object first (open3d's ``cast_rays`` answer ``hit``)."""
    HW, amb = len(rays.d_cam), rays.ambient
    g = hit["geometry_ids"].numpy().reshape(-1)[sel].astype(np.int64)
    fidx = prep.offsets[g] + hit["primitive_ids"].numpy().reshape(-1)[sel].astype(np.int64)
    uv = hit["primitive_uvs"].numpy().reshape(-1, 2)[sel]
    # Barycentric interpolation: open3d's hit point is (1 - u - v) p0 + u p1 + v p2.
    tri = prep.faces[fidx]
    C = prep.albedo
    u_, v_ = uv[:, 0:1], uv[:, 1:2]
    albedo = C[tri[:, 0]] * (1.0 - u_ - v_) + C[tri[:, 1]] * u_ + C[tri[:, 2]] * v_
    nrm = prep.face_normal[fidx]
    cos_view = np.einsum("pc,pc->p", nrm, dirs[sel]) * rays.inv_len[sel % HW]
    # Face the camera (meshes that are open or wound inconsistently still shade sensibly).
    lit = (nrm @ rays.light) * np.where(cos_view > 0, np.float32(-1), np.float32(1))
    shade = amb + (1 - amb) * np.clip(lit, 0.0, None)
    px = base + sel
    out.rgb[px] = _to_u8(albedo * shade[:, None])
    # The ray direction has camera-frame z = 1, so the ray parameter is the depth z itself.
    out.depth[px] = t_obj[sel]
    out.label[px] = prep.face_label[fidx]
    out.inc[px] = np.abs(cos_view)


def _vertex_albedo(mesh: trimesh.Trimesh) -> np.ndarray:
    """(Nv, 3) float32 albedo in [0, 1] from vertex colours; mid-grey without them."""
    if mesh.visual.kind == "vertex":
        return np.asarray(mesh.visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
    return np.full((len(mesh.vertices), 3), 0.5, dtype=np.float32)


def _to_u8(rgb01: np.ndarray) -> np.ndarray:
    return np.round(np.clip(rgb01, 0.0, 1.0) * 255).astype(np.uint8)


@lru_cache(maxsize=8)
def _table_texture(half_extent_m: float, albedo: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """(n+1, n+1, 3) float32 table albedo sampled every TABLE_TEXEL_M over the table (row = y, column = x)."""
    n = max(1, int(np.ceil(2 * half_extent_m / TABLE_TEXEL_M)))
    g = np.linspace(-half_extent_m, half_extent_m, n + 1)
    x, y = np.meshgrid(g, g)
    c = np.asarray(albedo(np.c_[x.ravel(), y.ravel()]), dtype=np.float32)
    return c.reshape(n + 1, n + 1, 3)


def _sample(tex: np.ndarray, xy: np.ndarray, half_extent_m: float) -> np.ndarray:
    """Nearest-texel lookup (M, 3) float32 of a texture from :func:`_table_texture` at table points xy (M, 2).

    Nearest, not bilinear: one gather per pixel instead of four, and at 1 mm texels the table's
    finest pattern (5 mm noise) spans several texels.
    """
    n = tex.shape[0] - 1
    g = np.rint((np.asarray(xy) + half_extent_m) * (n / (2 * half_extent_m))).astype(np.int64)
    np.clip(g, 0, n, out=g)
    return tex.reshape(-1, 3)[g[:, 1] * (n + 1) + g[:, 0]]
