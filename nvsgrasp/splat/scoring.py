"""Renders scored against the dataset: per-view metrics, seen masks and their summary.

What the render stage stores next to the images (docs/formats.md, render): one metrics row per
view with a dataset image (PSNR, MS-SSIM, LPIPS, depth L1 over all GT pixels, and the same over
the pixels some real view observes; the hole fraction and whether SplaTAM's ``eval_nvs`` would
keep the view), the seen mask of each view, and the means per view kind.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from nvsgrasp.config import SplatRenderConfig
from nvsgrasp.splat.columns import EXTRA_METRIC_COLUMNS
from nvsgrasp.splat.columns import METRIC_COLUMNS as RENDER_METRICS
from nvsgrasp.splat.lpips import MIN_SIDE as LPIPS_MIN_SIDE
from nvsgrasp.splat.metrics import image_metrics, seen_mask

#: Metrics averaged per view kind in the summary.
SUMMARY_METRICS = ("psnr", "ms_ssim", "lpips", "depth_l1", "depth_l1_acc", "psnr_seen", "depth_l1_seen",
                   "hole_fraction")
#: SplaTAM eval_nvs's rule: a novel view with more holes than this share of its pixels is not scored
#: (the default of ``splat.render.nvs_max_hole_fraction``, one home).
NVS_MAX_HOLE_FRACTION = SplatRenderConfig.model_fields["nvs_max_hole_fraction"].default


@dataclass(frozen=True)
class RenderScores:
    """Scores of one scene's renders.

    Attributes:
        metrics: one row per view with a dataset image: view_id (int64), kind, RENDER_METRICS (float64,
            NaN where a metric could not be computed), then ``hole_fraction`` (float64), ``nvs_eval``
            (bool: a novel view whose hole fraction is at most ``nvs_max_hole_fraction``, the views
            SplaTAM's eval_nvs scores; False for real views) and ``lpips_note`` (why LPIPS is NaN,
            "" where it was computed).
        seen: (V, H, W) bool, per rendered view the GT pixels some real view observes (all False for
            views without a dataset image).
        summary: ``mean_<metric>_<kind>`` for SUMMARY_METRICS and the kinds present (kind ``novel_eval_nvs``:
            the novel views with ``nvs_eval``), finite means only (no LPIPS without weights),
            ``n_novel_eval_nvs`` and ``n_novel_scored``.
    """

    metrics: pd.DataFrame
    seen: np.ndarray
    summary: dict[str, float]


def _opt_float(v) -> float | None:
    return None if v is None else float(v)


def _lpips_note(value, lpips, note: str | None) -> str:
    """Why a view has no LPIPS ("" when it has one), the words after "LPIPS not computed: "."""
    if value is not None:
        return ""
    if lpips is not None:
        return f"images smaller than {LPIPS_MIN_SIDE} px"
    return note or "no LPIPS network given"


def score_renders(
    rgb: np.ndarray,
    depth: np.ndarray,
    poses: np.ndarray,
    K: np.ndarray,
    views: pd.DataFrame,
    gt_rgb: Callable[[int], np.ndarray],
    gt_depth: Callable[[int], np.ndarray],
    valid: np.ndarray | None = None,
    nvs_max_hole_fraction: float = NVS_MAX_HOLE_FRACTION,
    lpips: Callable[[np.ndarray, np.ndarray], float | None] | None = None,
    lpips_note: str | None = None,
    depth_acc: np.ndarray | None = None,
) -> RenderScores:
    """Score rendered views against the dataset's images.

    Args:
        rgb, depth: (V, H, W, 3) uint8 and (V, H, W) m renders, in the order of ``views``.
        poses: (V, 4, 4) T_scene←cam of the rendered views. K: (3, 3) intrinsics.
        views: the views table (view_id, kind, has_gt, ...), one row per rendered view.
        gt_rgb, gt_depth: the dataset's colour / depth image of a view id (each image is read once).
        valid: (V, H, W) bool, the render's valid pixels (``RenderResult.valid``); default depth > 0.
        nvs_max_hole_fraction: eval_nvs's rule (``splat.render.nvs_max_hole_fraction``, SplaTAM 0.1 %).
        lpips: LPIPS of two images (``nvsgrasp.splat.lpips.LPIPS.distance``); None = NaN.
        lpips_note: why ``lpips`` is None (stored per row, the report prints it once).
        depth_acc: (V, H, W) accumulated depth Σwz (``RenderResult.depth_acc``): ``depth_l1_acc`` is
            scored on it, the depth SplaTAM's evaluation scores (NaN without it).
    """
    real = (views["kind"] == "real").to_numpy()
    ids = views["view_id"].to_numpy(np.int64)
    depths = {int(v): gt_depth(int(v)) for v in ids[real | views["has_gt"].to_numpy(bool)]}
    real_depths = np.stack([depths[int(v)] for v in ids[real]])
    rows = []
    seen = np.zeros(depth.shape, bool)
    for k, row in enumerate(views.itertuples(index=False)):
        if not row.has_gt:
            continue
        d = depths[int(row.view_id)]
        seen[k] = seen_mask(d, poses[k], K, real_depths, poses[real])
        m = image_metrics(rgb[k], depth[k], gt_rgb(int(row.view_id)), d, seen=seen[k],
                          valid_pred=None if valid is None else valid[k], lpips=lpips,
                          depth_acc=None if depth_acc is None else depth_acc[k])
        holes = float(m["hole_fraction"])
        rows.append({"view_id": int(row.view_id), "kind": row.kind, **{c: _opt_float(m.get(c)) for c in RENDER_METRICS},
                     "depth_l1_acc": _opt_float(m.get("depth_l1_acc", np.nan)),
                     "hole_fraction": holes, "nvs_eval": row.kind == "novel" and holes <= nvs_max_hole_fraction,
                     "lpips_note": _lpips_note(m["lpips"], lpips, lpips_note)})
    columns = ["view_id", "kind", *RENDER_METRICS, *EXTRA_METRIC_COLUMNS]
    metrics = pd.DataFrame(rows, columns=columns).astype({
        "view_id": "int64", **{c: "float64" for c in RENDER_METRICS}, "depth_l1_acc": "float64",
        "hole_fraction": "float64", "nvs_eval": "bool",
        "lpips_note": "object"})
    groups = {"real": metrics["kind"] == "real", "novel": metrics["kind"] == "novel"}
    groups["novel_eval_nvs"] = groups["novel"] & metrics["nvs_eval"]
    means = {f"mean_{c}_{kind}": float(metrics.loc[sel, c].mean())
             for kind, sel in groups.items() for c in SUMMARY_METRICS if sel.any()}
    summary = {k: v for k, v in means.items() if np.isfinite(v)}  # a manifest holds no NaN
    summary["n_novel_scored"] = int(groups["novel"].sum())
    summary["n_novel_eval_nvs"] = int(groups["novel_eval_nvs"].sum())
    return RenderScores(metrics, seen, summary)
