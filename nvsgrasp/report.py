"""Dataset report: counts, novel-view contributions, histograms (paper Figs. 3 and 4), reconstruction.

Pure functions on in-memory tables and arrays; the reduce task reads artifacts and writes what
these return (storage owns the paths). Definitions, per scene and post-processing branch:

* counts per set (``real``, ``nvs``, ``real+nvs``): grasps, force-closure (FC) grasps, FC and
  collision-free grasps, objects, covered objects (≥ 1 FC grasp), coverage = covered / objects;
  straight from each eval artifact's summary.parquet.
* contribution of the novel views: ``fc_gain = n_fc(real+nvs) − n_fc(real)`` and
  ``covered_gain = n_covered(real+nvs) − n_covered(real)`` (also the collision-free FC gain).
  The paper's Fig. 3 is the histogram over scenes of the FC gain, Fig. 4 that of the covered-object
  gain, one per branch.
* reconstruction (paper Sec. IV-A): PSNR, MS-SSIM, LPIPS (when available) and depth L1 averaged
  over every scored view, per view kind and over all; also PSNR and depth L1 over the pixels some real
  view observes and the share of such pixels (nvsgrasp.splat.metrics.seen_mask).

Figures are drawn with matplotlib's object API (``Figure``, no pyplot), which is safe in worker
threads and needs no display.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from nvsgrasp.geometry import invert, project, transform_points
from nvsgrasp.grasps import GraspSet

SETS = ("real", "nvs", "real+nvs")
COUNT_COLUMNS = ["n_grasps", "n_fc", "n_fc_collision_free", "n_objects", "n_covered", "coverage"]
METRIC_COLUMNS = ["psnr", "ms_ssim", "lpips", "depth_l1", "psnr_seen", "depth_l1_seen", "seen_fraction"]


@dataclass(frozen=True)
class SceneResult:
    """What the report needs from one finished scene.

    Attributes:
        scene: scene id (folder name).
        summaries: branch -> eval summary table (one row per set, columns set + COUNT_COLUMNS).
        metrics: render metrics table (view_id, kind, METRIC_COLUMNS), may be empty.
    """

    scene: str
    summaries: Mapping[str, pd.DataFrame]
    metrics: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=["view_id", "kind", *METRIC_COLUMNS]))


@dataclass(frozen=True)
class Report:
    """Tables (Parquet-able), figures (PNG bytes, by file name) and the markdown text."""

    tables: dict[str, pd.DataFrame]
    figures: dict[str, bytes]
    markdown: str


# ---------------------------------------------------------------------- tables
_DTYPES = {"scene": "object", "branch": "object", "set": "object", "kind": "object", "coverage": "float64",
           **{m: "float64" for m in METRIC_COLUMNS}}


def _empty(columns: list[str]) -> pd.DataFrame:
    """An empty table with the columns' real dtypes (strings, float64 rates/metrics, int64 counts)."""
    return pd.DataFrame({c: pd.Series(dtype=_DTYPES.get(c, "int64")) for c in columns})


def counts_table(results: Sequence[SceneResult]) -> pd.DataFrame:
    """One row per (scene, branch, set) with the COUNT_COLUMNS, sorted."""
    frames = []
    for r in results:
        for branch, s in r.summaries.items():
            missing = [c for c in ["set", *COUNT_COLUMNS] if c not in s.columns]
            if missing:
                raise ValueError(f"scene {r.scene}, branch {branch}: eval summary lacks column(s) {missing}")
            f = s[["set", *COUNT_COLUMNS]].copy()
            f.insert(0, "branch", branch)
            f.insert(0, "scene", r.scene)
            frames.append(f)
    cols = ["scene", "branch", "set", *COUNT_COLUMNS]
    if not frames:
        return _empty(cols)
    out = pd.concat(frames, ignore_index=True)[cols]
    for c in ("n_grasps", "n_fc", "n_fc_collision_free", "n_objects", "n_covered"):
        out[c] = out[c].astype("int64")
    out["coverage"] = out["coverage"].astype("float64")
    order = {s: i for i, s in enumerate(SETS)}
    return out.sort_values(["scene", "branch", "set"], key=lambda c: c.map(order) if c.name == "set" else c,
                           ignore_index=True)


def contributions_table(counts: pd.DataFrame) -> pd.DataFrame:
    """Per (scene, branch): what adding the novel views changes, real+nvs minus real."""
    cols = ["scene", "branch", "n_fc_real", "n_fc_real_nvs", "fc_gain", "fc_collision_free_gain",
            "n_covered_real", "n_covered_real_nvs", "covered_gain", "n_objects"]
    if counts.empty:
        return _empty(cols)
    wide = counts.pivot_table(index=["scene", "branch"], columns="set",
                              values=["n_fc", "n_fc_collision_free", "n_covered", "n_objects"], aggfunc="first")
    for s in ("real", "real+nvs"):
        if ("n_fc", s) not in wide.columns:
            raise ValueError(f"counts table has no rows for set {s!r}; contributions need sets real and real+nvs")
    out = pd.DataFrame({
        "n_fc_real": wide[("n_fc", "real")], "n_fc_real_nvs": wide[("n_fc", "real+nvs")],
        "fc_gain": wide[("n_fc", "real+nvs")] - wide[("n_fc", "real")],
        "fc_collision_free_gain": wide[("n_fc_collision_free", "real+nvs")] - wide[("n_fc_collision_free", "real")],
        "n_covered_real": wide[("n_covered", "real")], "n_covered_real_nvs": wide[("n_covered", "real+nvs")],
        "covered_gain": wide[("n_covered", "real+nvs")] - wide[("n_covered", "real")],
        "n_objects": wide[("n_objects", "real")],
    }).reset_index()
    for c in cols[2:]:
        out[c] = out[c].astype("int64")
    return out[cols].sort_values(["scene", "branch"], ignore_index=True)


def reconstruction_table(results: Sequence[SceneResult]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per-scene means, dataset means) of the render metrics, by view kind and over all views.

    LPIPS is NaN where it was not computed. Columns: [scene,] kind, n_views, then METRIC_COLUMNS.
    """
    frames = [r.metrics.assign(scene=r.scene) for r in results if len(r.metrics)]
    cols = ["kind", "n_views", *METRIC_COLUMNS]
    if not frames:
        return _empty(["scene", *cols]), _empty(cols)
    m = pd.concat(frames, ignore_index=True)
    m[METRIC_COLUMNS] = m[METRIC_COLUMNS].astype("float64")
    m_all = pd.concat([m, m.assign(kind="all")], ignore_index=True)

    def agg(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
        g = df.groupby(by, sort=True)
        out = g[METRIC_COLUMNS].mean()
        out.insert(0, "n_views", g.size().astype("int64"))
        return out.reset_index()

    return agg(m_all, ["scene", "kind"]), agg(m_all, ["kind"])


# ---------------------------------------------------------------------- figures
def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    return buf.getvalue()


def histogram_png(values: Sequence[int], title: str, xlabel: str) -> bytes:
    """Histogram of integer values over scenes, one bar per integer (as the paper's Figs. 3/4)."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    v = np.asarray(values, dtype=np.int64)
    fig = Figure(figsize=(5.0, 3.2))
    ax = fig.subplots()
    if len(v):
        lo, hi = int(v.min()), int(v.max())
        step = max(1, int(np.ceil((hi - lo + 1) / 40)))  # at most ~40 bars
        edges = np.arange(lo, hi + step + 1, step) - 0.5
        ax.hist(v, bins=edges, color="#3b75af", edgecolor="white")
    else:
        ax.text(0.5, 0.5, "no finished scenes", ha="center", va="center", transform=ax.transAxes)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("scenes")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts of scenes
    fig.tight_layout()
    return _png(fig)


def render_check_png(
    view_ids: Sequence[int], rgb_pred: np.ndarray, rgb_gt: np.ndarray, depth_pred: np.ndarray, depth_gt: np.ndarray,
    seen: np.ndarray | None = None,
) -> bytes:
    """Rendered vs ground-truth colour and depth for a few views: 4 rows (render, GT, depth render, depth GT),
    and a 5th with ``seen``: the GT image with the pixels no real view observes in magenta.

    Args:
        rgb_pred, rgb_gt: (K, H, W, 3) uint8. depth_pred, depth_gt: (K, H, W) float32 m (0 = none).
        seen: optional (K, H, W) bool (nvsgrasp.splat.metrics.seen_mask).
    """
    from matplotlib.figure import Figure

    k = len(view_ids)
    if k == 0:
        raise ValueError("render_check_png: needs at least one view")
    rows = [rgb_pred, rgb_gt, depth_pred, depth_gt]
    labels = ["render", "dataset", "depth render", "depth dataset"]
    if seen is not None:
        unseen = (~np.asarray(seen, bool)) & (np.asarray(depth_gt) > 0)
        rows.append(np.where(unseen[..., None], np.array([255, 0, 255], np.uint8), rgb_gt))
        labels.append("unseen (magenta)")
    fig = Figure(figsize=(2.6 * k, 1.6 * len(rows)))
    axes = np.asarray(fig.subplots(len(rows), k, squeeze=False))
    dmax = float(max(np.max(depth_gt), np.max(depth_pred), 1e-6))
    for j, vid in enumerate(view_ids):
        for i, img in enumerate(row[j] for row in rows):
            ax = axes[i, j]
            ax.imshow(img, cmap=None if img.ndim == 3 else "viridis", vmin=0, vmax=None if img.ndim == 3 else dmax)
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(labels[i], fontsize=8)
        axes[0, j].set_title(f"view {int(vid)}", fontsize=8)
    fig.tight_layout()
    return _png(fig)


def grasps_png(rgb: np.ndarray, K: np.ndarray, T_scene_cam: np.ndarray, grasps: GraspSet, fc: np.ndarray,
               title: str = "") -> bytes:
    """Grasps drawn on a view: jaw line (closing axis, width) and approach stub; green = FC, red = not.

    Args:
        rgb: (H, W, 3) uint8 image of the view. K: (3, 3) intrinsics. T_scene_cam: (4, 4) pose of the view.
        grasps: N grasps in the scene frame. fc: (N,) bool force closure of each grasp.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    h, w = rgb.shape[:2]
    fig = Figure(figsize=(6.4, 6.4 * h / w + 0.4))
    ax = fig.subplots()
    ax.imshow(rgb)
    if len(grasps):
        T_cam_scene = invert(T_scene_cam)
        c = grasps.translation
        half = 0.5 * grasps.width[:, None] * grasps.closing
        ends = np.concatenate([c - half, c + half, c - 0.03 * grasps.approach, c])
        uv, z = project(transform_points(T_cam_scene, ends), K)
        n = len(grasps)
        jaw = np.stack([uv[:n], uv[n:2 * n]], axis=1)
        stub = np.stack([uv[2 * n:3 * n], uv[3 * n:]], axis=1)
        ok = np.isfinite(jaw).all(axis=(1, 2)) & np.isfinite(stub).all(axis=(1, 2))
        colors = np.where(np.asarray(fc, bool)[:, None], [[0.1, 0.85, 0.2, 0.8]], [[0.9, 0.15, 0.1, 0.5]])
        ax.add_collection(LineCollection(jaw[ok], colors=colors[ok], linewidths=1.2))
        ax.add_collection(LineCollection(stub[ok], colors=colors[ok], linewidths=0.6))
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_axis_off()
    ax.set_title(title or f"{len(grasps)} grasps, {int(np.sum(fc))} force-closure", fontsize=9)
    fig.tight_layout()
    return _png(fig)


# ---------------------------------------------------------------------- markdown
def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "–"
    if isinstance(v, (float, np.floating)):
        return f"{v:.3f}"
    return str(v)


def markdown_table(df: pd.DataFrame) -> str:
    """A DataFrame as a GitHub-flavoured markdown table (floats to 3 decimals, NaN as –)."""
    if df.empty:
        return "_(none)_\n"
    head = "| " + " | ".join(map(str, df.columns)) + " |"
    sep = "|" + "|".join("---" for _ in df.columns) + "|"
    rows = ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, sep, *rows]) + "\n"


def build_report(
    results: Sequence[SceneResult],
    failed: Mapping[str, str],
    branches: Sequence[str],
    title: str = "nvsgrasp report",
    meta: Mapping[str, str] | None = None,
    scene_figures: Mapping[str, Sequence[str]] | None = None,
) -> Report:
    """Tables, histogram PNGs and report.md for the finished scenes; failed scenes are named.

    Args:
        results: finished scenes. failed: scene id -> error text.
        branches: post-processing branches, in display order.
        meta: extra lines for the header (dataset, profile, run key).
        scene_figures: scene -> relative names of its visual-check PNGs (linked from the report).
    """
    counts = counts_table(results)
    contrib = contributions_table(counts)
    recon_scene, recon = reconstruction_table(results)
    figures: dict[str, bytes] = {}
    for b in branches:
        cb = contrib[contrib["branch"] == b]
        figures[f"fig3_fc_gain_{b}.png"] = histogram_png(
            cb["fc_gain"].tolist(), f"FC grasps contributed by novel views ({b})", "FC(real+nvs) − FC(real)")
        figures[f"fig4_covered_gain_{b}.png"] = histogram_png(
            cb["covered_gain"].tolist(), f"objects contributed to coverage ({b})",
            "covered(real+nvs) − covered(real)")

    lines = [f"# {title}", ""]
    for k, v in (meta or {}).items():
        lines.append(f"- {k}: `{v}`")
    lines += [f"- scenes finished: {len(results)}; failed: {len(failed)}", ""]
    if failed:
        lines += ["## Failed scenes", ""]
        lines += [f"- `{sid}`: {str(err).splitlines()[0] if err else ''}" for sid, err in sorted(failed.items())]
        lines.append("")
    lines += ["## Novel-view contributions per branch (mean over scenes)", ""]
    if not contrib.empty:
        mean = contrib.groupby("branch", sort=False)[["fc_gain", "fc_collision_free_gain", "covered_gain"]].mean()
        mean = mean.reindex([b for b in branches if b in mean.index]).reset_index()
        lines.append(markdown_table(mean))
    else:
        lines.append("_(no finished scenes)_\n")
    lines += ["## Histograms (paper Figs. 3 and 4)", ""]
    for b in branches:
        lines.append(f"![FC gain, {b}](fig3_fc_gain_{b}.png) ![coverage gain, {b}](fig4_covered_gain_{b}.png)")
    legend = ("psnr, ms_ssim, depth_l1 (m): SplaTAM's definitions over every pixel with GT depth; psnr_seen, "
              "depth_l1_seen: the same over the pixels some real view observes (seen_fraction of them); "
              "no fit can reconstruct the others.")
    lines += ["", "## Reconstruction (paper Sec. IV-A)", "", legend, "", markdown_table(recon)]
    lines += ["## Contributions per scene", "", markdown_table(contrib)]
    lines += ["## Counts per scene, branch and set", "", markdown_table(counts)]
    if scene_figures:
        lines += ["## Visual checks", ""]
        for sid in sorted(scene_figures):
            lines.append(f"- `{sid}`: " + " ".join(f"[{n.rsplit('/', 1)[-1]}]({n})" for n in scene_figures[sid]))
        lines.append("")
    tables = {"counts": counts, "contributions": contrib, "reconstruction": recon,
              "reconstruction_per_scene": recon_scene}
    return Report(tables=tables, figures=figures, markdown="\n".join(lines))
