"""Optional gsplat backend (CUDA only, extra ``gpu``): same inputs and outputs as :func:`rasterize`.

This module imports gsplat lazily, inside :func:`rasterize_gsplat`, so importing nvsgrasp never
needs it; :func:`gsplat_available` says whether it can be used (CUDA + gsplat importable).

Differences from the pure-PyTorch rasterizer (docs/splat.md, Rasterizer constants; the parity test's
tolerances account for them): gsplat clamps α at 0.999 (ours 0.99), caps the support at 3.33σ per axis and
bins on 16×16 tiles. Pixel centres: gsplat samples pixel j at x = j + 0.5, we (and GraspNet's
back-projection) at x = j, so the principal point is shifted by +0.5 px before calling gsplat.
Depth uses ``render_mode="RGB+D"`` (Σ wᵢ zᵢ, un-normalised, like SplaTAM's depth channel); the
expected depth ("ED") is that divided by alpha, computed by the caller.
"""

from __future__ import annotations

import torch

from nvsgrasp.splat.raster_types import Gaussians, RasterCamera


def gsplat_available() -> bool:
    """True when CUDA is available and gsplat imports."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:  # noqa: BLE001 - gsplat's import fails in several ways without a CUDA toolkit
        return False
    return True


def rasterize_gsplat(gaussians: Gaussians, camera: RasterCamera) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render one view with ``gsplat.rasterization``; tensors on a CUDA device.

    Returns:
        rgb (H, W, 3), accumulated depth Σwz (H, W) in m, alpha (H, W); differentiable.
    """
    from gsplat import rasterization

    means, log_scales, quats, opacity_logits, colors = gaussians
    T_cam_scene, K, width, height, near = camera.T_cam_scene, camera.K, camera.width, camera.height, camera.near
    dev = means.device
    scales = torch.exp(log_scales)
    if scales.shape[1] == 1:
        scales = scales.expand(-1, 3)
    Kg = K.to(dev, torch.float32).clone()
    Kg[0, 2] += 0.5
    Kg[1, 2] += 0.5
    colors_out, alphas, _ = rasterization(
        means,
        quats,
        scales,
        torch.sigmoid(opacity_logits),
        colors,
        T_cam_scene.to(dev, torch.float32)[None],
        Kg[None],
        width,
        height,
        near_plane=near,
        render_mode="RGB+D",
        packed=False,
    )
    img = colors_out[0]
    return img[..., :3], img[..., 3], alphas[0, ..., 0]
