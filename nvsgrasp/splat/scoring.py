"""Renders scored against the dataset: per-view metrics, seen masks and their summary.

What the render stage stores next to the images (docs/formats.md, render): one metrics row per
view with a dataset image (PSNR, MS-SSIM, LPIPS, depth L1 over all GT pixels, and the same over
the pixels some real view observes), the seen mask of each view, and the means per view kind.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from nvsgrasp.report import METRIC_COLUMNS as RENDER_METRICS  # the metrics table's columns, one home
from nvsgrasp.splat.metrics import image_metrics, seen_mask

#: Metrics averaged per view kind in the summary.
SUMMARY_METRICS = ("psnr", "ms_ssim", "depth_l1", "psnr_seen", "depth_l1_seen")


@dataclass(frozen=True)
class RenderScores:
    """Scores of one scene's renders.

    Attributes:
        metrics: one row per view with a dataset image: view_id (int64), kind, RENDER_METRICS (float64,
            NaN where a metric could not be computed).
        seen: (V, H, W) bool, per rendered view the GT pixels some real view observes (all False for
            views without a dataset image).
        summary: ``mean_<metric>_<kind>`` for SUMMARY_METRICS and the kinds present.
    """

    metrics: pd.DataFrame
    seen: np.ndarray
    summary: dict[str, float]


def _opt_float(v) -> float | None:
    return None if v is None else float(v)


def score_renders(
    rgb: np.ndarray,
    depth: np.ndarray,
    poses: np.ndarray,
    K: np.ndarray,
    views: pd.DataFrame,
    gt_rgb: Callable[[int], np.ndarray],
    gt_depth: Callable[[int], np.ndarray],
) -> RenderScores:
    """Score rendered views against the dataset's images.

    Args:
        rgb, depth: (V, H, W, 3) uint8 and (V, H, W) m renders, in the order of ``views``.
        poses: (V, 4, 4) T_scene←cam of the rendered views. K: (3, 3) intrinsics.
        views: the views table (view_id, kind, has_gt, ...), one row per rendered view.
        gt_rgb, gt_depth: the dataset's colour / depth image of a view id (each image is read once).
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
        m = image_metrics(rgb[k], depth[k], gt_rgb(int(row.view_id)), d, seen=seen[k])
        rows.append({"view_id": int(row.view_id), "kind": row.kind, **{c: _opt_float(m.get(c)) for c in RENDER_METRICS}})
    columns = ["view_id", "kind", *RENDER_METRICS]
    metrics = pd.DataFrame(rows, columns=columns).astype({"view_id": "int64", **{c: "float64" for c in RENDER_METRICS}})
    summary = {f"mean_{c}_{kind}": float(metrics.loc[metrics["kind"] == kind, c].mean())
               for kind in ("real", "novel") for c in SUMMARY_METRICS if (metrics["kind"] == kind).any()}
    return RenderScores(metrics, seen, summary)
