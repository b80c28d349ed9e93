"""Image metrics of a render against ground truth, with SplaTAM's definitions (docs/splat.md, Metrics).

* Mask: valid = GT depth > 0. The rendered and GT colour images and the rendered depth are
  multiplied by it (masked pixels count as zero error but stay in the denominators).
* PSNR: per colour channel 20·log10(1 / √MSE_c) over all H·W pixels of the masked images, then the
  mean of the three channel PSNRs (SplaTAM's ``calc_psnr``), dB. A channel with MSE 0 gives +inf.
* MS-SSIM: ``pytorch_msssim.ms_ssim(pred, gt, data_range=1, size_average=True)`` on the masked
  images (11-px Gaussian window, σ 1.5, 5 scales). Five scales need a short side > 160 px; on smaller
  images the number of scales is the largest L with short side > 10·2^(L−1), the first L of the
  standard weights renormalised to sum 1, computed with pytorch_msssim's own per-scale SSIM; the
  scales used are returned as ``ms_ssim_levels``. Below 11 px it is None.
* Depth L1: Σ_valid |rendered − GT| / #valid, m.
* Seen pixels (:func:`seen_mask`, our addition): the GT pixels whose surface point some real view
  observes (it projects inside that view and agrees with its depth). Pixels no real view sees cannot
  be reconstructed by any fit; ``psnr_seen`` / ``depth_l1_seen`` are the same metrics with the mask
  narrowed to the seen pixels (so they measure the fit, the all-pixel figures measure the fit and the
  views' coverage). The mask depends on GT geometry only, never on the render.
* LPIPS: SplaTAM's AlexNet-LPIPS (torchmetrics ``LearnedPerceptualImagePatchSimilarity(net_type="alex",
  normalize=True)``) on the masked images clamped to [0, 1]: :class:`nvsgrasp.splat.lpips.LPIPS`,
  passed in as ``lpips`` (its weights are files the caller reads). None when not passed (no weights)
  or when the image is too small for AlexNet; never approximated.
* Hole fraction (SplaTAM's ``eval_nvs``): a *hole* is a pixel with GT depth that the render leaves
  empty, i.e. whose silhouette is not above the validity threshold (``presence_sil_mask =
  silhouette > sil_thres``, sil_thres 0.5 = ``splat.render.valid_alpha``); ``hole_fraction`` =
  holes / (H·W), all pixels in the denominator. ``eval_nvs`` skips a novel view whose holes exceed
  0.1 % of its pixels (``splat.render.nvs_max_hole_fraction``, applied in
  :func:`nvsgrasp.splat.scoring.score_renders`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

#: pytorch_msssim's default per-scale weights (Wang et al. 2003).
MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
_WIN = 11
_WIN_SIGMA = 1.5


def _as_unit_rgb(img: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"{name}: expected (H, W, 3), got shape {a.shape}")
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{name}: expected uint8 or float in [0, 1], got dtype {a.dtype}")
    return a.astype(np.float64)


def ms_ssim_levels(height: int, width: int) -> int:
    """Scales of MS-SSIM usable at this image size (5 when the short side > 160 px, 0 below 11 px)."""
    side = min(height, width)
    levels = 0
    while levels < len(MS_SSIM_WEIGHTS) and side > (_WIN - 1) * 2**levels:
        levels += 1
    return levels


def ms_ssim(pred: np.ndarray, gt: np.ndarray) -> tuple[float | None, int]:
    """MS-SSIM of two (H, W, 3) float images in [0, 1]; returns (value or None, scales used)."""
    import importlib

    import pytorch_msssim

    # The package's module (its __init__ re-exports a function under the same name ``ssim``).
    _ssim_mod = importlib.import_module("pytorch_msssim.ssim")

    H, W = pred.shape[:2]
    levels = ms_ssim_levels(H, W)
    X = torch.as_tensor(pred, dtype=torch.float64).permute(2, 0, 1)[None]
    Y = torch.as_tensor(gt, dtype=torch.float64).permute(2, 0, 1)[None]
    if levels == len(MS_SSIM_WEIGHTS):
        return float(pytorch_msssim.ms_ssim(X, Y, data_range=1.0, size_average=True)), levels
    if levels == 0:
        return None, 0
    # Fewer scales: the package's per-scale SSIM with the same window, truncated renormalised weights.
    weights = torch.tensor(MS_SSIM_WEIGHTS[:levels], dtype=torch.float64)
    weights = weights / weights.sum()
    win = _ssim_mod._fspecial_gauss_1d(_WIN, _WIN_SIGMA).repeat([3, 1, 1, 1])
    mcs = []
    for i in range(levels):
        ssim_pc, cs = _ssim_mod._ssim(X, Y, data_range=1.0, win=win, size_average=False)
        if i < levels - 1:
            mcs.append(torch.relu(cs))
            pad = [s % 2 for s in X.shape[2:]]
            X = torch.nn.functional.avg_pool2d(X, kernel_size=2, padding=pad)
            Y = torch.nn.functional.avg_pool2d(Y, kernel_size=2, padding=pad)
    vals = torch.stack(mcs + [torch.relu(ssim_pc)], dim=0)
    return float(torch.prod(vals ** weights.view(-1, 1, 1), dim=0).mean()), levels


def seen_mask(
    depth: np.ndarray,
    pose: np.ndarray,
    K: np.ndarray,
    real_depths: np.ndarray,
    real_poses: np.ndarray,
    abs_tol_m: float = 0.005,
    rel_tol: float = 0.02,
) -> np.ndarray:
    """Pixels of a view whose GT surface point is observed by at least one real view.

    A pixel with GT depth is seen when its back-projected point, moved into some real camera, lands
    on a pixel of that view (nearest pixel, GraspNet's convention u = fx·x/z + cx) whose real depth
    agrees with the point's depth within ``max(abs_tol_m, rel_tol · z)`` (not occluded, not off the image).

    Args:
        depth: (H, W) GT depth of the view, m; 0 = none.
        pose: (4, 4) T_scene←cam of the view.
        K: (3, 3) intrinsics shared by all views, px.
        real_depths: (M, H', W') depth of the real views, m.
        real_poses: (M, 4, 4) T_scene←cam of the real views.
        abs_tol_m, rel_tol: depth agreement tolerance.

    Returns:
        (H, W) bool; False where the view has no GT depth.
    """
    from nvsgrasp.geometry import backproject, invert, project, transform_points

    depth = np.asarray(depth)
    real_depths = np.asarray(real_depths)
    if real_depths.ndim != 3 or len(real_depths) != len(real_poses):
        raise ValueError(f"real_depths: expected (M, H, W) with M = len(real_poses) = {len(real_poses)}, "
                         f"got shape {real_depths.shape}")
    pts_cam, pix = backproject(depth, K)
    pts = transform_points(np.asarray(pose, dtype=np.float64), pts_cam.astype(np.float64))
    seen = np.zeros(len(pix), bool)
    Hr, Wr = real_depths.shape[1:]
    for d_r, P_r in zip(real_depths, real_poses):
        uv, z = project(transform_points(invert(P_r), pts), K)
        with np.errstate(invalid="ignore"):
            u = np.floor(uv[:, 0] + 0.5)
            v = np.floor(uv[:, 1] + 0.5)
            inside = (u >= 0) & (u < Wr) & (v >= 0) & (v < Hr) & (z > 0)
        ui, vi = u[inside].astype(np.int64), v[inside].astype(np.int64)
        dr = d_r[vi, ui].astype(np.float64)
        zi = z[inside]
        ok = np.isfinite(dr) & (dr > 0) & (np.abs(dr - zi) <= np.maximum(abs_tol_m, rel_tol * zi))
        seen[np.flatnonzero(inside)[ok]] = True
    out = np.zeros(depth.shape, bool)
    out.reshape(-1)[pix[seen]] = True
    return out


def _checked_images(rgb_pred, rgb_gt, depth_pred, depth_gt) -> tuple[np.ndarray, ...]:
    """(rgb_pred, rgb_gt) as float RGB in [0, 1] and (depth_pred, depth_gt) as float64, shapes checked."""
    p = _as_unit_rgb(rgb_pred, "rgb_pred")
    g = _as_unit_rgb(rgb_gt, "rgb_gt")
    if p.shape != g.shape:
        raise ValueError(f"rgb_pred {p.shape} and rgb_gt {g.shape} differ in shape")
    dp = np.asarray(depth_pred, dtype=np.float64)
    dg = np.asarray(depth_gt, dtype=np.float64)
    for name, d in (("depth_pred", dp), ("depth_gt", dg)):
        if d.shape != p.shape[:2]:
            raise ValueError(f"{name}: expected shape {p.shape[:2]} (the images' H, W), got {d.shape}")
    return p, g, dp, dg


def _same_shape(name: str, a: np.ndarray, like: np.ndarray) -> np.ndarray:
    if a.shape != like.shape:
        raise ValueError(f"{name}: expected shape {like.shape} (the images' H, W), got {a.shape}")
    return a


def image_metrics(
    rgb_pred: np.ndarray,
    depth_pred: np.ndarray,
    rgb_gt: np.ndarray,
    depth_gt: np.ndarray,
    seen: np.ndarray | None = None,
    valid_pred: np.ndarray | None = None,
    lpips: Callable[[np.ndarray, np.ndarray], float | None] | None = None,
    depth_acc: np.ndarray | None = None,
) -> dict[str, float | int | None]:
    """PSNR, MS-SSIM, LPIPS, depth L1 and hole fraction of one rendered view against its ground truth.

    Args:
        rgb_pred, rgb_gt: (H, W, 3) uint8 (or float in [0, 1]) colour images.
        depth_pred, depth_gt: (H, W) depth, m; 0 = none. GT depth > 0 defines the evaluated pixels.
        seen: optional (H, W) bool (:func:`seen_mask`): also report ``psnr_seen``, ``depth_l1_seen``
            (the same definitions with the mask narrowed to seen pixels) and ``seen_fraction`` (share
            of the GT-valid pixels that are seen).
        valid_pred: (H, W) bool, the render's valid pixels (silhouette > ``valid_alpha``,
            ``RenderResult.valid``); default ``depth_pred > 0`` (the render's depth is 0 exactly
            where it is not valid).
        lpips: LPIPS of two (H, W, 3) float images in [0, 1] (``nvsgrasp.splat.lpips.LPIPS.distance``),
            called with the masked images; None = not computed.
        depth_acc: optional (H, W) accumulated depth Σwᵢzᵢ, m (``RenderResult.depth_acc``): the depth
            SplaTAM renders and scores (it does not divide by the silhouette); also report
            ``depth_l1_acc``, its L1 over the GT-valid pixels.

    Returns:
        dict with ``psnr`` (dB), ``ms_ssim`` (None below 11 px), ``ms_ssim_levels`` (scales used),
        ``lpips`` (None without ``lpips``), ``depth_l1`` (m; None if no GT depth),
        ``valid_fraction`` (share of pixels with GT depth) and ``hole_fraction`` (share of all
        pixels with GT depth that the render leaves empty, SplaTAM's ``eval_nvs`` holes).

    Raises:
        ValueError: shapes that do not match or are not images (naming the argument).

    Example:
        >>> m = image_metrics(render.rgb[0], render.depth[0], scene.rgb(126), scene.depth(126))
        >>> sorted(m)
        ['depth_l1', 'hole_fraction', 'lpips', 'ms_ssim', 'ms_ssim_levels', 'psnr', 'valid_fraction']
    """
    p, g, dp, dg = _checked_images(rgb_pred, rgb_gt, depth_pred, depth_gt)
    valid = np.isfinite(dg) & (dg > 0)
    if seen is not None:
        seen = _same_shape("seen", np.asarray(seen, bool), valid)
    rendered = _same_shape("valid_pred", np.nan_to_num(dp) > 0 if valid_pred is None else np.asarray(valid_pred, bool),
                           valid)
    m = valid[..., None].astype(np.float64)
    pm, gm = p * m, g * m
    dpm = np.nan_to_num(dp) * valid
    err = np.abs(dpm - dg * valid)

    def psnr_and_depth_l1(mask: np.ndarray) -> tuple[float, float | None]:
        # SplaTAM's calc_psnr over all H·W pixels of the masked images; depth L1 over the mask.
        mse = (((p - g) * mask[..., None]) ** 2).reshape(-1, 3).mean(axis=0)
        psnr = float(np.mean([math.inf if e == 0 else 20.0 * math.log10(1.0 / math.sqrt(e)) for e in mse]))
        n = int(mask.sum())
        return psnr, (float(err[mask].sum() / n) if n else None)

    psnr, depth_l1 = psnr_and_depth_l1(valid)
    msv, levels = ms_ssim(pm, gm)
    n_valid = int(valid.sum())
    out = {
        "psnr": psnr,
        "ms_ssim": msv,
        "ms_ssim_levels": levels,
        "lpips": None if lpips is None else lpips(np.clip(pm, 0.0, 1.0), np.clip(gm, 0.0, 1.0)),
        "depth_l1": depth_l1,
        "valid_fraction": n_valid / valid.size,
        "hole_fraction": int((valid & ~rendered).sum()) / valid.size,
    }
    if depth_acc is not None:
        da = _same_shape("depth_acc", np.nan_to_num(np.asarray(depth_acc, dtype=np.float64)), valid)
        out["depth_l1_acc"] = float(np.abs(da - dg)[valid].sum() / n_valid) if n_valid else None
    if seen is not None:
        sv = seen & valid
        out["psnr_seen"], out["depth_l1_seen"] = psnr_and_depth_l1(sv)
        out["seen_fraction"] = int(sv.sum()) / n_valid if n_valid else 0.0
    return out
