"""The report's pictures: the histograms (paper Figs. 3 and 4), rendered vs dataset images, and
per branch the real / novel / real + novel grasps drawn as grippers (nvsgrasp.gripper)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from nvsgrasp.grasps import SETS, GraspSet
from nvsgrasp.report.common import fixed_margins, png


def _integer_histogram(ax, v: np.ndarray) -> None:
    """One bar per integer of ``v`` on ``ax`` (at most ~40 bars: wider ranges group neighbours)."""
    if not len(v):
        ax.text(0.5, 0.5, "no finished scenes", ha="center", va="center", transform=ax.transAxes)
        return
    lo, hi = int(v.min()), int(v.max())
    step = max(1, int(np.ceil((hi - lo + 1) / 40)))
    edges = np.arange(lo, hi + step + 1, step) - 0.5
    ax.hist(v, bins=edges, color="#3b75af", edgecolor="white")
    pad = max(1.0, (6 - (hi - lo)) / 2)  # a narrow range gets room on both sides, so bars read as bars
    ax.set_xlim(lo - pad, hi + pad)


def histogram_png(values: Sequence[int], title: str, xlabel: str) -> bytes:
    """Histogram of integer values over scenes, one bar per integer (as the paper's Figs. 3/4)."""
    return histogram_grid_png({"": values}, title, xlabel)


def histogram_grid_png(panels: Mapping[str, Sequence[int]], title: str, xlabel: str) -> bytes:
    """One quantity's histograms over scenes, one panel per key of ``panels`` (the branches) in a grid
    (a row of up to 3, 2 × 2 for 4), sharing the y axis (scenes); a panel's title is its key and its
    mean (the paper's Figs. 3/4 are one such panel)."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    n = max(1, len(panels))
    ncols = 2 if n == 4 else min(n, 3)
    nrows = -(-n // ncols)
    fig = Figure(figsize=(3.4 * ncols + 0.6 if n > 1 else 5.0, 2.6 * nrows + 0.6))
    grid = fig.subplots(nrows, ncols, sharey=True, squeeze=False)
    # inches: y label and ticks; x label and ticks; the title and a panel title; between panels
    fixed_margins(fig, nrows, ncols, left=0.6, right=0.15, top=0.6, bottom=0.5, wgap=0.2, hgap=0.85)
    axes = grid.ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    for ax, (name, values) in zip(axes, panels.items() or [("", [])], strict=False):
        v = np.asarray(values, dtype=np.int64)
        _integer_histogram(ax, v)
        if name:
            ax.set_title(f"{name} (mean {v.mean():+.1f})" if len(v) else name, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts of scenes
        ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))  # gains are whole numbers
    for ax in grid[:, 0]:
        ax.set_ylabel("scenes")
    fig.suptitle(title, fontsize=10, y=1 - 0.08 / fig.get_figheight(), va="top")
    return png(fig)


#: Novel views shown per scene in the render-vs-dataset check.
CHECK_VIEWS = 3


def shown_views(views: pd.DataFrame) -> tuple[list[int], list[int]]:
    """The views whose dataset images a scene's report shows: (check views, real views).

    Check views: the first :data:`CHECK_VIEWS` novel views with a dataset image (any views with
    one when no novel view has it), drawn rendered vs dataset. Real views: the grasp pictures are
    drawn over the first, the scene's .glb fuses all of them. The render stage stores these views'
    dataset images with its renders, so the report reads no dataset image itself.
    """
    gt = views[views["has_gt"] & (views["kind"] == "novel")]
    if gt.empty:
        gt = views[views["has_gt"]]
    check = gt["view_id"].astype(int).head(CHECK_VIEWS).tolist()
    real = views.loc[views["kind"] == "real", "view_id"].astype(int).tolist()
    return check, real


def render_check_png(
    view_ids: Sequence[int], rgb_pred: np.ndarray, rgb_gt: np.ndarray, depth_pred: np.ndarray, depth_gt: np.ndarray,
    seen: np.ndarray | None = None, kinds: Sequence[str] | None = None,
) -> bytes:
    """Rendered vs ground-truth colour and depth for a few views: 4 rows (render, GT, depth render, depth GT),
    and a 5th with ``seen``: the GT image with the pixels no real view observes in magenta. Depth
    rows share one colour scale over the depths present (a colour bar in metres; black = no depth).

    The cells are one image (a mosaic, white between the cells) drawn in one axes, not one axes per
    cell: the same picture at a fraction of matplotlib's cost.

    Args:
        rgb_pred, rgb_gt: (K, H, W, 3) uint8. depth_pred, depth_gt: (K, H, W) float32 m (0 = none).
        seen: optional (K, H, W) bool (nvsgrasp.splat.metrics.seen_mask).
        kinds: optional view kind per view (``real``, ``novel``), named in each column's title.
    """
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    k = len(view_ids)
    if k == 0:
        raise ValueError("render_check_png: needs at least one view")
    depths = np.concatenate([np.ravel(depth_gt), np.ravel(depth_pred)])
    positive = depths[np.isfinite(depths) & (depths > 0)]
    dmin, dmax = (float(positive.min()), float(positive.max())) if len(positive) else (0.0, 1.0)
    dmax = max(dmax, dmin + 1e-3)
    norm, cmap = Normalize(dmin, dmax), matplotlib.colormaps["viridis"]

    def coloured(depth: np.ndarray) -> np.ndarray:
        d = np.asarray(depth, np.float64)
        rgb = (cmap(norm(np.where(d > 0, d, dmin)))[..., :3] * 255).round().astype(np.uint8)
        rgb[~(d > 0)] = 0  # black = no depth
        return rgb

    rows = [np.asarray(rgb_pred, np.uint8), np.asarray(rgb_gt, np.uint8),
            np.stack([coloured(d) for d in depth_pred]), np.stack([coloured(d) for d in depth_gt])]
    labels = ["render", "dataset", "depth render", "depth dataset"]
    if seen is not None:
        unseen = (~np.asarray(seen, bool)) & (np.asarray(depth_gt) > 0)
        rows.append(np.where(unseen[..., None], np.array([255, 0, 255], np.uint8), rgb_gt))
        labels.append("unseen (magenta)")
    h, w = rows[0].shape[1:3]
    gap = max(2, w // 40)  # pixels between cells
    mosaic = np.full((len(rows) * (h + gap) - gap, k * (w + gap) - gap, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        for j in range(k):
            mosaic[i * (h + gap):i * (h + gap) + h, j * (w + gap):j * (w + gap) + w] = row[j]
    cell_w = 2.4  # inches
    left, right, top, bottom = 0.3, 1.0, 0.3, 0.1
    aw = cell_w * mosaic.shape[1] / w
    ah = aw * mosaic.shape[0] / mosaic.shape[1]
    fig = Figure(figsize=(left + aw + right, top + ah + bottom))
    fw, fh = fig.get_size_inches()
    ax = fig.add_axes((left / fw, bottom / fh, aw / fw, ah / fh))
    ax.imshow(mosaic, aspect="auto")
    ax.set_axis_off()
    for j, vid in enumerate(view_ids):
        ax.text(j * (w + gap) + w / 2, -gap, f"{kinds[j]} view {int(vid)}" if kinds is not None else f"view {int(vid)}",
                ha="center", va="bottom", fontsize=8)
    for i, label in enumerate(labels):
        ax.text(-gap, i * (h + gap) + h / 2, label, rotation=90, ha="right", va="center", fontsize=8)
    y0 = bottom + ah * (1 - (4 * (h + gap) - gap) / mosaic.shape[0])  # the depth rows' span, inches
    y1 = bottom + ah * (1 - 2 * (h + gap) / mosaic.shape[0])
    cax = fig.add_axes(((left + aw + 0.12) / fw, (y0 + 0.05 * (y1 - y0)) / fh, 0.12 / fw, 0.9 * (y1 - y0) / fh))
    cb = fig.colorbar(ScalarMappable(norm, cmap), cax=cax)
    cb.set_label("depth, m (black: none)", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    return png(fig)


@dataclass(frozen=True)
class GraspPanel:
    """One panel of :func:`grasp_sets_png`: a grasp set and its evaluation.

    Attributes:
        label: the panel's name (e.g. ``real``, ``novel``, ``real + novel``).
        grasps: N grasps in the scene frame.
        fc: (N,) bool force closure. collision: (N,) bool or null (not checked) per grasp, or None.
        owner: (N,) int object each grasp is assigned to (-1 = none), or None for the grasps' object_id.
        n_covered, n_objects: covered objects and objects of the scene (the eval summary's), shown
            in the title when given.
    """

    label: str
    grasps: GraspSet
    fc: np.ndarray
    collision: np.ndarray | None = None
    owner: np.ndarray | None = None
    n_covered: int | None = None
    n_objects: int | None = None


#: Panel titles of the three sets.
SET_LABELS = {"real": "real views", "nvs": "novel views", "real+nvs": "real + novel views"}


def grasp_panels(grasps: GraspSet, table: pd.DataFrame, summary: pd.DataFrame | None = None) -> list[GraspPanel]:
    """The panels real | nvs | real+nvs of one branch, from its post-processed grasps and their evaluation.

    Args:
        grasps: a post-* artifact's grasps, with the ``set`` extra column.
        table: its eval table, one row per grasp in the same order (``fc``, ``collision``,
            ``owner_object_id``). summary: its eval summary (n_covered, n_objects per set), optional.
    """
    if "set" not in grasps.extra:
        raise ValueError("grasp_panels: the grasps have no 'set' column (expected a post-processed set)")
    if len(table) != len(grasps):
        raise ValueError(f"grasp_panels: {len(table)} eval rows for {len(grasps)} grasps")
    sets = np.asarray(grasps.extra["set"]).astype(str)
    fc = table["fc"].to_numpy(bool)
    collision = table["collision"].to_numpy(object) if "collision" in table else None
    owner = table["owner_object_id"].to_numpy(np.int64) if "owner_object_id" in table else None
    panels = []
    for s in SETS:
        keep = sets == s
        n_cov = n_obj = None
        if summary is not None:
            row = summary[summary["set"] == s]
            if len(row):
                n_cov, n_obj = int(row["n_covered"].iloc[0]), int(row["n_objects"].iloc[0])
        panels.append(GraspPanel(SET_LABELS[s], grasps.subset(keep), fc[keep],
                                 None if collision is None else collision[keep],
                                 None if owner is None else owner[keep], n_cov, n_obj))
    return panels


def spread_by_object(score: np.ndarray, owner: np.ndarray, k: int) -> np.ndarray:
    """Indices of up to ``k`` grasps taken in turn from each object, best score first.

    Every object's best grasp comes before any object's second best (ties: higher score first),
    so a few drawn grasps show every object that has one.
    """
    score = np.asarray(score, np.float64)
    owner = np.asarray(owner, np.int64)
    order = np.lexsort((-score, owner))  # by object, best first
    rank = np.empty(len(score), np.int64)
    sorted_owner = owner[order]
    starts = np.r_[0, np.flatnonzero(np.diff(sorted_owner)) + 1] if len(score) else np.zeros(0, np.int64)
    group_start = np.repeat(starts, np.diff(np.r_[starts, len(score)]))
    rank[order] = np.arange(len(score)) - group_start
    return np.lexsort((-score, rank))[:k]


#: What the grasp pictures show (report.md's visual checks).
GRASP_PICTURE_LEGEND = (
    "Grasp pictures (`grasps_<branch>.png`): per branch, the grasps of the real views, of the novel views and "
    "of both, as parallel-jaw grippers drawn over the first real view; green = force closure and "
    "collision-free, orange = force closure but the gripper collides, blue = force closure with collision "
    "not checked, red = not force closure.")


#: Grasps drawn per panel of :func:`grasp_sets_png` (the best-scored; more hide each other).
MAX_DRAWN = 60


def _crop_box(uv: np.ndarray, w: int, h: int, margin: float = 0.12, min_frac: float = 0.35) -> tuple[float, ...]:
    """A crop (u0, u1, v0, v1) of the image around the projected points, with the image's aspect ratio."""
    if len(uv) == 0:
        return 0.0, float(w), 0.0, float(h)
    u0, v0 = np.nanmin(uv, axis=0)
    u1, v1 = np.nanmax(uv, axis=0)
    cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
    half_w = max((u1 - u0) * (1 + margin) / 2, (v1 - v0) * (1 + margin) / 2 * w / h, min_frac * w / 2)
    half_w = min(half_w, w / 2)
    half_h = half_w * h / w
    cu = float(np.clip(cu, half_w, w - half_w))
    cv = float(np.clip(cv, half_h, h - half_h))
    return cu - half_w, cu + half_w, cv - half_h, cv + half_h


def _panel_subtitle(p: GraspPanel, cats: np.ndarray, n_drawn: int) -> str:
    """A grasp panel's counts: grasps, FC, collision-free; objects covered and how many are drawn."""
    n, n_fc = len(p.grasps), int(np.sum(p.fc))
    n_free = int(np.sum(cats == "fc_free"))
    lines = [f"{n} grasps, {n_fc} force-closure, {n_free} of them collision-free"]
    extra = []
    if p.n_covered is not None and p.n_objects is not None:
        extra.append(f"{p.n_covered} of {p.n_objects} objects covered")
    if n > n_drawn:
        extra.append(f"{n_drawn} drawn, each object's best in turn")
    return "\n".join(lines + ["; ".join(extra)] if extra else lines)


def _draw_panel(ax, light: np.ndarray, cats: np.ndarray, proj, order: np.ndarray) -> None:
    """One panel: the lightened image and the drawn grippers' polygons in ``order``, shaded by facing."""
    from matplotlib.collections import PolyCollection

    from nvsgrasp.gripper import CATEGORY_COLORS

    ax.imshow(light, interpolation="bilinear")
    ax.set_xticks([])
    ax.set_yticks([])
    if not len(order):
        return
    face = np.array([CATEGORY_COLORS[c] for c in cats], np.float64)[proj.grasp] / 255.0
    face[:, :3] *= (0.45 + 0.55 * proj.shade)[:, None]
    ax.add_collection(PolyCollection(proj.uv[order], facecolors=face[order], edgecolors=face[order],
                                     linewidths=0.4, antialiased=True))


def grasp_sets_png(rgb: np.ndarray, K: np.ndarray, T_scene_cam: np.ndarray, panels: Sequence[GraspPanel],
                   title: str = "", max_drawn: int = MAX_DRAWN) -> bytes:
    """Grasp sets side by side as parallel-jaw grippers over one view (the layout of the paper's Table III).

    Each panel shows the view's image (lightened) and the grippers of up to ``max_drawn`` grasps of
    its set, taken in turn from each object, best score first (:func:`spread_by_object`, so every
    object with a grasp shows one) (nvsgrasp.gripper: two fingers, palm and approach stem at the grasp's width,
    depth and orientation), projected into the view's camera and coloured by outcome: green = force
    closure and collision-free, orange = force closure but colliding, blue = force closure with
    collision not checked, red = not force closure. Grippers are drawn far to near, the not-FC ones
    first, so FC grippers are never hidden by red ones. Every panel shows the same crop of the image:
    the part the drawn grippers fall in. Panel titles count the whole set.

    Args:
        rgb: (H, W, 3) uint8 image of the view. K: (3, 3) intrinsics. T_scene_cam: (4, 4) pose of the view.
        panels: the sets, left to right.
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    from nvsgrasp.gripper import CATEGORIES, CATEGORY_COLORS, CATEGORY_LABELS, grasp_categories
    from nvsgrasp.viz import project_grippers

    if not panels:
        raise ValueError("grasp_sets_png: needs at least one panel")
    h, w = rgb.shape[:2]
    drawn = []
    for p in panels:
        if len(p.fc) != len(p.grasps):
            raise ValueError(f"panel {p.label!r}: {len(p.fc)} fc values for {len(p.grasps)} grasps")
        cats = grasp_categories(p.fc, p.collision)
        owner = p.grasps.object_id if p.owner is None else np.asarray(p.owner, np.int64)
        top = spread_by_object(p.grasps.score, owner, max_drawn)
        proj = project_grippers(p.grasps.subset(top), K, T_scene_cam)
        layer = np.array([CATEGORIES.index(c) for c in cats[top]], dtype=np.int64)[proj.grasp]
        order = np.lexsort((-proj.depth, layer))  # by category layer, then far to near
        drawn.append((p, cats, top, proj, order, layer))
    all_uv = np.concatenate([d[3].uv.reshape(-1, 2) for d in drawn])
    all_uv = all_uv[np.isfinite(all_uv).all(axis=1)]
    u0, u1, v0, v1 = _crop_box(all_uv, w, h)
    panel_w, gap = 4.4, 0.15
    titles = [f"{p.label}\n{_panel_subtitle(p, cats, len(top))}" for p, cats, top, *_ in drawn]
    # inches: the figure's title, the panels' titles (9 pt lines), the legend below
    top_in = (0.3 if title else 0.05) + 0.16 * max(t.count("\n") + 1 for t in titles) + 0.08
    bottom_in = 0.35
    image_h = (panel_w - gap) * (v1 - v0) / (u1 - u0)
    fig = Figure(figsize=(panel_w * len(panels), image_h + top_in + bottom_in))
    axes = np.atleast_1d(fig.subplots(1, len(panels), squeeze=False)[0])
    fixed_margins(fig, 1, len(panels), left=gap / 2, right=gap / 2, top=top_in, bottom=bottom_in, wgap=gap)
    light = (0.55 * np.asarray(rgb, np.float64) + 0.45 * 255).astype(np.uint8)
    present = set()
    for ax, (p, cats, top, proj, order, _), text in zip(axes, drawn, titles):
        _draw_panel(ax, light, cats[top], proj, order)
        present.update(cats.tolist())
        ax.set_title(text, fontsize=9)
        ax.set_xlim(u0, u1)
        ax.set_ylim(v1, v0)
    shown = [c for c in reversed(CATEGORIES) if c != "fc_unchecked" or c in present]
    fig.legend(handles=[Patch(color=np.array(CATEGORY_COLORS[c]) / 255.0, label=CATEGORY_LABELS[c]) for c in shown],
               loc="lower center", ncol=len(shown), fontsize=9, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10, y=1 - 0.05 / fig.get_figheight(), va="top")
    return png(fig)
