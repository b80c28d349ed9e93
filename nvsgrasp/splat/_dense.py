"""Dense reference rasterizer: every visible Gaussian at every pixel, plain autograd (tests and benchmarks only).

Same projection (:func:`nvsgrasp.splat.rasterize.project_gaussians`) and the same compositing rules as the
tiled rasterizer (α clamp 0.99, skip α < 1/255, stop before the Gaussian that takes T to ≤ 1e-4), computed without tiles, support
radii or a hand-written backward, so the two can be checked against each other. Memory is
O(H·W·N): keep it to small scenes (5 k Gaussians at 160×90 already needs several GB with gradients).
"""

from __future__ import annotations

import torch

from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
from nvsgrasp.splat.rasterize import ALPHA_MAX, ALPHA_MIN, T_STOP, project_gaussians


def rasterize_dense(gaussians: Gaussians, camera: RasterCamera) -> torch.Tensor:
    """Render (H, W, 5) = RGB, accumulated depth Σwz (m), alpha Σw; arguments as :func:`rasterize`."""
    proj = project_gaussians(gaussians, camera)
    means, colors, width, height = gaussians.means, gaussians.colors, camera.width, camera.height
    dtype = means.dtype
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=means.device), torch.arange(width, dtype=dtype, device=means.device), indexing="ij"
    )
    dx = xs.reshape(-1, 1) - proj.mean2d[None, :, 0]  # (HW, P)
    dy = ys.reshape(-1, 1) - proj.mean2d[None, :, 1]
    a, b, c = proj.conic.unbind(-1)
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy
    alpha = torch.clamp(proj.opacity * torch.exp(-sigma), max=ALPHA_MAX)
    alpha = torch.where(alpha < ALPHA_MIN, torch.zeros_like(alpha), alpha)
    T_incl = torch.cumprod(1.0 - alpha, dim=1)
    alive = (T_incl > T_STOP).to(dtype)  # stop before the Gaussian that takes T to T_STOP or below
    T_excl = torch.cat([torch.ones_like(T_incl[:, :1]), T_incl[:, :-1]], dim=1)
    w = alpha * alive * T_excl
    feats = torch.cat(
        [colors[proj.index], proj.depth[:, None], torch.ones_like(proj.depth)[:, None]], dim=1
    )
    return (w @ feats).reshape(height, width, 5)
