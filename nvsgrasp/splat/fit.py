"""SplaTAM-style mapping with known poses, no tracking (Keetha et al., CVPR 2024; specs.md §6.2–6.6).

.. note::
    Frame by frame, as SplaTAM's mapping loop with every frame a keyframe (``mapping = "joint"``:
    all views are densified in first, then every iteration draws from all views):

    1. View 0: one Gaussian per valid pixel of the ``init_stride`` grid (:func:`init_gaussians`).
    2. Each later view t: render it with the current model and add Gaussians at the grid pixels with
       GT depth where the silhouette < 0.5 or the model lies behind the GT surface by more than
       50 × the median depth error (§6.3).
    3. After each view is added, a fresh Adam (eps 1e-15, SplaTAM's per-parameter learning rates ×
       ``lr_scale``) runs that view's share of the iterations; each iteration renders one view drawn
       uniformly from views 0..t. Loss = 0.5·(0.8·L1 + 0.2·(1 − SSIM)) on colour (all pixels) +
       1.0·L1 on accumulated depth Σwz over pixels with GT depth (§6.5).
    4. Pruning after the backward at iterations 0, 20, ... ≤ ``prune_until`` of each view's loop:
       opacity < 0.005 or largest σ > 0.1 × scene radius, scene radius = max depth of view 0 / 3 (§6.6).

Deterministic under ``cfg.seed`` on the CPU (frame draws come from a seeded generator; the
rasterizer uses no atomics on the CPU).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from pytorch_msssim import ssim

from nvsgrasp.config import SplatConfig
from nvsgrasp.geometry import as_pose, invert
from nvsgrasp.splat.model import PARAM_KEYS, init_gaussians
from nvsgrasp.splat.render import render_view, resolve_backend, resolve_device

#: Adam moments (torch defaults, as SplaTAM).
_BETAS = (0.9, 0.999)
#: Adam epsilon (SplaTAM mapping).
_ADAM_EPS = 1e-15


@dataclass(frozen=True)
class FitResult:
    """A fitted splat.

    Attributes:
        params: parameter dict (see :mod:`nvsgrasp.splat.model`), numpy float32, ``np.savez``-able.
        history: per-iteration arrays (length = iterations): ``loss``, ``loss_color``, ``loss_depth``
            (m), ``num_gaussians``, ``view`` (index into the input views), ``iter_time_s`` and
            ``elapsed_s`` (cumulative fit time, s, excluding callbacks); per-view arrays (length M):
            ``view_start_iteration``, ``num_added``; and ``init_time_s`` (1,).
    """

    params: dict[str, np.ndarray]
    history: dict[str, np.ndarray]


def _check_inputs(rgbs, depths, poses, K) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rgbs = np.asarray(rgbs)
    depths = np.asarray(depths)
    poses = np.asarray(poses, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    if rgbs.ndim != 4 or rgbs.shape[-1] != 3 or rgbs.dtype != np.uint8:
        raise ValueError(f"rgbs: expected (M, H, W, 3) uint8, got {rgbs.dtype} shape {rgbs.shape}")
    M, H, W = rgbs.shape[:3]
    if M < 1:
        raise ValueError("rgbs: need at least one view, got 0")
    if depths.shape != (M, H, W):
        raise ValueError(f"depths: expected shape {(M, H, W)} (matching rgbs), got {depths.shape}")
    if not np.issubdtype(depths.dtype, np.floating):
        raise ValueError(f"depths: expected float metres, got dtype {depths.dtype}")
    if poses.shape != (M, 4, 4):
        raise ValueError(f"poses: expected shape {(M, 4, 4)} T_scene<-cam, got {poses.shape}")
    for i in range(M):
        as_pose(poses[i], name=f"poses[{i}]")
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K: expected (3, 3) intrinsics with positive focal lengths, got {K.tolist()}")
    valid0 = np.isfinite(depths[0]) & (depths[0] > 0)
    if not valid0.any():
        raise ValueError("depths[0]: the first view has no valid depth (all 0 or non-finite)")
    return rgbs, np.nan_to_num(depths.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0), poses, K


def _iteration_shares(cfg: SplatConfig, M: int) -> list[int]:
    total = cfg.iterations
    if M == 1:
        return [total]
    if cfg.mapping == "joint":
        return [0] * (M - 1) + [total]
    first = total // M if cfg.iterations_first_view is None else min(cfg.iterations_first_view, total)
    rest = total - first
    shares = [first] + [rest // (M - 1)] * (M - 1)
    shares[-1] += rest - sum(shares[1:])
    return shares


def _densify_mask(alpha: np.ndarray, depth_acc: np.ndarray, gt: np.ndarray, cfg: SplatConfig) -> np.ndarray:
    """SplaTAM's add_new_gaussians mask (specs.md §6.3), (H, W) bool."""
    has = gt > 0
    err = np.abs(gt - depth_acc) * has
    behind = (depth_acc > gt) & (err > cfg.densify_depth_error_factor * np.median(err))
    return ((alpha < cfg.densify_silhouette) | behind) & has


def fit_splat(
    rgbs: np.ndarray,
    depths: np.ndarray,
    poses: np.ndarray,
    K: np.ndarray,
    cfg: SplatConfig,
    callback: Callable[[int, dict[str, np.ndarray]], None] | None = None,
    callback_every: int = 0,
) -> FitResult:
    """Fit 3D Gaussians to M posed RGB-D views (SplaTAM mapping with known poses).

    Args:
        rgbs: (M, H, W, 3) uint8 colour images.
        depths: (M, H, W) float32 depth, m; 0 = no depth.
        poses: (M, 4, 4) float64 T_scene←cam (OpenCV).
        K: (3, 3) intrinsics, px.
        cfg: splat stage config.
        callback: optional ``callback(iterations_done, params)``, called before the first iteration,
            every ``callback_every`` iterations and after the last (for fit-quality curves); its time
            is not counted in ``history['elapsed_s']``.
        callback_every: see ``callback`` (0 = only before and after).

    Returns:
        :class:`FitResult`.

    Raises:
        ValueError: inputs with wrong shapes/dtypes, invalid poses or a first view without depth.

    Example:
        >>> fit = fit_splat(rgbs, depths, poses, scene.K, SplatConfig(iterations=100))
        >>> fit.params["means"].shape[1], fit.history["loss"].shape
        (3, (100,))
    """
    rgbs, depths, poses, K = _check_inputs(rgbs, depths, poses, K)
    M, H, W = rgbs.shape[:3]
    device = resolve_device(cfg)
    backend = resolve_backend(cfg, device)
    rng = np.random.default_rng(cfg.seed)
    t_start = time.perf_counter()

    gt_rgb = [torch.as_tensor(r, device=device).float().div_(255.0) for r in rgbs]
    gt_depth = [torch.as_tensor(d, device=device) for d in depths]
    gt_valid = [d > 0 for d in gt_depth]
    T_cam_scene = [torch.as_tensor(invert(P), device=device) for P in poses]
    Kt = torch.as_tensor(K)
    scene_radius = float(depths[0].max()) / cfg.scene_radius_depth_ratio
    max_log_scale = math.log(cfg.prune_big_fraction * scene_radius)
    min_logit = math.log(cfg.prune_opacity / (1.0 - cfg.prune_opacity)) if cfg.prune_opacity > 0 else -math.inf

    def init(view: int, mask: np.ndarray | None) -> dict[str, torch.Tensor]:
        p = init_gaussians(
            rgbs[view], depths[view], poses[view], K, cfg.init_stride, mask, cfg.isotropic, cfg.init_scale_stride
        )
        return {k: torch.as_tensor(v, device=device) for k, v in p.items()}

    params = init(0, None)
    lrs = {
        "means": cfg.lr_means * cfg.lr_scale,
        "colors": cfg.lr_colors * cfg.lr_scale,
        "quats": cfg.lr_quats * cfg.lr_scale,
        "opacity_logits": cfg.lr_opacity_logits,
        "log_scales": cfg.lr_log_scales * cfg.lr_scale,
    }
    shares = _iteration_shares(cfg, M)
    n_iter = sum(shares)
    hist = {k: np.zeros(n_iter, dt) for k, dt in [
        ("loss", np.float64), ("loss_color", np.float64), ("loss_depth", np.float64),
        ("num_gaussians", np.int64), ("view", np.int64), ("iter_time_s", np.float64), ("elapsed_s", np.float64),
    ]}
    view_start = np.zeros(M, np.int64)
    num_added = np.zeros(M, np.int64)
    num_added[0] = params["means"].shape[0]
    cb_time = 0.0

    def run_callback(done: int) -> None:
        nonlocal cb_time
        if callback is None:
            return
        t0 = time.perf_counter()
        callback(done, {k: v.detach().cpu().numpy().copy() for k, v in params.items()})
        cb_time += time.perf_counter() - t0

    init_time = time.perf_counter() - t_start
    run_callback(0)
    it = 0
    for t in range(M):
        if t > 0:
            if cfg.densify:
                with torch.no_grad():
                    _, d_acc, a = render_view(params, T_cam_scene[t], Kt, W, H, cfg, backend)
                new = init(t, _densify_mask(a.cpu().numpy(), d_acc.cpu().numpy(), depths[t], cfg))
            else:
                new = init(t, None)  # no silhouette test: the view's whole grid
            num_added[t] = new["means"].shape[0]
            params = {k: torch.cat([params[k].detach(), new[k]]) for k in PARAM_KEYS}
        view_start[t] = it
        params = {k: p.detach().requires_grad_(True) for k, p in params.items()}
        state = {k: (torch.zeros_like(p), torch.zeros_like(p)) for k, p in params.items()}
        step = 0
        for i in range(shares[t]):
            t0 = time.perf_counter()
            v = int(rng.integers(0, t + 1))
            rgb, d_acc, _ = render_view(params, T_cam_scene[v], Kt, W, H, cfg, backend)
            l1 = (rgb - gt_rgb[v]).abs().mean()
            if cfg.ssim_fraction > 0:
                s = ssim(rgb.permute(2, 0, 1)[None], gt_rgb[v].permute(2, 0, 1)[None], data_range=1.0)
                loss_c = (1 - cfg.ssim_fraction) * l1 + cfg.ssim_fraction * (1.0 - s)
            else:
                loss_c = l1
            gv = gt_valid[v]
            loss_d = (d_acc[gv] - gt_depth[v][gv]).abs().mean() if bool(gv.any()) else d_acc.sum() * 0
            loss = cfg.weight_color * loss_c + cfg.weight_depth * loss_d
            for p in params.values():
                p.grad = None
            loss.backward()
            with torch.no_grad():
                if i % cfg.prune_every == 0 and i <= cfg.prune_until:
                    keep = (params["opacity_logits"] >= min_logit) & (
                        params["log_scales"].max(dim=1).values <= max_log_scale
                    )
                    if not bool(keep.all()):
                        grads = {k: None if p.grad is None else p.grad[keep] for k, p in params.items()}
                        params = {k: p.detach()[keep].requires_grad_(True) for k, p in params.items()}
                        for k, p in params.items():
                            p.grad = grads[k]
                        state = {k: (m[keep], s2[keep]) for k, (m, s2) in state.items()}
                step += 1
                bc1 = 1 - _BETAS[0] ** step
                bc2 = 1 - _BETAS[1] ** step
                for k, p in params.items():
                    g = p.grad
                    if g is None:  # quaternions of isotropic Gaussians do not enter the render
                        continue
                    m, s2 = state[k]
                    m.mul_(_BETAS[0]).add_(g, alpha=1 - _BETAS[0])
                    s2.mul_(_BETAS[1]).addcmul_(g, g, value=1 - _BETAS[1])
                    denom = (s2.sqrt() / math.sqrt(bc2)).add_(_ADAM_EPS)
                    p.addcdiv_(m, denom, value=-lrs[k] / bc1)
            dt = time.perf_counter() - t0
            hist["loss"][it] = float(loss.detach())
            hist["loss_color"][it] = float(loss_c.detach())
            hist["loss_depth"][it] = float(loss_d.detach())
            hist["num_gaussians"][it] = params["means"].shape[0]
            hist["view"][it] = v
            hist["iter_time_s"][it] = dt
            it += 1
            hist["elapsed_s"][it - 1] = time.perf_counter() - t_start - cb_time
            if callback is not None and callback_every > 0 and it % callback_every == 0 and it < n_iter:
                run_callback(it)
    run_callback(n_iter)
    hist["view_start_iteration"] = view_start
    hist["num_added"] = num_added
    hist["init_time_s"] = np.array([init_time])
    out = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in params.items()}
    return FitResult(params=out, history=hist)
