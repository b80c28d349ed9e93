"""Compiled CPU rasterizer: images and gradients vs the dense reference, agreement with the torch
rasterizer, determinism, the fit through ``splat.backend = numba``, backend selection."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch
from splat_helpers import CASES, image, random_scene

from nvsgrasp.config import build_config
from nvsgrasp.data.graspnet import load_scene
from nvsgrasp.data.synthetic import generate_dataset
from nvsgrasp.splat import fit_splat
from nvsgrasp.splat import render as render_mod
from nvsgrasp.splat._dense import rasterize_dense
from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
from nvsgrasp.splat.rasterize import ALPHA_MAX, T_STOP, rasterize
from nvsgrasp.splat.rasterize_numba import rasterize_numba

pytestmark = pytest.mark.slow  # about a minute (tests/conftest.py hands it out early)

NAMES = ["means", "log_scales", "quats", "opacity_logits", "colors"]


@pytest.mark.parametrize("aniso,stack", CASES)
@pytest.mark.parametrize("size", [(64, 48, 600), (96, 54, 1500)], ids=["64x48", "96x54"])
def test_images_match_dense_reference(aniso, stack, size):
    W, H, N = size
    params, T, K = random_scene(N, W, H, aniso, torch.float32, seed=1, stack=stack, behind=0.05)
    with torch.no_grad():
        out = rasterize_numba(Gaussians(*params), RasterCamera(T, K, W, H))
        ref = rasterize_dense(Gaussians(*[p.double() for p in params]), RasterCamera(T, K, W, H))
    assert out.rgb.dtype == torch.float32 and out.rgb.shape == (H, W, 3)
    assert float(ref[..., 4].max()) > 0.9  # the scene covers the image
    if stack:  # the T early stop (T ≤ 1e-4 reached) and the 0.99 clamp (opacities above it) are exercised
        assert float((1 - ref[..., 4]).min()) < 10 * T_STOP
        assert float(torch.sigmoid(params[3].detach()[out.projected.index]).max()) > ALPHA_MAX
    assert (image(out).double() - ref).abs().max().item() <= 1e-4


@pytest.mark.parametrize("aniso,stack", CASES)
def test_gradients_match_dense_reference(aniso, stack):
    W, H = 64, 48
    params, T, K = random_scene(500, W, H, aniso, torch.float64, seed=2, stack=stack, behind=0.05)
    out = rasterize_numba(Gaussians(*params), RasterCamera(T, K, W, H))
    ours = image(out)
    assert ours.dtype == torch.float64
    weights = torch.randn(ours.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    g_ours = torch.autograd.grad((ours * weights).sum(), params, allow_unused=True, materialize_grads=True)
    ref = rasterize_dense(Gaussians(*params), RasterCamera(T, K, W, H))
    g_ref = torch.autograd.grad((ref * weights).sum(), params, allow_unused=True, materialize_grads=True)
    for name, a, b in zip(NAMES, g_ours, g_ref):
        if not aniso and name == "quats":
            assert float(a.abs().max()) == 0.0 and float(b.abs().max()) == 0.0
            continue
        scale = float(b.abs().max())
        assert scale > 0, name
        assert float((a - b).abs().max()) <= 1e-4 * scale, name
    # Gaussians behind the near plane get no gradient (they are culled)
    behind = params[0].detach()[:, 2] < 0.01
    assert behind.any() and float(g_ours[0][behind].abs().max()) == 0.0


def test_agrees_with_torch_rasterizer_at_320x180():
    """20 k Gaussians, float32, both rasterizers: same culling, tiles and order; images and gradients agree.

    The two compute α with different float32 roundings (exp vs the torch GEMM + exp2), so a pair whose α
    lies within rounding of 1/255 can be kept by one and skipped by the other (≈ 0.004 at one pixel):
    the image bound is on the 99.9th percentile, with a loose bound on the maximum.
    """
    W, H = 320, 180
    params, T, K = random_scene(20_000, W, H, True, torch.float32, seed=4, behind=0.02)
    ref = rasterize(Gaussians(*params), RasterCamera(T, K, W, H))
    out = rasterize_numba(Gaussians(*params), RasterCamera(T, K, W, H))
    assert torch.equal(out.projected.index, ref.projected.index)
    assert torch.equal(out.projected.radius, ref.projected.radius)
    assert out.pairs == ref.pairs
    diff = (image(out) - image(ref)).abs()
    assert float(diff.max()) <= 1e-2
    assert float(torch.quantile(diff.flatten()[::7], 0.999)) <= 1e-4
    weights = torch.randn(diff.shape, generator=torch.Generator().manual_seed(5))
    g_out = torch.autograd.grad((image(out) * weights).sum(), params)
    g_ref = torch.autograd.grad((image(ref) * weights).sum(), params)
    for name, a, b in zip(NAMES, g_out, g_ref):
        # relative to the parameter's largest gradient, over 99.9 % of the Gaussians (see above)
        err = (a - b).abs().amax(dim=-1) if a.ndim > 1 else (a - b).abs()
        assert float(torch.quantile(err, 0.999)) <= 1e-3 * float(b.abs().max()), name


def test_projected_takes_part_in_autograd():
    """``RasterOutput.projected`` is filled like the torch rasterizer's, and its tensors carry gradients."""
    W, H = 64, 48
    params, T, K = random_scene(300, W, H, True, torch.float32, seed=6)
    out = rasterize_numba(Gaussians(*params), RasterCamera(T, K, W, H))
    ref = rasterize(Gaussians(*params), RasterCamera(T, K, W, H))
    p, q = out.projected, ref.projected
    assert torch.equal(p.index, q.index)
    for a, b in [(p.mean2d, q.mean2d), (p.conic, q.conic), (p.cov2d, q.cov2d), (p.opacity, q.opacity),
                 (p.depth, q.depth)]:
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert torch.all(p.depth[1:] >= p.depth[:-1])  # front to back
    p.mean2d.retain_grad()
    out.rgb.sum().backward()
    assert p.mean2d.grad is not None and float(p.mean2d.grad.abs().max()) > 0


def test_deterministic_and_independent_of_the_thread_count():
    W, H = 96, 54
    params, T, K = random_scene(3000, W, H, True, torch.float32, seed=7, stack=True)
    results = []
    before = torch.get_num_threads()
    try:
        for threads in (2, 1, 2):
            torch.set_num_threads(threads)
            out = rasterize_numba(Gaussians(*params), RasterCamera(T, K, W, H))
            assert numba.get_num_threads() == min(threads, numba.config.NUMBA_NUM_THREADS)
            grads = torch.autograd.grad(image(out).square().sum(), params)
            results.append((image(out).detach(), grads))
    finally:
        torch.set_num_threads(before)
    for img, grads in results[1:]:
        assert torch.equal(img, results[0][0])
        for a, b in zip(grads, results[0][1]):
            assert torch.equal(a, b)


def test_empty_view_renders_black():
    W, H = 32, 24
    params, T, K = random_scene(50, W, H, False, torch.float32, seed=8)
    with torch.no_grad():
        params[0][:, 2] = -1.0  # everything behind the camera
    out = rasterize_numba(Gaussians(*params), RasterCamera(T, K, W, H))
    assert out.pairs == 0 and out.projected.index.numel() == 0
    assert float(image(out).abs().max()) == 0.0
    grads = torch.autograd.grad(out.rgb.sum() + out.alpha.sum(), params, allow_unused=True, materialize_grads=True)
    assert all(float(g.abs().max()) == 0.0 for g in grads)


def test_bad_tile_and_device_are_rejected():
    params, T, K = random_scene(10, 32, 24, False, torch.float32, seed=9)
    with pytest.raises(ValueError, match="tile"):
        rasterize_numba(Gaussians(*params), RasterCamera(T, K, 32, 24), tile=4)
    with pytest.raises(ValueError, match="CPU tensor"):
        rasterize_numba(Gaussians(params[0].to("meta"), *params[1:]), RasterCamera(T, K, 32, 24))


def test_backend_selection(monkeypatch):
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    cfg = {b: build_config("demo", sets=[f"splat.backend={b}"]).splat for b in ("auto", "torch", "numba")}
    assert render_mod.resolve_backend(cfg["auto"], cpu) == "numba"
    assert render_mod.resolve_backend(cfg["numba"], cpu) == "numba"
    assert render_mod.resolve_backend(cfg["torch"], cpu) == "torch"
    with pytest.raises(ValueError, match="splat.backend = 'numba'"):
        render_mod.resolve_backend(cfg["numba"], cuda)  # numba only ever gets CPU tensors
    assert render_mod.resolve_backend(cfg["auto"], cuda) in ("gsplat", "torch")  # never numba on CUDA
    monkeypatch.setattr(render_mod, "numba_available", lambda: False)  # as when numba fails to import
    assert render_mod.resolve_backend(cfg["auto"], cpu) == "torch"
    with pytest.raises(ValueError, match="splat.backend = 'numba'"):
        render_mod.resolve_backend(cfg["numba"], cpu)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth-numba")
    generate_dataset(root, num_scenes=1, seed=0, width=64, height=36)
    sc = load_scene(root, 0)
    ids = [126, 128, 130]
    return sc, np.stack([sc.rgb(i) for i in ids]), np.stack([sc.depth(i) for i in ids]), sc.poses[ids]


def test_fit_with_numba_backend_runs_and_matches_torch(small_scene):
    sc, rgbs, depths, poses = small_scene
    sets = ["splat.device=cpu", "splat.fit.iterations=12", "splat.fit.init_stride=1"]
    fits = {}
    for backend in ("numba", "torch"):
        cfg = build_config("demo", sets=[*sets, f"splat.backend={backend}"]).splat
        assert render_mod.resolve_backend(cfg, torch.device("cpu")) == backend
        fits[backend] = fit_splat(rgbs, depths, poses, sc.K, cfg)
    loss = fits["numba"].history["loss"]
    assert np.all(np.isfinite(loss)) and loss[-3:].mean() < loss[:3].mean()
    # the same fit with either rasterizer, up to float32 rounding
    np.testing.assert_allclose(loss, fits["torch"].history["loss"], rtol=2e-3)
    assert fits["numba"].history["num_gaussians"].tolist() == fits["torch"].history["num_gaussians"].tolist()


LAYER_PROBE = """
import open3d  # as every pipeline process does: it loads its own libtbb.so.12, which numba then finds
import numba, torch
from nvsgrasp.splat.raster_types import Gaussians, RasterCamera
from nvsgrasp.splat.rasterize_numba import rasterize_numba
g = Gaussians(torch.tensor([[0.0, 0.0, 1.0]]), torch.full((1, 3), -3.0), torch.tensor([[1.0, 0, 0, 0]]),
              torch.zeros(1), torch.full((1, 3), 0.5))
rasterize_numba(g, RasterCamera(torch.eye(4), torch.tensor([[20.0, 0, 8], [0, 20.0, 6], [0, 0, 1]]), 16, 12))
print(numba.threading_layer())
"""


def test_the_compiled_rasterizer_picks_openmp_without_a_warning():
    """numba's default layer order tries TBB first; with open3d's older TBB loaded (interface 12050) that
    printed a NumbaWarning into every run's output before falling back to OpenMP. The module asks for
    OpenMP first (the same layer, no warning); a user's NUMBA_THREADING_LAYER_PRIORITY still wins."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_THREADING_LAYER")}
    r = subprocess.run([sys.executable, "-c", LAYER_PROBE], cwd=root, env=env, capture_output=True, text=True,
                       check=False)
    assert r.returncode == 0 and r.stdout.strip() == "omp", r.stdout + r.stderr
    assert "NumbaWarning" not in r.stderr and "TBB" not in r.stderr, r.stderr
    mine = subprocess.run([sys.executable, "-c", LAYER_PROBE], cwd=root, capture_output=True, text=True, check=False,
                          env={**env, "NUMBA_THREADING_LAYER_PRIORITY": "workqueue omp tbb"})
    assert mine.returncode == 0 and mine.stdout.strip() == "workqueue", mine.stdout + mine.stderr
