"""Rigid transforms, pinhole projection and back-projection, rotation distances.

Conventions (docs/architecture.md, Frames and conventions):

* A pose ``T_a_b`` is a (4, 4) float64 matrix that maps points in frame ``b`` to frame ``a``
  (``p_a = T_a_b @ p_b``). ``T_scene_cam`` is a camera pose in the scene (table) frame.
* Cameras follow OpenCV: x right, y down, z forward. Pixel ``(u, v)`` = (column, row); the
  GraspNet back-projection uses integer pixel indices without a +0.5 offset (docs/dataset.md,
  Pixels and back-projection).
* Depth is float32 metres in memory, 0 means "no depth".
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "as_pose",
    "backproject",
    "crop_workspace",
    "invert",
    "is_rotation",
    "look_at",
    "make_pose",
    "matrix_to_quat_wxyz",
    "pairwise_rotation_angle",
    "project",
    "quat_wxyz_to_matrix",
    "rotation_angle",
    "transform_directions",
    "transform_points",
]


def as_pose(T: np.ndarray, name: str = "pose") -> np.ndarray:
    """Validate a (4, 4) rigid transform and return it as float64.

    Raises:
        ValueError: naming ``name`` if the shape is wrong, values are non-finite, the last row
            is not (0, 0, 0, 1) or the rotation block is not orthonormal with det +1.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains non-finite values")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if not is_rotation(T[:3, :3], atol=1e-3):
        raise ValueError(f"{name}: rotation block is not orthonormal with det +1")
    return T


def is_rotation(R: np.ndarray, atol: float = 1e-5) -> np.ndarray | bool:
    """True where ``R`` (..., 3, 3) is orthonormal with determinant +1 (within ``atol``)."""
    R = np.asarray(R, dtype=np.float64)
    eye = np.eye(3)
    ortho = np.abs(np.swapaxes(R, -1, -2) @ R - eye).max(axis=(-1, -2)) <= atol
    det = np.abs(np.linalg.det(R) - 1.0) <= atol
    out = ortho & det
    return bool(out) if out.ndim == 0 else out


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Build a (4, 4) pose from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) ``T`` (..., 4, 4), using R^T rather than a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T`` (4, 4) to ``points`` (N, 3); returns (N, 3) in the input dtype."""
    points = np.asarray(points)
    out = points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    return out.astype(points.dtype if np.issubdtype(points.dtype, np.floating) else np.float64)


def transform_directions(T: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Rotate direction vectors ``dirs`` (N, 3) by the rotation block of ``T`` (4, 4)."""
    dirs = np.asarray(dirs)
    out = dirs.astype(np.float64) @ T[:3, :3].T
    return out.astype(dirs.dtype if np.issubdtype(dirs.dtype, np.floating) else np.float64)


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (w, x, y, z) (scalar first, as GraspNet's XML); normalised first.

    Accepts (4,) or (N, 4); returns (3, 3) or (N, 3, 3).
    """
    q = np.asarray(q, dtype=np.float64)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("quaternion of zero norm")
    w, x, y, z = (q / norm).T
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=1,
    ).reshape(-1, 3, 3)
    return R[0] if single else R


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) with w >= 0 of a rotation matrix (3, 3) or (N, 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    single = R.ndim == 2
    R = R.reshape(-1, 3, 3)
    # Shepperd's method: pick the largest of the four diagonal combinations for stability.
    tr = np.trace(R, axis1=1, axis2=2)
    cand = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((R.shape[0], 4))
    for i in range(R.shape[0]):
        m = R[i]
        if k[i] == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr[i], 1e-12))
            q[i] = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif k[i] == 1:
            s = 2.0 * np.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 1e-12))
            q[i] = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif k[i] == 2:
            s = 2.0 * np.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 1e-12))
            q[i] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 1e-12))
            q[i] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q[q[:, 0] < 0] *= -1
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q[0] if single else q


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angle (radians) of Ra^T Rb, element-wise over leading dims; no symmetry folding."""
    Ra = np.asarray(Ra, dtype=np.float64)
    Rb = np.asarray(Rb, dtype=np.float64)
    tr = np.einsum("...ij,...ij->...", Ra, Rb)  # trace(Ra^T Rb)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def pairwise_rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Geodesic angles (radians) between every Ra (N, 3, 3) and every Rb (M, 3, 3): (N, M)."""
    Ra = np.asarray(Ra, dtype=np.float64).reshape(-1, 9)
    Rb = np.asarray(Rb, dtype=np.float64).reshape(-1, 9)
    tr = Ra @ Rb.T
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV camera pose T_world_cam at ``eye`` with +z towards ``target`` and image-up along ``up``.

    The camera's y axis (image down) points away from ``up`` as far as the view direction allows.
    """
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:  # looking straight along up: pick any perpendicular x
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), eye)


def check_rgbd(rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(rgb, depth)`` as arrays, checked: depth (H, W) and rgb (H, W, 3) of the same size (ValueError
    naming which is wrong otherwise)."""
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected (H, W), got shape {depth.shape}")
    if rgb.shape != (*depth.shape, 3):
        raise ValueError(f"rgb: expected shape {(*depth.shape, 3)} to match the depth image, got {rgb.shape}")
    return rgb, depth


def backproject(depth: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a depth image to a camera-frame point cloud (GraspNet convention, docs/dataset.md).

    x = (u - cx) / fx * z, y = (v - cy) / fy * z, with u the column and v the row index (no +0.5).

    Args:
        depth: (H, W) float depth in metres; 0 (or non-finite) = no depth.
        K: (3, 3) intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
        mask: optional (H, W) bool; only pixels where it is True are kept.

    Returns:
        points: (P, 3) float32, camera frame, metres.
        pixels: (P,) int64 flat pixel indices (v * W + u) of the kept points, row-major order.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected (H, W), got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        if mask.shape != depth.shape:
            raise ValueError(f"mask: shape {mask.shape} does not match depth {depth.shape}")
        valid &= mask
    idx = np.flatnonzero(valid)
    _H, W = depth.shape
    v, u = np.divmod(idx, W)
    z = depth.reshape(-1)[idx].astype(np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pts = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)
    return pts.astype(np.float32), idx.astype(np.int64)


def project(points_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-frame points (N, 3) to pixel coordinates (N, 2) (u, v) and depths (N,).

    Inverse of :func:`backproject` for the same convention: u = fx x / z + cx (no 0.5 offset).
    Points with z <= 0 get NaN pixel coordinates.
    """
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p[:, 0] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
    uv = np.stack([u, v], axis=1)
    uv[z <= 0] = np.nan
    return uv, z


def crop_workspace(
    points: np.ndarray,
    min_height_m: float = 0.005,
    max_height_m: float = 0.4,
    half_extent_m: float = 0.5,
) -> np.ndarray:
    """Mask of scene-frame points above the table plane and within its extent.

    No ground-truth segmentation is used: the table is the plane z = 0 of the scene frame
    (docs/dataset.md, The table), and its extent is the square |x|, |y| <= ``half_extent_m``.

    Args:
        points: (N, 3) scene-frame points, metres.
        min_height_m: keep z > this (removes the table surface itself).
        max_height_m: keep z < this.
        half_extent_m: keep |x| and |y| <= this.

    Returns:
        (N,) bool mask.
    """
    p = np.asarray(points)
    return (
        (p[:, 2] > min_height_m)
        & (p[:, 2] < max_height_m)
        & (np.abs(p[:, 0]) <= half_extent_m)
        & (np.abs(p[:, 1]) <= half_extent_m)
    )
