"""Gaussian model: parameter layout and SplaTAM's initialisation from RGB-D views (docs/splat.md, Fit).

Parameters are a plain dict of arrays (numpy on the outside, torch inside the fit), so they save with
``np.savez`` and open without nvsgrasp:

=================  ============  ==========================================================
key                shape         meaning
=================  ============  ==========================================================
``means``          (N, 3) f32    centres, scene frame, m
``log_scales``     (N, 1) f32    log σ, log m (isotropic; (N, 3) per-axis when anisotropic)
``quats``          (N, 4) f32    rotation quaternion (w, x, y, z), unnormalised
``opacity_logits`` (N,) f32      logit of the opacity
``colors``         (N, 3) f32    RGB in [0, 1], used as is (no SH, no activation; SplaTAM)
=================  ============  ==========================================================
"""

from __future__ import annotations

import numpy as np

from nvsgrasp.geometry import backproject, transform_points

PARAM_KEYS = ("means", "log_scales", "quats", "opacity_logits", "colors")


def init_gaussians(
    rgb: np.ndarray,
    depth: np.ndarray,
    T_scene_cam: np.ndarray,
    K: np.ndarray,
    stride: int = 1,
    mask: np.ndarray | None = None,
    isotropic: bool = True,
    scale_stride: bool = True,
) -> dict[str, np.ndarray]:
    """One Gaussian per valid pixel of a (subsampled) pixel grid, as SplaTAM's ``get_pointcloud``.

    Mean = back-projection of the pixel (GraspNet convention, no +0.5) moved to the scene frame;
    σ = z / ((fx + fy) / 2) (one pixel footprint), times ``stride`` when ``scale_stride``; opacity 0.5
    (logit 0); identity rotation; colour = the pixel's RGB / 255.

    Args:
        rgb: (H, W, 3) uint8 colour image.
        depth: (H, W) float depth, m; 0 or non-finite = no depth.
        T_scene_cam: (4, 4) camera pose in the scene frame (OpenCV camera).
        K: (3, 3) intrinsics, px.
        stride: keep pixels whose row and column are multiples of this.
        mask: optional (H, W) bool; only pixels where it is True get a Gaussian.
        isotropic: one log-scale per Gaussian ((N, 1)) instead of three.
        scale_stride: multiply σ by ``stride``.

    Returns:
        Parameter dict (see the module docstring), float32.
    """
    H, W = depth.shape
    grid = np.zeros((H, W), dtype=bool)
    grid[::stride, ::stride] = True
    if mask is not None:
        grid &= mask
    pts_cam, pix = backproject(depth, K, grid)
    f_mean = 0.5 * (float(K[0, 0]) + float(K[1, 1]))
    sigma = pts_cam[:, 2].astype(np.float64) / f_mean * (stride if scale_stride else 1)
    n = len(pix)
    means = transform_points(np.asarray(T_scene_cam, dtype=np.float64), pts_cam.astype(np.float64))
    quats = np.zeros((n, 4), dtype=np.float32)
    quats[:, 0] = 1.0
    return {
        "means": means.astype(np.float32),
        "log_scales": np.repeat(np.log(sigma)[:, None], 1 if isotropic else 3, axis=1).astype(np.float32),
        "quats": quats,
        "opacity_logits": np.zeros(n, dtype=np.float32),
        "colors": (rgb.reshape(-1, 3)[pix].astype(np.float32) / 255.0),
    }


def concat_params(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Concatenate two parameter dicts along the Gaussian axis."""
    return {k: np.concatenate([a[k], b[k]]) for k in PARAM_KEYS}


def validate_params(params: dict[str, np.ndarray]) -> int:
    """Check a parameter dict's keys and shapes; returns N.

    Raises:
        ValueError: naming the missing key or the array with the wrong shape.
    """
    missing = [k for k in PARAM_KEYS if k not in params]
    if missing:
        raise ValueError(f"params: missing key(s) {missing}; expected {list(PARAM_KEYS)}")
    means = np.asarray(params["means"])
    if means.ndim != 2 or means.shape[1] != 3:
        raise ValueError(f"params['means']: expected (N, 3), got shape {means.shape}")
    n = means.shape[0]
    expect = {"quats": (n, 4), "opacity_logits": (n,), "colors": (n, 3)}
    for k, shp in expect.items():
        if np.shape(params[k]) != shp:
            raise ValueError(f"params[{k!r}]: expected shape {shp}, got {np.shape(params[k])}")
    ls = np.shape(params["log_scales"])
    if ls not in ((n, 1), (n, 3)):
        raise ValueError(f"params['log_scales']: expected ({n}, 1) or ({n}, 3), got {ls}")
    return n
