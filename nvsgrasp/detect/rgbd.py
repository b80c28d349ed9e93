"""One RGB-D frame of a real sensor as detector input: back-projection, the table plane, a picture.

Used by ``nvsgrasp detect --rgbd COLOR DEPTH`` (docs/detect.md, RGB-D frames); pure functions on
arrays (the command line reads the files).

* :func:`depth_metres` turns a depth image in sensor units (e.g. uint16 millimetres) into float32
  metres, 0 = no reading.
* :func:`backproject_rgbd` back-projects the pixels with depth > 0 (inside an optional mask) into
  an (N, 3) float32 camera-frame cloud, with each point's colour and pixel (u, v). Pinhole model
  in OpenCV's convention (x right, y down, z forward; x = (u − cx)·z/fx, y = (v − cy)·z/fy, integer
  pixel indices, no +0.5), as graspnetAPI's ``create_point_cloud_from_depth_image`` and
  :func:`nvsgrasp.geometry.backproject`.
* :func:`fit_table_plane` finds the table without a known camera pose: seeded RANSAC for the
  largest plane seen from the front, a least-squares refit on its inliers, and from it the
  camera-to-table pose :attr:`TablePlane.T_table_cam` (z = the plane normal towards the camera,
  origin on the plane). Its settings are the ``PLANE_*`` constants below.
* :func:`grasps_picture_png` draws the grippers of camera-frame grasps over the colour image,
  coloured by score (:func:`nvsgrasp.viz.score_colors`, projection: :func:`nvsgrasp.viz.project_grippers`).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from nvsgrasp.geometry import backproject, check_rgbd, invert, make_pose

__all__ = [
    "PICTURE_MAX_DRAWN",
    "PLANE_ITERATIONS",
    "PLANE_MIN_FACING_COS",
    "PLANE_MIN_INLIER_SHARE",
    "PLANE_MIN_POINTS",
    "PLANE_SAMPLE_POINTS",
    "PLANE_SEED",
    "PLANE_THRESHOLD_M",
    "RGBDCloud",
    "TablePlane",
    "backproject_rgbd",
    "check_intrinsics",
    "depth_metres",
    "fit_table_plane",
    "grasps_picture_png",
    "intrinsics_matrix",
    "table_pose",
]

#: RANSAC inlier threshold, m: a point within 1 cm of a candidate plane counts for it. A RealSense
#: D435's depth noise on a table 0.4–0.6 m away is a few mm (the real GraspNet frame's table
#: residual is 3.0 mm), so 1 cm keeps the table and leaves out objects more than 1 cm tall.
PLANE_THRESHOLD_M = 0.01
#: RANSAC hypotheses (random point triples), all of them scored (no early stop, so the result
#: depends only on the seed). A plane holding the minimum share p = 20 % of the points is drawn
#: with probability p³ = 0.8 % per triple, so 1000 triples miss it with probability 0.992¹⁰⁰⁰ ≈ 3e-4.
PLANE_ITERATIONS = 1000
#: Hypotheses are scored on a seeded random subsample of at most this many points (the inlier
#: share of a plane is then known to about ±0.4 %); the chosen plane's inliers, its refit and the
#: reported figures use the whole cloud.
PLANE_SAMPLE_POINTS = 20_000
#: The largest plane must hold at least this share of the points to be taken for the table.
PLANE_MIN_INLIER_SHARE = 0.20
#: Fewer points than this: no plane is fitted.
PLANE_MIN_POINTS = 100
#: The plane must be seen from the front: the cosine between its normal (towards the camera) and
#: the direction from its inliers' centroid to the camera is at least cos 80° (a plane seen
#: within 10° of edge-on is refused; a candidate seen so is skipped by the search).
PLANE_MIN_FACING_COS = float(np.cos(np.radians(80.0)))
#: Seed of the RANSAC draws (``numpy.random.default_rng``).
PLANE_SEED = 0


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The (3, 3) pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], checked (:func:`check_intrinsics`)."""
    return check_intrinsics(np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64))


def check_intrinsics(K: np.ndarray) -> np.ndarray:
    """A (3, 3) pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, as float64.

    Raises:
        ValueError: wrong shape, non-finite values, a skew or last row other than the pinhole's, or
            a focal length <= 0.
    """
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise ValueError(f"expected a 3x3 intrinsics matrix, got shape {K.shape}")
    if not (np.issubdtype(K.dtype, np.integer) or np.issubdtype(K.dtype, np.floating)):
        raise ValueError(f"expected numbers, got dtype {K.dtype}")
    K = K.astype(np.float64)
    if not np.all(np.isfinite(K)):
        raise ValueError("intrinsics contain non-finite values")
    if K[0, 1] != 0 or K[1, 0] != 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValueError(f"expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    return K


def depth_metres(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) float32 metres from a depth image in sensor units: ``depth / depth_scale``, 0 = no reading.

    Args:
        depth: (H, W) non-negative integers (e.g. a 16-bit PNG's millimetres).
        depth_scale: depth units per metre (1000 for millimetres; GraspNet's meta.mat ``factor_depth``).
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth: expected a single-channel (H, W) image, got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.integer):
        raise ValueError(f"depth: expected integer depth units, got dtype {d.dtype}")
    if d.size and d.min() < 0:
        raise ValueError(f"depth: negative values (min {d.min()})")
    scale = float(depth_scale)
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"depth scale: expected a positive number of depth units per metre, got {depth_scale}")
    return (d.astype(np.float64) / scale).astype(np.float32)


@dataclass(frozen=True)
class RGBDCloud:
    """The back-projected pixels of one RGB-D frame.

    Attributes:
        points: (N, 3) float32, camera frame (OpenCV: x right, y down, z forward), metres.
        colors: (N, 3) uint8 colour of each point's pixel.
        uv: (N, 2) int64 pixel of each point, (u, v) = (column, row), row-major order.
        width, height: the image size, px.
    """

    points: np.ndarray
    colors: np.ndarray
    uv: np.ndarray
    width: int
    height: int

    def __len__(self) -> int:
        return len(self.points)


def backproject_rgbd(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> RGBDCloud:
    """The pixels with depth > 0 (and, with ``mask``, mask True) as a camera-frame cloud.

    x = (u − cx)·z/fx, y = (v − cy)·z/fy, z = depth, with u the column and v the row index.

    Args:
        rgb: (H, W, 3) uint8 colour image. depth_m: (H, W) float depth, metres, 0 = none.
        K: (3, 3) intrinsics (:func:`check_intrinsics`). mask: optional (H, W), non-zero = keep.
    """
    rgb, depth_m = check_rgbd(rgb, depth_m)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != depth_m.shape:
            raise ValueError(f"mask: shape {mask.shape} does not match the depth image's {depth_m.shape}")
        mask = mask != 0
    K = check_intrinsics(K)
    points, idx = backproject(depth_m, K, mask)
    h, w = depth_m.shape
    v, u = np.divmod(idx, w)
    return RGBDCloud(points=points, colors=rgb.reshape(-1, 3)[idx].astype(np.uint8),
                     uv=np.stack([u, v], axis=1).astype(np.int64), width=int(w), height=int(h))


@dataclass(frozen=True)
class TablePlane:
    """The table plane n·p + d = 0 found in a camera-frame cloud (:func:`fit_table_plane`).

    Attributes:
        normal: (3,) unit normal, camera frame, pointing towards the camera (d > 0).
        offset: d, the camera's distance to the plane, m.
        origin: (3,) a point on the plane: the centroid of the refit's inliers (on the
            least-squares plane by construction), camera frame, m.
        inliers: (N,) bool, points within the threshold of the refit plane.
        residual_m: root-mean-square distance of the inliers to the refit plane, m.
        facing_cos: cosine between the normal and the direction from ``origin`` to the camera.
        n_points: N, the cloud's size.
    """

    normal: np.ndarray
    offset: float
    origin: np.ndarray
    inliers: np.ndarray
    residual_m: float
    facing_cos: float
    n_points: int

    @property
    def inlier_share(self) -> float:
        return float(self.inliers.sum()) / max(self.n_points, 1)

    @property
    def T_table_cam(self) -> np.ndarray:
        """(4, 4) camera-to-table pose: :func:`table_pose` of this plane."""
        return table_pose(self.normal, self.origin)


def table_pose(normal: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """T_table←cam (4, 4) of a table frame with z = ``normal`` and its origin at ``origin`` (camera frame).

    The table frame's x axis is the camera's x axis (image right) projected onto the plane (the
    camera's y axis if x is nearly along the normal), y = z × x: for a camera looking down at a
    table, x points right in the image, y away from the camera, z up.
    """
    z = np.asarray(normal, np.float64).reshape(3)
    z = z / np.linalg.norm(z)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([0.0, 1.0, 0.0]) - z[1] * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return invert(make_pose(np.stack([x, y, z], axis=1), np.asarray(origin, np.float64).reshape(3)))


def _plane_through(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane (normal towards the origin's side, d) through ``points`` (P >= 3, 3)."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2]
    d = -float(n @ c)
    return (n, d) if d >= 0 else (-n, -d)


def _candidate_planes(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The planes through point triples (I, 3, 3): unit normals turned towards the camera (the origin on
    the positive side), offsets d (n·x + d = 0, d ≥ 0), and which are usable: not degenerate and seen
    no closer to edge-on than :data:`PLANE_MIN_FACING_COS`."""
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    ok = length > 1e-12
    normal[ok] /= length[ok, None]
    d = -np.einsum("ij,ij->i", normal, tri[:, 0])
    flip = d < 0
    normal[flip] *= -1
    d[flip] *= -1
    with np.errstate(invalid="ignore", divide="ignore"):
        facing = d / np.linalg.norm(tri.mean(axis=1), axis=1)  # n·(camera − c)/|camera − c| for c on the plane
    return normal, d, ok & np.isfinite(facing) & (facing >= PLANE_MIN_FACING_COS)


def fit_table_plane(
    points: np.ndarray,
    threshold_m: float = PLANE_THRESHOLD_M,
    iterations: int = PLANE_ITERATIONS,
    min_inlier_share: float = PLANE_MIN_INLIER_SHARE,
    seed: int = PLANE_SEED,
) -> TablePlane:
    """The table: the largest plane of a camera-frame cloud that the camera sees from the front.

    Steps: (1) ``iterations`` random point triples (``numpy.random.default_rng(seed)``) from a
    subsample of at most :data:`PLANE_SAMPLE_POINTS` points, each giving a plane with its normal
    turned towards the camera (the camera centre, the origin, on its positive side); a triple that
    is degenerate or whose plane is seen within 10° of edge-on (:data:`PLANE_MIN_FACING_COS`) is
    skipped; each plane counts the subsample's points within ``threshold_m``. (2) The plane with
    the most takes its inliers in the whole cloud; a least-squares fit (SVD) on them gives the
    final plane, whose inliers (within ``threshold_m``) give the share and the residual.

    Args: points: (N, 3) camera-frame cloud, m (OpenCV camera at the origin).

    Raises:
        ValueError: "no table plane: ..." with fewer than :data:`PLANE_MIN_POINTS` points, no
            candidate seen from the front, a best plane holding less than ``min_inlier_share`` of
            the points, or a refit plane seen edge-on.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points: expected an (N, 3) array, got shape {p.shape}")
    n = len(p := p[np.all(np.isfinite(p), axis=1)])
    if n < PLANE_MIN_POINTS:
        raise ValueError(f"no table plane: {n:,} point(s), fewer than the {PLANE_MIN_POINTS} a plane fit needs")
    rng = np.random.default_rng(seed)
    sample = p if n <= PLANE_SAMPLE_POINTS else p[rng.choice(n, size=PLANE_SAMPLE_POINTS, replace=False)]
    normal, d, ok = _candidate_planes(sample[rng.integers(0, len(sample), size=(int(iterations), 3))])
    if not ok.any():
        raise ValueError(f"no table plane: none of {int(iterations)} candidate planes of the {n:,} points "
                         "is seen from the front")
    counts = np.full(len(normal), -1, dtype=np.int64)
    cand = np.flatnonzero(ok)
    for i in range(0, len(cand), 64):
        c = cand[i:i + 64]
        counts[c] = (np.abs(sample @ normal[c].T + d[c]) < threshold_m).sum(axis=0)
    best = int(np.argmax(counts))
    first = np.abs(p @ normal[best] + d[best]) < threshold_m
    if first.sum() < 3:
        raise ValueError(f"no table plane: the best candidate holds {int(first.sum())} of the {n:,} points")
    nrm, off = _plane_through(p[first])
    dist = p @ nrm + off
    inliers = np.abs(dist) < threshold_m
    origin = p[first].mean(axis=0)
    share = float(inliers.sum()) / n
    facing_cos = off / float(np.linalg.norm(origin)) if np.linalg.norm(origin) > 0 else 0.0
    if share < min_inlier_share:
        raise ValueError(f"no table plane: the largest plane seen from the front holds {100 * share:.1f} % of the "
                         f"{n:,} points, less than the {100 * min_inlier_share:.0f} % a table needs")
    if facing_cos < PLANE_MIN_FACING_COS:
        raise ValueError(f"no table plane: the largest plane is seen edge-on ({np.degrees(np.arccos(facing_cos)):.0f}° "
                         "between its normal and the view ray)")
    residual = float(np.sqrt(np.mean(dist[inliers] ** 2)))
    return TablePlane(normal=nrm, offset=off, origin=origin, inliers=inliers, residual_m=residual,
                      facing_cos=float(facing_cos), n_points=n)


#: Grasps drawn by :func:`grasps_picture_png` (the best-scored; more hide each other).
PICTURE_MAX_DRAWN = 60


def grasps_picture_png(rgb: np.ndarray, K: np.ndarray, grasps, title: str = "",
                       max_drawn: int = PICTURE_MAX_DRAWN) -> bytes:
    """PNG bytes: the grippers of the ``max_drawn`` best camera-frame ``grasps`` over the colour image.

    The image is lightened; each gripper (nvsgrasp.gripper's drawing gripper, projected with
    :func:`nvsgrasp.viz.project_grippers`, back faces culled, far to near) is coloured by its score
    on :data:`nvsgrasp.viz.SCORE_CMAP` over the drawn grasps' score range, shaded by how squarely a
    face looks at the camera; a colour bar gives the scale.

    Args:
        rgb: (H, W, 3) uint8. K: (3, 3) intrinsics. grasps: GraspSet in the camera frame.
    """
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    from nvsgrasp.viz import SCORE_CMAP, project_grippers, score_colors

    rgb = np.asarray(rgb)
    h, w = rgb.shape[:2]
    order = np.argsort(-np.asarray(grasps.score, np.float64), kind="stable")[:max_drawn]
    top = grasps.subset(order)
    scores = np.asarray(top.score, np.float64)
    lo, hi = (float(scores.min()), float(scores.max())) if len(scores) else (0.0, 1.0)
    if hi <= lo:
        lo, hi = lo - 0.005, hi + 0.005
    proj = project_grippers(top, K, np.eye(4))
    fig_w = max(6.4, w / 100.0)
    fig = Figure(figsize=(fig_w + 1.0, fig_w * h / w + 0.6))
    ax = fig.add_axes((0.01, 0.02, fig_w / (fig_w + 1.0) - 0.01, 1 - 0.6 / fig.get_figheight() - 0.02))
    ax.imshow((0.55 * rgb.astype(np.float64) + 0.45 * 255).astype(np.uint8), interpolation="bilinear")
    if len(proj.uv):
        face = score_colors(scores, lo, hi).astype(np.float64)[proj.grasp] / 255.0
        face[:, :3] *= (0.45 + 0.55 * proj.shade)[:, None]
        ax.add_collection(PolyCollection(proj.uv, facecolors=face, edgecolors=face, linewidths=0.4,
                                         antialiased=True))
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    shown = len(np.unique(proj.grasp))
    head = f"{len(grasps)} grasps; the {len(top)} best-scored drawn" if len(grasps) > len(top) else f"{len(grasps)} grasps"
    if shown < len(top):
        head += f" ({len(top) - shown} not in view)"
    ax.set_title(f"{title}\n{head}" if title else head, fontsize=9)
    cax = fig.add_axes((fig_w / (fig_w + 1.0) + 0.01, 0.1, 0.15 / (fig_w + 1.0), 0.75))
    fig.colorbar(ScalarMappable(norm=Normalize(lo, hi), cmap=SCORE_CMAP), cax=cax, label="score")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    return buf.getvalue()
