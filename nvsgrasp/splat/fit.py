"""SplaTAM-style mapping with known poses, no tracking (Keetha et al., CVPR 2024; docs/splat.md, Fit).

.. note::
    Frame by frame, as SplaTAM's mapping loop with every frame a keyframe (``mapping = "joint"``:
    all views are densified in first, then every iteration draws from all views):

    1. View 0: one Gaussian per valid pixel of the ``init_stride`` grid (:func:`init_gaussians`).
    2. Each later view t: :meth:`SplaTAMStrategy.add_view` renders it with the current model and adds
       Gaussians at the grid pixels with GT depth where the silhouette < 0.5 or the model lies
       behind the GT surface by more than 50 × the median depth error, then resets Adam.
    3. That view's share of the iterations: each renders one view drawn uniformly from views 0..t,
       takes :func:`mapping_loss` (0.5·(0.8·L1 + 0.2·(1 − SSIM)) on colour (all pixels) + 1.0·L1 on
       accumulated depth Σwz over pixels with GT depth), backward,
       :meth:`SplaTAMStrategy.step_post_backward` (pruning at iterations 0, 20, ... ≤ ``prune_until``
       of the view's loop: opacity < 0.005 or largest σ > 0.1 × scene radius, scene radius = max
       depth of view 0 / 3), then an Adam step (:func:`make_optimizer`, :mod:`nvsgrasp.splat.adam`: one group
       per parameter, SplaTAM's learning rates × ``lr_scale``, eps 1e-15).

Deterministic under ``cfg.seed`` on the CPU (frame draws come from a seeded generator; the
rasterizer uses no atomics on the CPU).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch
from pytorch_msssim import ssim

from nvsgrasp.config import SplatConfig, SplatFitConfig
from nvsgrasp.geometry import as_pose, invert
from nvsgrasp.splat.adam import Adam
from nvsgrasp.splat.model import PARAM_KEYS, init_gaussians
from nvsgrasp.splat.render import render_view, resolve_backend, resolve_device
from nvsgrasp.splat.strategy import SplaTAMStrategy

#: Adam moments (torch defaults, as SplaTAM).
ADAM_BETAS = (0.9, 0.999)
#: Adam epsilon (SplaTAM mapping).
ADAM_EPS = 1e-15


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


def iteration_shares(cfg: SplatFitConfig, M: int) -> list[int]:
    """Iterations mapped after each of the M views is densified in (``mapping``, ``iterations_first_view``)."""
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


def learning_rates(cfg: SplatFitConfig) -> dict[str, float]:
    """Adam learning rate per parameter: SplaTAM's mapping rates × ``lr_scale`` (opacity logits unscaled)."""
    return {
        "means": cfg.lr_means * cfg.lr_scale,
        "log_scales": cfg.lr_log_scales * cfg.lr_scale,
        "quats": cfg.lr_quats * cfg.lr_scale,
        "opacity_logits": cfg.lr_opacity_logits,
        "colors": cfg.lr_colors * cfg.lr_scale,
    }


def make_optimizer(params: dict[str, torch.Tensor], cfg: SplatFitConfig) -> Adam:
    """SplaTAM's mapping Adam: one parameter group per parameter, named by its key (``group["name"]``)."""
    lrs = learning_rates(cfg)
    groups = [{"params": [p], "lr": lrs[k], "name": k} for k, p in params.items()]
    return Adam(groups, betas=ADAM_BETAS, eps=ADAM_EPS)


def mapping_loss(
    rgb: torch.Tensor, depth_acc: torch.Tensor, gt_rgb: torch.Tensor, gt_depth: torch.Tensor, cfg: SplatFitConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """SplaTAM's mapping loss of one rendered view; returns (total, colour term, depth term).

    Colour over all pixels: (1 − ``ssim_fraction``)·L1 + ``ssim_fraction``·(1 − SSIM); depth: mean
    |Σwz − GT| over the pixels with GT depth > 0 (0 when there are none); total =
    ``weight_color``·colour + ``weight_depth``·depth.

    Args:
        rgb, gt_rgb: (H, W, 3) colour in [0, 1].
        depth_acc: (H, W) accumulated depth Σwz, m.
        gt_depth: (H, W) GT depth, m; 0 = none.
        cfg: the ``weight_*`` and ``ssim_fraction`` settings.
    """
    l1 = (rgb - gt_rgb).abs().mean()
    if cfg.ssim_fraction > 0:
        s = ssim(rgb.permute(2, 0, 1)[None], gt_rgb.permute(2, 0, 1)[None], data_range=1.0)
        loss_c = (1 - cfg.ssim_fraction) * l1 + cfg.ssim_fraction * (1.0 - s)
    else:
        loss_c = l1
    valid = gt_depth > 0
    loss_d = (depth_acc[valid] - gt_depth[valid]).abs().mean() if bool(valid.any()) else depth_acc.sum() * 0
    return cfg.weight_color * loss_c + cfg.weight_depth * loss_d, loss_c, loss_d


class _Views:
    """The M input views on the fit's device: rendering at their cameras and new Gaussians from them."""

    def __init__(self, rgbs, depths, poses, K, cfg: SplatConfig, device: torch.device, backend: str) -> None:
        self.rgbs, self.depths, self.poses, self.K, self.cfg = rgbs, depths, poses, K, cfg
        self.device, self.backend = device, backend
        self.height, self.width = rgbs.shape[1:3]
        self.gt_rgb = [torch.as_tensor(r, device=device).float().div_(255.0) for r in rgbs]
        self.gt_depth = [torch.as_tensor(d, device=device) for d in depths]
        self.T_cam_scene = [torch.as_tensor(invert(P), device=device) for P in poses]
        self.Kt = torch.as_tensor(K)

    def render(self, params: dict[str, torch.Tensor], view: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(rgb, Σwz, alpha) of ``params`` at input view ``view``."""
        return render_view(params, self.T_cam_scene[view], self.Kt, self.width, self.height, self.cfg, self.backend)

    def gaussians(self, view: int, mask: np.ndarray | None = None) -> dict[str, torch.Tensor]:
        """One Gaussian per valid ``init_stride`` grid pixel of ``view`` (where ``mask``), on the device."""
        c = self.cfg.fit
        p = init_gaussians(self.rgbs[view], self.depths[view], self.poses[view], self.K, c.init_stride, mask,
                           c.isotropic, c.init_scale_stride)
        return {k: torch.as_tensor(p[k], device=self.device) for k in PARAM_KEYS}


class _History:
    """``FitResult.history`` being filled, and the callback, whose time is kept out of ``elapsed_s``."""

    def __init__(self, n_iter: int, M: int, t_start: float, callback, callback_every: int) -> None:
        self.arrays = {k: np.zeros(n_iter, dt) for k, dt in [
            ("loss", np.float64), ("loss_color", np.float64), ("loss_depth", np.float64),
            ("num_gaussians", np.int64), ("view", np.int64), ("iter_time_s", np.float64), ("elapsed_s", np.float64),
        ]}
        self.view_start = np.zeros(M, np.int64)
        self.num_added = np.zeros(M, np.int64)
        self.n_iter, self.t_start, self.callback, self.callback_every = n_iter, t_start, callback, callback_every
        self.it = 0  # iterations done
        self.cb_time = 0.0

    def call_back(self, params: dict[str, torch.Tensor]) -> None:
        if self.callback is None:
            return
        t0 = time.perf_counter()
        self.callback(self.it, {k: v.detach().cpu().numpy().copy() for k, v in params.items()})
        self.cb_time += time.perf_counter() - t0

    def record(self, params, view: int, losses: tuple[torch.Tensor, ...], iter_time: float) -> None:
        h, it = self.arrays, self.it
        for key, value in zip(("loss", "loss_color", "loss_depth"), losses):
            h[key][it] = float(value.detach())
        h["num_gaussians"][it] = params["means"].shape[0]
        h["view"][it] = view
        h["iter_time_s"][it] = iter_time
        self.it += 1
        h["elapsed_s"][it] = time.perf_counter() - self.t_start - self.cb_time
        if self.callback_every > 0 and self.it % self.callback_every == 0 and self.it < self.n_iter:
            self.call_back(params)

    def finish(self, params, init_time: float) -> dict[str, np.ndarray]:
        self.call_back(params)
        return {**self.arrays, "view_start_iteration": self.view_start, "num_added": self.num_added,
                "init_time_s": np.array([init_time])}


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
        cfg: the splat config: its rasterizer settings and its ``fit`` section.
        callback: optional ``callback(iterations_done, params)``, called before the first iteration,
            every ``callback_every`` iterations and after the last (for fit-quality curves); its time
            is not counted in ``history['elapsed_s']``.
        callback_every: see ``callback`` (0 = only before and after).

    Returns:
        :class:`FitResult`.

    Raises:
        ValueError: inputs with wrong shapes/dtypes, invalid poses or a first view without depth.

    Example:
        >>> fit = fit_splat(rgbs, depths, poses, scene.K, SplatConfig(fit=SplatFitConfig(iterations=100)))
        >>> fit.params["means"].shape[1], fit.history["loss"].shape
        (3, (100,))
    """
    rgbs, depths, poses, K = _check_inputs(rgbs, depths, poses, K)
    M = len(rgbs)
    device = resolve_device(cfg)
    rng = np.random.default_rng(cfg.fit.seed)
    t_start = time.perf_counter()
    views = _Views(rgbs, depths, poses, K, cfg, device, resolve_backend(cfg, device))
    strategy = SplaTAMStrategy(cfg.fit, depths[0])
    params = {k: torch.nn.Parameter(v) for k, v in views.gaussians(0).items()}
    optimizer = make_optimizer(params, cfg.fit)
    shares = iteration_shares(cfg.fit, M)
    hist = _History(sum(shares), M, t_start, callback, callback_every)
    hist.num_added[0] = params["means"].shape[0]
    init_time = time.perf_counter() - t_start
    hist.call_back(params)
    for t in range(M):
        if t > 0:
            hist.num_added[t] = strategy.add_view(
                params, optimizer, partial(views.render, view=t), partial(views.gaussians, t), depths[t]
            )
        hist.view_start[t] = hist.it
        for i in range(shares[t]):
            t0 = time.perf_counter()
            v = int(rng.integers(0, t + 1))
            rgb, depth_acc, _ = views.render(params, v)
            losses = mapping_loss(rgb, depth_acc, views.gt_rgb[v], views.gt_depth[v], cfg.fit)
            optimizer.zero_grad(set_to_none=True)
            losses[0].backward()
            strategy.step_post_backward(params, optimizer, i)
            optimizer.step()
            hist.record(params, v, losses, time.perf_counter() - t0)
    history = hist.finish(params, init_time)
    out = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in params.items()}
    return FitResult(params=out, history=history)
