"""gsplat backend parity with the pure-PyTorch rasterizer (needs CUDA and gsplat; skipped otherwise)."""

from __future__ import annotations

import math

import pytest
import torch

from nvsgrasp.splat.gsplat_backend import gsplat_available
from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
from nvsgrasp.splat.rasterize import rasterize

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not gsplat_available(), reason="needs a CUDA device and gsplat (extra 'gpu')"),
]


def test_gsplat_matches_torch_rasterizer():
    from nvsgrasp.splat.gsplat_backend import rasterize_gsplat

    g = torch.Generator().manual_seed(0)
    W, H, f, N = 96, 64, 80.0, 2000
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]], dtype=torch.float64)
    z = 1 + torch.rand(N, generator=g)
    means = torch.stack([(torch.rand(N, generator=g) - 0.5) * z * W / f,
                         (torch.rand(N, generator=g) - 0.5) * z * H / f, z], 1)
    log_scales = torch.log(0.005 + 0.02 * torch.rand(N, 1, generator=g))
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(N, 1)
    # opacities below 0.99 so the two α clamps (0.99 vs 0.999) do not differ
    logits = torch.full((N,), math.log(0.6 / 0.4))
    colors = torch.rand(N, 3, generator=g)
    cpu = rasterize(Gaussians(means, log_scales, quats, logits, colors), RasterCamera(torch.eye(4, dtype=torch.float64), K, W, H))
    dev = torch.device("cuda")
    rgb, depth, alpha = rasterize_gsplat(Gaussians(*(t.to(dev) for t in (means, log_scales, quats, logits, colors))),
                                         RasterCamera(torch.eye(4, device=dev), K, W, H))
    # gsplat caps the support at 3.33σ and bins 16-px tiles: per-pixel differences stay small.
    assert (rgb.cpu() - cpu.rgb).abs().max() < 2e-2
    assert (alpha.cpu() - cpu.alpha).abs().max() < 2e-2
    assert (depth.cpu() - cpu.depth).abs().mean() < 1e-3
