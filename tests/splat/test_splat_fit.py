"""Fit on a tiny synthetic GraspNet-layout scene, render API, determinism, input validation, strategy helpers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nvsgrasp.config import (
    PROFILES,
    SplatConfig,
    SplatFitConfig,
    SplatRenderConfig,
    build_config,
)
from nvsgrasp.config.sections import _SPLAT_SECTIONS
from nvsgrasp.data.graspnet import load_scene
from nvsgrasp.data.synthetic import generate_dataset
from nvsgrasp.splat import fit_splat, image_metrics, init_gaussians, render_splat
from nvsgrasp.splat.adam import Adam
from nvsgrasp.splat.fit import iteration_shares
from nvsgrasp.splat.strategy import SplaTAMStrategy, append_gaussians, densify_mask, remove_gaussians

REAL = [126, 128, 130]
HELD_OUT = [127, 129]


def _cfg(**fields) -> SplatConfig:
    """A SplatConfig from flat field names, each put in its section (rasterizer, fit or render)."""
    sections: dict[str, dict] = {"fit": {}, "render": {}}
    top = {}
    for name, value in fields.items():
        section = _SPLAT_SECTIONS.get(name)
        (sections[section] if section else top)[name] = value
    return SplatConfig(**top, fit=SplatFitConfig(**sections["fit"]), render=SplatRenderConfig(**sections["render"]))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, num_scenes=1, seed=0, width=64, height=36)
    sc = load_scene(root, 0)
    return {
        "scene": sc,
        "rgbs": np.stack([sc.rgb(i) for i in REAL]),
        "depths": np.stack([sc.depth(i) for i in REAL]),
        "poses": sc.poses[REAL],
        "held_rgb": [sc.rgb(i) for i in HELD_OUT],
        "held_depth": [sc.depth(i) for i in HELD_OUT],
    }


def _held_out_psnr(params, s, cfg):
    sc = s["scene"]
    r = render_splat(params, sc.poses[HELD_OUT], sc.K, sc.width, sc.height, cfg)
    ms = [image_metrics(r.rgb[j], r.depth[j], s["held_rgb"][j], s["held_depth"][j]) for j in range(len(HELD_OUT))]
    return float(np.mean([m["psnr"] for m in ms])), float(np.mean([m["depth_l1"] for m in ms]))


def test_fit_improves_held_out_psnr(scene):
    cfg = _cfg(device="cpu", iterations=90, init_stride=1, lr_scale=4.0)
    init = fit_splat(scene["rgbs"], scene["depths"], scene["poses"], scene["scene"].K, _cfg(device="cpu", iterations=0, init_stride=1, lr_scale=4.0))
    fit = fit_splat(scene["rgbs"], scene["depths"], scene["poses"], scene["scene"].K, cfg)
    p0, d0 = _held_out_psnr(init.params, scene, cfg)
    p1, d1 = _held_out_psnr(fit.params, scene, cfg)
    assert p1 > p0 + 2.0, (p0, p1)
    assert d1 < d0, (d0, d1)
    h = fit.history
    assert h["loss"].shape == (90,) and np.all(np.isfinite(h["loss"]))
    assert h["loss"][-10:].mean() < h["loss"][:10].mean()
    assert np.all(np.diff(h["elapsed_s"]) > 0)
    assert h["num_gaussians"][-1] == len(fit.params["means"])
    assert set(h["view"]) <= {0, 1, 2}
    assert h["num_added"][0] == int((scene["depths"][0] > 0).sum())  # one Gaussian per valid pixel
    assert h["view_start_iteration"].tolist() == [0, 30, 60]


def test_fit_is_deterministic_and_savable(scene, tmp_path):
    cfg = _cfg(device="cpu", iterations=6, init_stride=2, seed=3)
    a = fit_splat(scene["rgbs"], scene["depths"], scene["poses"], scene["scene"].K, cfg)
    b = fit_splat(scene["rgbs"], scene["depths"], scene["poses"], scene["scene"].K, cfg)
    for k in a.params:
        np.testing.assert_array_equal(a.params[k], b.params[k])
    np.testing.assert_array_equal(a.history["view"], b.history["view"])
    np.savez(tmp_path / "splat.npz", **a.params, **{f"history_{k}": v for k, v in a.history.items()})
    loaded = np.load(tmp_path / "splat.npz")
    np.testing.assert_array_equal(loaded["means"], a.params["means"])


def test_anisotropic_fit_runs(scene):
    cfg = _cfg(device="cpu", iterations=4, init_stride=3, isotropic=False)
    fit = fit_splat(scene["rgbs"], scene["depths"], scene["poses"], scene["scene"].K, cfg)
    assert fit.params["log_scales"].shape[1] == 3
    assert not np.allclose(fit.params["quats"], [1, 0, 0, 0])  # rotations are optimised


def test_pruning_removes_transparent_gaussians(scene):
    cfg = _cfg(device="cpu", iterations=1, init_stride=2, prune_opacity=0.6)  # init opacity 0.5
    fit = fit_splat(scene["rgbs"][:1], scene["depths"][:1], scene["poses"][:1], scene["scene"].K, cfg)
    assert len(fit.params["means"]) == 0


def test_render_outputs_and_validity(scene):
    sc = scene["scene"]
    cfg = _cfg(device="cpu")
    params = init_gaussians(scene["rgbs"][1], scene["depths"][1], scene["poses"][1], sc.K, stride=1)
    r = render_splat(params, sc.poses[[128, 0]], sc.K, sc.width, sc.height, cfg)
    assert r.rgb.shape == (2, 36, 64, 3) and r.rgb.dtype == np.uint8
    assert r.depth.dtype == np.float32 and r.valid.dtype == bool
    assert np.array_equal(r.valid, r.alpha > cfg.render.valid_alpha)
    assert np.all(r.depth[~r.valid] == 0) and np.all(r.depth[r.valid] > 0)
    # At its own pose the init reproduces the depth image where it is valid. At 64×36 a pixel spans
    # about 1.5 cm of the slanted table and compositing favours the nearer neighbours, hence 3 cm.
    gt = scene["depths"][1]
    both = r.valid[0] & (gt > 0)
    assert both.mean() > 0.9
    assert np.median(np.abs(r.depth[0][both] - gt[both])) < 0.03
    # Elsewhere (view 0, far from view 128) much of the image is not covered by this one view.
    assert r.valid[1].mean() < r.valid[0].mean()


def test_densify_mask_known_answer():
    n = 9
    alpha = np.full((1, n), 0.9)
    depth_acc = np.ones((1, n))
    gt = np.ones((1, n))
    alpha[0, 0] = 0.2  # weak silhouette -> densify
    gt[0, 1] = 0.0  # no GT depth -> never
    alpha[0, 1] = 0.0
    depth_acc[0, 2] = 3.0  # model far behind the GT surface (error 2 > 50 × median 0) -> densify
    depth_acc[0, 3] = 0.2  # model in front of the GT: not a densification cue
    expect = [True, False, True] + [False] * (n - 3)
    assert densify_mask(alpha, depth_acc, gt, _cfg().fit).tolist() == [expect]


def test_bad_inputs_name_the_argument(scene):
    sc, cfg = scene["scene"], _cfg(device="cpu", iterations=1)
    with pytest.raises(ValueError, match="rgbs: expected"):
        fit_splat(scene["rgbs"].astype(np.float32), scene["depths"], scene["poses"], sc.K, cfg)
    with pytest.raises(ValueError, match="depths: expected shape"):
        fit_splat(scene["rgbs"], scene["depths"][:2], scene["poses"], sc.K, cfg)
    with pytest.raises(ValueError, match=r"poses\[1\]"):
        bad = scene["poses"].copy()
        bad[1, :3, :3] *= 2
        fit_splat(scene["rgbs"], scene["depths"], bad, sc.K, cfg)
    with pytest.raises(ValueError, match="depths\\[0\\]: the first view has no valid depth"):
        fit_splat(scene["rgbs"], np.zeros_like(scene["depths"]), scene["poses"], sc.K, cfg)
    with pytest.raises(ValueError, match="K: expected"):
        render_splat(init_gaussians(scene["rgbs"][0], scene["depths"][0], scene["poses"][0], sc.K), sc.poses[:1], np.eye(2), 64, 36, cfg)
    with pytest.raises(ValueError, match="params: missing key"):
        render_splat({"means": np.zeros((1, 3))}, sc.poses[:1], sc.K, 64, 36, cfg)
    with pytest.raises(ValueError, match="gsplat"):
        render_splat(init_gaussians(scene["rgbs"][0], scene["depths"][0], scene["poses"][0], sc.K, stride=8),
                     sc.poses[:1], sc.K, 64, 36, _cfg(device="cpu", backend="gsplat"))


def test_iteration_shares():
    assert iteration_shares(_cfg(iterations=100).fit, 3) == [33, 33, 34]
    assert iteration_shares(_cfg(iterations=100, iterations_first_view=10).fit, 3) == [10, 45, 45]
    assert iteration_shares(_cfg(iterations=100, mapping="joint").fit, 3) == [0, 0, 100]
    assert iteration_shares(_cfg(iterations=7).fit, 1) == [7]


def test_joint_mapping_adds_every_view_before_optimising(scene):
    # prune_big_fraction: at 64x36 a stride-2 footprint exceeds SplaTAM's 0.1 x scene radius
    cfg = _cfg(device="cpu", iterations=3, init_stride=2, mapping="joint", prune_big_fraction=10.0)
    fit = fit_splat(scene["rgbs"], scene["depths"], scene["poses"], scene["scene"].K, cfg)
    assert fit.history["view_start_iteration"].tolist() == [0, 0, 0]
    assert fit.history["num_gaussians"][0] == fit.history["num_added"].sum()


def test_profiles_validate():
    for name in PROFILES:
        build_config(name)


def _adam(params):
    return Adam([{"params": [p], "lr": 0.1, "name": k} for k, p in params.items()], eps=1e-15)


def _grads(n):
    """Known, row-distinct gradients for params a (n, 2) and b (n,); c gets none (as isotropic quats)."""
    g = torch.arange(1.0, 2 * n + 1).reshape(n, 2)
    return {"a": g, "b": -g[:, 0] / 3}


def test_remove_gaussians_slices_params_grads_and_adam_state_together():
    keep = torch.tensor([True, False, True, True, False])
    full = {"a": torch.nn.Parameter(torch.arange(10.0).reshape(5, 2)), "b": torch.nn.Parameter(torch.ones(5)),
            "c": torch.nn.Parameter(torch.zeros(5, 4))}
    kept = {k: torch.nn.Parameter(p.detach()[keep].clone()) for k, p in full.items()}
    opt_full, opt_kept = _adam(full), _adam(kept)
    for step in range(3):
        for params, opt in ((full, opt_full), (kept, opt_kept)):
            for k, g in _grads(5).items():
                params[k].grad = g.clone() if len(params[k]) == 5 else g[keep].clone()
            if step == 1 and params is full:  # prune between backward and step, as the fit does
                old = dict(params)
                remove_gaussians(params, opt, keep)
                assert all(isinstance(p, torch.nn.Parameter) and p.requires_grad for p in params.values())
                assert [g["params"][0] for g in opt.param_groups] == [params[k] for k in ("a", "b", "c")]
                assert not any(p in opt.state for p in old.values())
                torch.testing.assert_close(params["a"].grad, _grads(5)["a"][keep], rtol=0, atol=0)
                assert params["c"].grad is None and params["c"] not in opt.state  # no gradient: no state
                assert int(opt.state[params["a"]]["step"]) == 1
            opt.step()
    # Adam is element-wise: the pruned optimiser continues exactly as one that only ever had the kept rows.
    for k, p in full.items():
        torch.testing.assert_close(p, kept[k], rtol=0, atol=0)
        if k != "c":
            for s in ("exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(opt_full.state[p][s], opt_kept.state[kept[k]][s], rtol=0, atol=0)
    assert full["a"].shape == (3, 2) and full["b"].shape == (3,)


def test_append_gaussians_adds_rows_with_zero_adam_state():
    params = {"a": torch.nn.Parameter(torch.arange(6.0).reshape(3, 2)), "b": torch.nn.Parameter(torch.ones(3)),
              "c": torch.nn.Parameter(torch.zeros(3, 4))}
    opt = _adam(params)
    for k, g in _grads(3).items():
        params[k].grad = g
    opt.step()
    before = {k: (p.detach().clone(), {s: v.clone() for s, v in opt.state[p].items()}) for k, p in params.items()}
    append_gaussians(params, opt, {"a": torch.tensor([[10.0, 11.0]]), "b": torch.tensor([9.0]), "c": torch.ones(1, 4)})
    torch.testing.assert_close(params["a"][:3], before["a"][0], rtol=0, atol=0)
    assert params["a"][3].tolist() == [10.0, 11.0] and params["b"][3].item() == 9.0 and params["c"].shape == (4, 4)
    assert [g["params"][0] for g in opt.param_groups] == [params[k] for k in ("a", "b", "c")]
    assert all(p.grad is None for p in params.values())
    for k in ("a", "b"):
        st = opt.state[params[k]]
        assert int(st["step"]) == 1
        for s in ("exp_avg", "exp_avg_sq"):
            assert st[s].shape == params[k].shape
            torch.testing.assert_close(st[s][:3], before[k][1][s], rtol=0, atol=0)
            assert not st[s][3:].any()  # new rows: zero moments
    # Known answer of the next step for a new row: m = 0.1·g, v = 0.001·g², bias-corrected at step 2,
    # update = −lr · (m / 0.19) / (√(v / 0.001999) + eps).
    g = torch.tensor([[2.0, -4.0]])
    params["a"].grad = torch.cat([torch.zeros(3, 2), g])
    opt.step()
    m, v = 0.1 * g / (1 - 0.9**2), 0.001 * g * g / (1 - 0.999**2)
    torch.testing.assert_close(params["a"][3:], torch.tensor([[10.0, 11.0]]) - 0.1 * m / v.sqrt(), rtol=0, atol=1e-6)


def test_strategy_prunes_on_schedule_and_add_view_resets_adam():
    cfg = _cfg(prune_opacity=0.4, prune_every=5, prune_until=10, prune_big_fraction=10.0)
    strategy = SplaTAMStrategy(cfg.fit, np.full((2, 2), 3.0))
    logits = torch.tensor([0.0, -1.0, 1.0, -2.0])  # opacities 0.5, 0.27, 0.73, 0.12
    params = {"means": torch.nn.Parameter(torch.zeros(4, 3)), "log_scales": torch.nn.Parameter(torch.full((4, 1), -3.0)),
              "opacity_logits": torch.nn.Parameter(logits.clone())}
    opt = _adam(params)
    assert [strategy.step_post_backward(params, opt, i) for i in (1, 7, 11, 15)] == [0, 0, 0, 0]
    assert strategy.step_post_backward(params, opt, 10) == 2
    assert params["opacity_logits"].tolist() == [0.0, 1.0]
    params["means"].grad = torch.ones(2, 3)
    opt.step()
    new = {"means": torch.ones(3, 3), "log_scales": torch.zeros(3, 1), "opacity_logits": torch.zeros(3)}
    masks = []
    empty = (torch.zeros(2, 2, 3), torch.zeros(2, 2), torch.zeros(2, 2))  # silhouette 0: densify wherever GT depth
    n = strategy.add_view(params, opt, lambda p: empty, lambda mask: masks.append(mask) or new, np.array([[1.0, 0], [2, 3]]))
    assert masks[0].tolist() == [[True, False], [True, True]]
    assert n == 3 and params["means"].shape == (5, 3) and params["means"][2:].tolist() == [[1.0] * 3] * 3
    assert len(opt.state) == 0  # a fresh Adam for the new view (SplaTAM)
