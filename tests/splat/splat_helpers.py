"""Random Gaussian scenes and cameras shared by the rasterizer tests (tests/splat)."""

from __future__ import annotations

import math

import pytest
import torch


def camera(W: int, H: int, f: float) -> torch.Tensor:
    return torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]], dtype=torch.float64)


def random_scene(N, W, H, aniso, dtype, seed, stack=False, behind=0.0, spread=1.6):
    """Random Gaussians over ``spread`` × the view frustum (partly off-screen when > 1); a fraction ``behind``
    of them with camera z in [−0.3, 0.005] (behind the camera or the 0.01 m near plane). ``stack``:
    opacities 0.95..1, so pixels reach the T early stop and the 0.99 clamp."""
    g = torch.Generator().manual_seed(seed)
    f = 0.8 * W
    z = 1 + torch.rand(N, generator=g)
    x = (torch.rand(N, generator=g) - 0.5) * spread * z * W / f
    y = (torch.rand(N, generator=g) - 0.5) * spread * z * H / f
    n_behind = int(behind * N)
    z[:n_behind] = -0.3 + 0.305 * torch.rand(n_behind, generator=g)
    means = torch.stack([x, y, z], 1)
    log_scales = torch.log(0.005 + 0.04 * torch.rand(N, 3 if aniso else 1, generator=g))
    quats = torch.randn(N, 4, generator=g)
    logits = torch.randn(N, generator=g) * 2
    if stack:
        logits = logits.abs() + 3.0
    colors = torch.rand(N, 3, generator=g)
    params = [t.to(dtype).requires_grad_() for t in (means, log_scales, quats, logits, colors)]
    c, s = math.cos(0.05), math.sin(0.05)
    T = torch.tensor([[c, 0, s, 0.02], [0, 1, 0, -0.01], [-s, 0, c, 0.03], [0, 0, 0, 1]], dtype=torch.float64)
    return params, T, camera(W, H, f)


def image(out):
    return torch.cat([out.rgb, out.depth[..., None], out.alpha[..., None]], dim=-1)


CASES = [
    pytest.param(False, False, id="isotropic"),
    pytest.param(True, False, id="anisotropic"),
    pytest.param(False, True, id="isotropic-opaque-stack"),
    pytest.param(True, True, id="anisotropic-opaque-stack"),
]
