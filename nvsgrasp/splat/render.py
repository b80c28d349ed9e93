"""Render a fitted splat at any list of poses: colour (uint8), depth (float32 m) and a validity mask.

Validity: a pixel is valid where the silhouette (accumulated opacity Σwᵢ = 1 − T_final) exceeds
``splat.render.valid_alpha`` (0.5, SplaTAM's silhouette threshold). Depth there is the expected
depth Σwᵢzᵢ / Σwᵢ (gsplat's "ED"), 0 elsewhere. Colour is Σwᵢcᵢ on a black background (as SplaTAM
renders), clipped to [0, 1] and rounded to uint8; it is kept at invalid pixels too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from nvsgrasp.config import SplatConfig
from nvsgrasp.device import resolve_device as _resolve_device
from nvsgrasp.geometry import as_pose, invert
from nvsgrasp.splat.model import PARAM_KEYS, validate_params
from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
from nvsgrasp.splat.rasterize import rasterize


@dataclass(frozen=True)
class RenderResult:
    """Renders of V views.

    Attributes:
        rgb: (V, H, W, 3) uint8.
        depth: (V, H, W) float32 expected depth, m; 0 where not valid.
        valid: (V, H, W) bool, silhouette > ``valid_alpha``.
        alpha: (V, H, W) float32 silhouette Σwᵢ in [0, 1].
        depth_acc: (V, H, W) float32 accumulated depth Σwᵢzᵢ, m, at every pixel (SplaTAM's rendered
            depth, which its evaluation scores; not stored: depth × alpha where valid).
    """

    rgb: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    alpha: np.ndarray
    depth_acc: np.ndarray


def resolve_device(cfg: SplatConfig) -> torch.device:
    """``cfg.device`` as a torch device (:func:`nvsgrasp.device.resolve_device`: ``auto`` = CUDA when available).

    Raises:
        ValueError: ``device = cuda`` without CUDA.
    """
    return torch.device(_resolve_device(cfg.device, "splat.device"))


def numba_available() -> bool:
    """True when the compiled CPU rasterizer imports (numba installed and loadable)."""
    try:
        import nvsgrasp.splat.rasterize_numba  # noqa: F401
    except Exception:  # noqa: BLE001 - a missing or binary-incompatible numba/llvmlite fails in several ways
        return False
    return True


def resolve_backend(cfg: SplatConfig, device: torch.device) -> str:
    """``torch``, ``numba`` or ``gsplat`` for this config and device.

    ``auto``: on CUDA gsplat when it imports, else torch; on the CPU the compiled numba rasterizer when
    it imports (≥ 5× the torch rasterizer's speed there, docs/splat.md), else torch.

    Raises:
        ValueError: ``backend = gsplat`` where gsplat cannot run (no CUDA device or not installed), or
            ``backend = numba`` where numba cannot run (not the CPU, or numba does not import).
    """
    from nvsgrasp.splat.gsplat_backend import gsplat_available

    if cfg.backend == "gsplat":
        if device.type != "cuda" or not gsplat_available():
            raise ValueError(
                "splat.backend = 'gsplat' needs a CUDA device and the gsplat package (extra 'gpu'); "
                f"device is {device.type}, gsplat available: {gsplat_available()}"
            )
        return "gsplat"
    if cfg.backend == "numba":
        if device.type != "cpu" or not numba_available():
            raise ValueError(
                "splat.backend = 'numba' needs the CPU device (splat.device = cpu) and numba importable; "
                f"device is {device.type}, numba available: {numba_available()}"
            )
        return "numba"
    if cfg.backend == "auto":
        if device.type == "cuda":
            return "gsplat" if gsplat_available() else "torch"
        if device.type == "cpu" and numba_available():
            return "numba"
    return "torch"


def render_view(
    tensors: dict[str, torch.Tensor],
    T_cam_scene: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    cfg: SplatConfig,
    backend: str = "torch",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One view with the chosen backend (``torch``, ``numba`` or ``gsplat``, see :func:`resolve_backend`):
    rgb (H, W, 3), accumulated depth Σwz (H, W) m, alpha (H, W).

    The numba rasterizer uses its own tile (``rasterize_numba.DEFAULT_TILE``) and keeps no per-element
    state for its backward, so ``cfg.tile_size`` and ``cfg.fit.backward_memory_mib`` apply to ``torch`` only.
    """
    gaussians, camera = Gaussians.of(tensors), RasterCamera(T_cam_scene, K, width, height, cfg.near_m)
    if backend == "gsplat":
        from nvsgrasp.splat.gsplat_backend import rasterize_gsplat

        return rasterize_gsplat(gaussians, camera)
    if backend == "numba":
        from nvsgrasp.splat.rasterize_numba import rasterize_numba

        out = rasterize_numba(gaussians, camera)
        return out.rgb, out.depth, out.alpha
    out = rasterize(gaussians, camera, tile=cfg.tile_size, max_saved_elements=saved_elements(cfg))
    return out.rgb, out.depth, out.alpha


#: Bytes the backward keeps per composited (pixel, Gaussian) element: its weight and α/(1−α), float32.
BYTES_PER_SAVED_ELEMENT = 8


def saved_elements(cfg: SplatConfig) -> int:
    """``cfg.fit.backward_memory_mib`` as a number of composited elements the forward may keep."""
    return int(cfg.fit.backward_memory_mib * 2**20) // BYTES_PER_SAVED_ELEMENT


def params_to_tensors(params: dict[str, np.ndarray], device: torch.device) -> dict[str, torch.Tensor]:
    """Parameter dict (numpy) -> float32 tensors on ``device`` (validated)."""
    validate_params(params)
    return {k: torch.as_tensor(np.asarray(params[k], dtype=np.float32), device=device) for k in PARAM_KEYS}


def _check_camera(poses: np.ndarray, K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim == 2:
        poses = poses[None]
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected (V, 4, 4) T_scene<-cam, got shape {poses.shape}")
    for i in range(len(poses)):
        as_pose(poses[i], name=f"poses[{i}]")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K: expected (3, 3) intrinsics with positive focal lengths, got {K.tolist()}")
    if int(width) < 1 or int(height) < 1:
        raise ValueError(f"width/height: expected positive image size, got {width}x{height}")
    return poses, K


def render_splat(
    params: dict[str, np.ndarray],
    poses: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    cfg: SplatConfig,
) -> RenderResult:
    """Render colour, depth and validity of a splat at V camera poses.

    Args:
        params: parameter dict (see :mod:`nvsgrasp.splat.model`), e.g. ``FitResult.params``.
        poses: (V, 4, 4) T_scene←cam (OpenCV), float64.
        K: (3, 3) intrinsics for a ``width`` × ``height`` image, px.
        width, height: image size, px.
        cfg: splat stage config (device, backend, near plane, tile size, validity threshold).

    Returns:
        :class:`RenderResult` with V images.

    Raises:
        ValueError: a malformed parameter dict, pose or intrinsics (the message names which).

    Example:
        >>> res = render_splat(fit.params, scene.poses[[120, 136]], scene.K, 320, 180, SplatConfig())
        >>> res.rgb.shape, res.depth.dtype
        ((2, 180, 320, 3), dtype('float32'))
    """
    poses, K = _check_camera(poses, K, width, height)
    device = resolve_device(cfg)
    backend = resolve_backend(cfg, device)
    tensors = params_to_tensors(params, device)
    V = len(poses)
    rgb = np.zeros((V, height, width, 3), np.uint8)
    depth = np.zeros((V, height, width), np.float32)
    alpha = np.zeros((V, height, width), np.float32)
    depth_acc = np.zeros((V, height, width), np.float32)
    Kt = torch.as_tensor(K)
    with torch.no_grad():
        for v in range(V):
            T_cam_scene = torch.as_tensor(invert(poses[v]), device=device)
            c, d, a = render_view(tensors, T_cam_scene, Kt, width, height, cfg, backend)
            rgb[v] = (c.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()
            ed = d / a.clamp_min(1e-10)
            depth[v] = torch.where(a > cfg.render.valid_alpha, ed, torch.zeros_like(ed)).cpu().numpy()
            alpha[v] = a.cpu().numpy()
            depth_acc[v] = d.cpu().numpy()
    return RenderResult(rgb=rgb, depth=depth, valid=alpha > cfg.render.valid_alpha, alpha=alpha, depth_acc=depth_acc)
