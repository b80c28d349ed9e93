"""Tiled rasterizer vs the dense reference (images, gradients), known answers, plane depth."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from splat_helpers import CASES, camera, image, random_scene

from nvsgrasp.splat._dense import rasterize_dense
from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
from nvsgrasp.splat.rasterize import ALPHA_MAX, EPS2D, project_gaussians, rasterize


@pytest.mark.parametrize("aniso,stack", CASES)
@pytest.mark.parametrize("tile", [8, 4])
def test_images_match_dense_reference(aniso, stack, tile):
    W, H = 48, 32
    params, T, K = random_scene(400, W, H, aniso, torch.float32, seed=1, stack=stack, spread=1.3)
    with torch.no_grad():
        ours = image(rasterize(Gaussians(*params), RasterCamera(T, K, W, H), tile=tile, chunk_elements=1 << 14))
        ref = rasterize_dense(Gaussians(*[p.double() for p in params]), RasterCamera(T, K, W, H))
    assert ref[..., 4].max() > 0.9  # the scene covers the image
    if stack:
        # the early stop and the 0.99 clamp are exercised
        assert float(ref[..., 4].max()) > 1 - 1e-3
    assert (ours.double() - ref).abs().max().item() <= 1e-4


@pytest.mark.parametrize("aniso,stack", CASES)
def test_handwritten_backward_matches_autograd_on_dense(aniso, stack):
    W, H = 40, 30
    params, T, K = random_scene(250, W, H, aniso, torch.float64, seed=2, stack=stack, spread=1.3)
    ours = image(rasterize(Gaussians(*params), RasterCamera(T, K, W, H), chunk_elements=1 << 13))
    weights = torch.randn(ours.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    g_ours = torch.autograd.grad((ours * weights).sum(), params, allow_unused=True, materialize_grads=True)
    ref = rasterize_dense(Gaussians(*params), RasterCamera(T, K, W, H))
    g_ref = torch.autograd.grad((ref * weights).sum(), params, allow_unused=True, materialize_grads=True)
    names = ["means", "log_scales", "quats", "opacity_logits", "colors"]
    for name, a, b in zip(names, g_ours, g_ref):
        if not aniso and name == "quats":
            assert float(b.abs().max()) == 0.0  # rotation does not matter for isotropic Gaussians
            continue
        scale = float(b.abs().max())
        assert scale > 0, name
        assert float((a - b).abs().max()) <= 1e-8 * scale, name


def test_single_gaussian_known_answer():
    """An isotropic Gaussian at camera point (X, Y, Z) renders o·exp(−½ d²/σ₂²) around (fX/Z + cx, fY/Z + cy)."""
    W, H, f = 64, 48, 50.0
    K = camera(W, H, f)
    X, Y, Z, sigma, o = 0.1, -0.05, 2.0, 0.05, 0.8
    means = torch.tensor([[X, Y, Z]], dtype=torch.float64)
    log_scales = torch.tensor([[math.log(sigma)]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    logits = torch.tensor([math.log(o / (1 - o))], dtype=torch.float64)
    colors = torch.tensor([[1.0, 0.5, 0.25]], dtype=torch.float64)
    out = rasterize(Gaussians(means, log_scales, quats, logits, colors), RasterCamera(torch.eye(4, dtype=torch.float64), K, W, H))
    u0, v0 = f * X / Z + float(K[0, 2]), f * Y / Z + float(K[1, 2])
    # Full EWA Jacobian: Σ₂ = σ² J Jᵀ + 0.3 I with J = [[f/Z, 0, −fX/Z²], [0, f/Z, −fY/Z²]].
    J = np.array([[f / Z, 0, -f * X / Z**2], [0, f / Z, -f * Y / Z**2]])
    cov = sigma**2 * J @ J.T + EPS2D * np.eye(2)
    inv = np.linalg.inv(cov)
    vv, uu = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    d = np.stack([uu - u0, vv - v0], -1)
    alpha = np.minimum(ALPHA_MAX, o * np.exp(-0.5 * np.einsum("...i,ij,...j->...", d, inv, d)))
    alpha[alpha < 1 / 255] = 0
    np.testing.assert_allclose(out.alpha.numpy(), alpha, atol=1e-12)
    np.testing.assert_allclose(out.rgb.numpy(), alpha[..., None] * [1.0, 0.5, 0.25], atol=1e-12)
    np.testing.assert_allclose(out.depth.numpy(), alpha * Z, atol=1e-12)
    peak = np.unravel_index(np.argmax(out.alpha.numpy()), (H, W))
    assert peak == (round(v0), round(u0))


def test_fronto_parallel_plane_depth():
    """A dense grid of Gaussians on the plane z = 0.8 renders expected depth 0.8 wherever it is opaque."""
    W, H, f, z = 64, 48, 60.0, 0.8
    K = camera(W, H, f)
    step = z / f  # one Gaussian per pixel footprint
    xs = np.arange(-40, 41) * step
    ys = np.arange(-30, 31) * step
    gx, gy = np.meshgrid(xs, ys)
    n = gx.size
    means = torch.tensor(np.stack([gx.ravel(), gy.ravel(), np.full(n, z)], 1))
    log_scales = torch.full((n, 1), math.log(step))
    quats = torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1).double()
    logits = torch.zeros(n, dtype=torch.float64)
    colors = torch.rand(n, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    out = rasterize(Gaussians(means, log_scales.double(), quats, logits, colors),
                    RasterCamera(torch.eye(4, dtype=torch.float64), K, W, H))
    alpha = out.alpha.numpy()
    assert alpha.min() > 0.99  # the plane covers every pixel
    np.testing.assert_allclose(out.depth.numpy() / alpha, z, atol=1e-9)


def test_projection_culls_behind_and_offimage():
    K = camera(32, 24, 30.0)
    means = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0], [0.0, 0.0, 0.005]])
    n = len(means)
    proj = project_gaussians(
        Gaussians(means, torch.full((n, 1), math.log(0.01)), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                  torch.zeros(n), torch.ones(n, 3)),
        RasterCamera(torch.eye(4), K, 32, 24, near=0.01),
    )
    assert proj.index.tolist() == [0]


def test_empty_view_renders_black():
    K = camera(16, 12, 10.0)
    means = torch.tensor([[0.0, 0.0, -1.0]], requires_grad=True)
    out = rasterize(
        Gaussians(means, torch.zeros(1, 1), torch.tensor([[1.0, 0, 0, 0]]), torch.zeros(1), torch.ones(1, 3)),
        RasterCamera(torch.eye(4), K, 16, 12),
    )
    assert out.rgb.shape == (12, 16, 3) and float(out.alpha.abs().max()) == 0.0


def _saved_elements(out) -> int:
    """Composited elements whose weights the forward kept for the backward (from the autograd node)."""
    chunks = out.rgb.grad_fn.next_functions[0][0]  # rgb is a slice of the composited image
    while not hasattr(chunks, "saved_chunks"):
        chunks = chunks.next_functions[0][0]
    return sum(w.numel() for kept in chunks.saved_chunks if kept for *_, w, _q, _f in kept[1])


@pytest.mark.parametrize("aniso,stack", CASES[1:3])
def test_a_backward_memory_budget_gives_identical_gradients(aniso, stack):
    """Chunks past max_saved_elements are composited again in the backward: same numbers, less kept."""
    W, H = 48, 32
    params, T, K = random_scene(400, W, H, aniso, torch.float32, seed=4, stack=stack, spread=1.3)
    weights = torch.randn(H, W, 5, generator=torch.Generator().manual_seed(5))
    results = {}
    for budget in (None, 20_000, 0):
        out = rasterize(Gaussians(*params), RasterCamera(T, K, W, H), chunk_elements=1 << 12, max_saved_elements=budget)
        kept = _saved_elements(out)
        grads = torch.autograd.grad((image(out) * weights).sum(), params, allow_unused=True, materialize_grads=True)
        results[budget] = (image(out).detach(), grads, kept, out.elements)
    img, grads, kept_all, elements = results[None]
    assert kept_all == elements > 40_000  # no budget: every composited element is kept, as before
    assert results[0][2] == 0
    assert 0 < results[20_000][2] <= 20_000 + (1 << 12)  # at most one chunk past the budget
    for budget in (20_000, 0):
        assert torch.equal(results[budget][0], img)
        for a, b in zip(results[budget][1], grads):
            assert torch.equal(a, b)
