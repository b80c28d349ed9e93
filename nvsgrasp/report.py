"""Dataset report: counts, novel-view contributions, histograms (paper Figs. 3 and 4), reconstruction.

Pure functions on in-memory tables and arrays; the reduce task reads artifacts and writes what
these return (storage owns the paths). Definitions, per scene and post-processing branch:

* counts per set (``real``, ``nvs``, ``real+nvs``, and ``oracle``, ``real+oracle`` where the run
  has them): grasps, force-closure (FC) grasps, FC and collision-free grasps, objects, covered
  objects (≥ 1 FC grasp), coverage = covered / objects; straight from each eval artifact's
  summary.parquet.
* contribution of the novel views: ``fc_gain = n_fc(real+nvs) − n_fc(real)`` and
  ``covered_gain = n_covered(real+nvs) − n_covered(real)`` (also the collision-free FC gain).
  The paper's Fig. 3 is the histogram over scenes of the FC gain, Fig. 4 that of the covered-object
  gain, one per branch.
* the real-view upper bound (:func:`upper_bound_table`, where the oracle sets exist): what a real
  camera at the novel poses adds, ``fc_gain_oracle = n_fc(real+oracle) − n_fc(real)``, beside what
  the novel views add, and the share of it they recover, ``fc_recovered = fc_gain_nvs /
  fc_gain_oracle`` (NaN when ``fc_gain_oracle ≤ 0``); the same for covered objects.
* reconstruction (paper Sec. IV-A): PSNR, MS-SSIM, LPIPS (when its weights are there) and depth L1
  averaged over every scored view, per view kind, over all, and over the novel views SplaTAM's
  ``eval_nvs`` hole rule keeps; report.md leads with the real views in SplaTAM's units beside the
  paper's numbers (:func:`reconstruction_markdown`); also PSNR and depth L1 over the pixels some real
  view observes and the share of such pixels (nvsgrasp.splat.metrics.seen_mask).
* the answer (:func:`headline`): report.md opens with two sentences, the mean FC grasps and
  covered objects the novel views add and in how many scenes coverage grew.
* visual checks: rendered vs dataset images, and per branch the three sets' grasps as grippers
  (:func:`grasp_sets_png`, nvsgrasp.gripper); :func:`inline_pictures` embeds every picture as a
  data-URI thumbnail for the Prefect UI.

Figures are drawn with matplotlib's object API (``Figure``, no pyplot), which is safe in worker
threads and needs no display.
"""

from __future__ import annotations

import base64
import io
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from nvsgrasp.grasps import SETS, GraspSet, sets_for
from nvsgrasp.splat.columns import METRIC_COLUMNS

COUNT_COLUMNS = ["n_grasps", "n_fc", "n_fc_collision_free", "n_objects", "n_covered", "coverage",
                 "n_covered_collision_free", "n_fc_novel", "n_covered_novel_only", "n_fc_collision_free_novel",
                 "n_covered_collision_free_novel_only"]
#: What novel views add, per (scene, branch), in two readings (docs/evaluate.md, Contributions):
#: by difference, real+nvs minus real, and by provenance, the real+nvs grasps whose view is novel and
#: the objects only they cover; each also counting only collision-free FC grasps.
CONTRIBUTION_READINGS = {
    # reading: (FC grasps added, objects added) columns of the contributions table
    "difference": ("fc_gain", "covered_gain"),
    "difference, collision-free": ("fc_collision_free_gain", "covered_collision_free_gain"),
    "provenance": ("fc_novel", "covered_novel_only"),
    "provenance, collision-free": ("fc_collision_free_novel", "covered_collision_free_novel_only"),
}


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
    """One row per (scene, branch, set) with the COUNT_COLUMNS, sorted by scene, branch and set in
    :func:`nvsgrasp.grasps.sets_for` order (real, nvs, real+nvs, oracle, real+oracle; others last)."""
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
    for c in COUNT_COLUMNS:
        if c != "coverage":
            out[c] = out[c].astype("int64")
    out["coverage"] = out["coverage"].astype("float64")
    order = {s: i for i, s in enumerate(sets_for(True))}  # the paper's three, then the oracle sets
    return out.sort_values(["scene", "branch", "set"], key=lambda c: c.map(order) if c.name == "set" else c,
                           ignore_index=True)


def contributions_table(counts: pd.DataFrame) -> pd.DataFrame:
    """Per (scene, branch): what adding the novel views changes, in both readings of
    :data:`CONTRIBUTION_READINGS` (by difference: real+nvs minus real; by provenance: in real+nvs,
    the FC grasps from novel views and the objects only they cover)."""
    cols = ["scene", "branch", "n_fc_real", "n_fc_real_nvs", "fc_gain", "fc_collision_free_gain",
            "n_covered_real", "n_covered_real_nvs", "covered_gain", "covered_collision_free_gain",
            "fc_novel", "covered_novel_only", "fc_collision_free_novel", "covered_collision_free_novel_only",
            "n_objects"]
    if counts.empty:
        return _empty(cols)
    values = ["n_fc", "n_fc_collision_free", "n_covered", "n_covered_collision_free", "n_objects", "n_fc_novel",
              "n_covered_novel_only", "n_fc_collision_free_novel", "n_covered_collision_free_novel_only"]
    wide = counts.pivot_table(index=["scene", "branch"], columns="set", values=values, aggfunc="first")
    for s in ("real", "real+nvs"):
        if ("n_fc", s) not in wide.columns:
            raise ValueError(f"counts table has no rows for set {s!r}; contributions need sets real and real+nvs")

    def gain(c: str) -> pd.Series:
        return wide[(c, "real+nvs")] - wide[(c, "real")]

    out = pd.DataFrame({
        "n_fc_real": wide[("n_fc", "real")], "n_fc_real_nvs": wide[("n_fc", "real+nvs")],
        "fc_gain": gain("n_fc"), "fc_collision_free_gain": gain("n_fc_collision_free"),
        "n_covered_real": wide[("n_covered", "real")], "n_covered_real_nvs": wide[("n_covered", "real+nvs")],
        "covered_gain": gain("n_covered"), "covered_collision_free_gain": gain("n_covered_collision_free"),
        **{c: wide[(f"n_{c}", "real+nvs")] for c in ("fc_novel", "covered_novel_only", "fc_collision_free_novel",
                                                    "covered_collision_free_novel_only")},
        "n_objects": wide[("n_objects", "real")],
    }).reset_index()
    for c in cols[2:]:
        out[c] = out[c].astype("int64")
    return out[cols].sort_values(["scene", "branch"], ignore_index=True)


#: Columns of :func:`upper_bound_table` (``upper_bound.parquet``); the ``*_recovered`` ones are float64.
UPPER_BOUND_COLUMNS = [
    "scene", "branch", "n_fc_real", "n_fc_real_nvs", "n_fc_real_oracle", "fc_gain_nvs", "fc_gain_oracle",
    "fc_recovered", "n_covered_real", "n_covered_real_nvs", "n_covered_real_oracle", "covered_gain_nvs",
    "covered_gain_oracle", "covered_recovered", "n_objects",
]
#: Columns of :func:`upper_bound_means`.
UPPER_BOUND_MEAN_COLUMNS = ["branch", "n_scenes", "fc_gain_nvs", "fc_gain_oracle", "fc_recovered",
                            "covered_gain_nvs", "covered_gain_oracle", "covered_recovered"]


def recovered_fraction(gain_nvs, gain_oracle):
    """``gain_nvs / gain_oracle`` where ``gain_oracle > 0``, else NaN (scalars or arrays, float64).

    Not clipped: below 0 the novel views cost what a real camera there adds (NMS can displace
    grasps), above 1 they add more than it does.
    """
    nvs = np.asarray(gain_nvs, dtype=np.float64)
    ora = np.asarray(gain_oracle, dtype=np.float64)
    out = np.divide(nvs, ora, out=np.full(np.broadcast(nvs, ora).shape, np.nan), where=ora > 0)
    return float(out) if out.ndim == 0 else out


def upper_bound_table(counts: pd.DataFrame) -> pd.DataFrame:
    """Per (scene, branch) with a ``real+oracle`` set: the novel views' gain beside the real-view upper bound's.

    ``fc_gain_nvs = n_fc(real+nvs) − n_fc(real)``, ``fc_gain_oracle = n_fc(real+oracle) − n_fc(real)``
    (a real camera at the novel poses: the dataset's images there), ``fc_recovered = fc_gain_nvs /
    fc_gain_oracle``, NaN when ``fc_gain_oracle ≤ 0`` (:func:`recovered_fraction`); the same for
    covered objects. (scene, branch) pairs without a ``real+oracle`` row are left out, so a run
    without the oracle sets gives an empty table (docs/evaluate.md, The real-view upper bound).

    Raises:
        ValueError: a (scene, branch) has ``real+oracle`` but no ``real`` or ``real+nvs`` row.
    """
    if counts.empty or not (counts["set"] == "real+oracle").any():
        return _empty(UPPER_BOUND_COLUMNS).astype({"fc_recovered": "float64", "covered_recovered": "float64"})
    keys = counts.loc[counts["set"] == "real+oracle", ["scene", "branch"]].drop_duplicates()
    sub = counts.merge(keys, on=["scene", "branch"])
    sub = sub[sub["set"].isin(["real", "real+nvs", "real+oracle"])]
    wide = sub.pivot(index=["scene", "branch"], columns="set", values=["n_fc", "n_covered", "n_objects"])
    for s in ("real", "real+nvs"):
        lacking = wide.index[wide[("n_fc", s)].isna()] if ("n_fc", s) in wide.columns else wide.index
        if len(lacking):
            scene, branch = lacking[0]
            raise ValueError(f"scene {scene}, branch {branch}: counts have set 'real+oracle' but no {s!r}; "
                             "the upper bound needs sets real, real+nvs and real+oracle")

    def col(c: str, s: str) -> np.ndarray:
        return wide[(c, s)].to_numpy(np.int64)

    out = pd.DataFrame({"n_fc_real": col("n_fc", "real"), "n_fc_real_nvs": col("n_fc", "real+nvs"),
                        "n_fc_real_oracle": col("n_fc", "real+oracle")}, index=wide.index)
    out["fc_gain_nvs"] = out["n_fc_real_nvs"] - out["n_fc_real"]
    out["fc_gain_oracle"] = out["n_fc_real_oracle"] - out["n_fc_real"]
    out["fc_recovered"] = recovered_fraction(out["fc_gain_nvs"], out["fc_gain_oracle"])
    out["n_covered_real"] = col("n_covered", "real")
    out["n_covered_real_nvs"] = col("n_covered", "real+nvs")
    out["n_covered_real_oracle"] = col("n_covered", "real+oracle")
    out["covered_gain_nvs"] = out["n_covered_real_nvs"] - out["n_covered_real"]
    out["covered_gain_oracle"] = out["n_covered_real_oracle"] - out["n_covered_real"]
    out["covered_recovered"] = recovered_fraction(out["covered_gain_nvs"], out["covered_gain_oracle"])
    out["n_objects"] = col("n_objects", "real")
    return out.reset_index()[UPPER_BOUND_COLUMNS].sort_values(["scene", "branch"], ignore_index=True)


def upper_bound_means(upper: pd.DataFrame, branches: Sequence[str] | None = None) -> pd.DataFrame:
    """Dataset means of :func:`upper_bound_table` per branch (in ``branches`` order when given).

    ``fc_gain_nvs``, ``fc_gain_oracle`` (and the covered twins) are means over the scenes;
    ``fc_recovered`` is the ratio of those means, ``mean fc_gain_nvs / mean fc_gain_oracle``, NaN
    when the mean oracle gain is ≤ 0 (a ratio of means, so scenes where a real camera adds little
    do not dominate it; the per-scene fractions are in the per-scene table).
    """
    if upper.empty:
        return _empty(UPPER_BOUND_MEAN_COLUMNS).astype(
            {c: "float64" for c in UPPER_BOUND_MEAN_COLUMNS if c not in ("branch", "n_scenes")})
    gains = ["fc_gain_nvs", "fc_gain_oracle", "covered_gain_nvs", "covered_gain_oracle"]
    g = upper.groupby("branch", sort=True)
    out = g[gains].mean().astype("float64")
    out.insert(0, "n_scenes", g.size().astype("int64"))
    out["fc_recovered"] = recovered_fraction(out["fc_gain_nvs"], out["fc_gain_oracle"])
    out["covered_recovered"] = recovered_fraction(out["covered_gain_nvs"], out["covered_gain_oracle"])
    if branches is not None:
        out = out.reindex([b for b in branches if b in out.index] + [b for b in out.index if b not in branches])
    return out.reset_index()[UPPER_BOUND_MEAN_COLUMNS]


def reconstruction_table(results: Sequence[SceneResult]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per-scene means, dataset means) of the render metrics, by view kind and over all views.

    Rows (``kind``): ``all``, ``novel``, ``novel_eval_nvs`` (the novel views SplaTAM's ``eval_nvs``
    keeps, ``nvs_eval``; absent when no metrics table has that column) and ``real``. LPIPS is NaN
    where it was not computed; ``depth_l1_acc`` (the accumulated depth Σwz's L1, SplaTAM's) and
    ``hole_fraction`` NaN where the metrics table predates them. Columns: [scene,] kind, n_views, then
    METRIC_COLUMNS, depth_l1_acc and hole_fraction; SI units (depth in m).
    """
    frames = [r.metrics.assign(scene=r.scene) for r in results if len(r.metrics)]
    metrics = [*METRIC_COLUMNS, "depth_l1_acc", "hole_fraction"]
    cols = ["kind", "n_views", *metrics]
    if not frames:
        return (_empty(["scene", *cols]).astype({"depth_l1_acc": "float64", "hole_fraction": "float64"}),
                _empty(cols).astype({"depth_l1_acc": "float64", "hole_fraction": "float64"}))
    m = pd.concat(frames, ignore_index=True)
    m = m.reindex(columns=[*m.columns, *(c for c in metrics if c not in m.columns)])
    m[metrics] = m[metrics].astype("float64")
    parts = [m, m.assign(kind="all")]
    if "nvs_eval" in m.columns:
        keep = (m["kind"] == "novel") & m["nvs_eval"].astype("boolean").fillna(False).to_numpy(bool)
        parts.append(m[keep].assign(kind="novel_eval_nvs"))
    m_all = pd.concat(parts, ignore_index=True)

    def agg(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
        g = df.groupby(by, sort=True)
        out = g[metrics].mean()
        out.insert(0, "n_views", g.size().astype("int64"))
        return out.reset_index()

    return agg(m_all, ["scene", "kind"]), agg(m_all, ["kind"])


#: The paper's reconstruction figures (Sec. IV-A, mean over 190 GraspNet scenes): PSNR dB, MS-SSIM,
#: LPIPS, depth L1 read as cm (SplaTAM prints its metres × 100 as "cm"; docs/splat.md, Metrics).
PAPER_RECONSTRUCTION = {"psnr": 30.608, "ms_ssim": 0.984, "lpips": 0.053, "depth_l1_cm": 0.105}


def reconstruction_markdown(results: Sequence[SceneResult], recon: pd.DataFrame) -> list[str]:
    """The report's reconstruction section: SplaTAM's terms first, then this project's extras.

    1. The real views (SplaTAM ``eval`` scores the mapped frames) beside the paper's four numbers,
       in SplaTAM's units (depth L1 in cm = 100 × m), then the novel views over all their pixels,
       then the novel views ``eval_nvs``'s hole rule keeps ("k of N novel views survive").
    2. "LPIPS not computed: <why>" once, when some view has no LPIPS (the render stage's ``lpips_note``).
    3. The seen-pixel figures (our extra), then every mean in SI units (the reconstruction table).
    """
    lines = ["## Reconstruction (paper Sec. IV-A)", ""]
    if recon.empty:
        return [*lines, "_(no scored views)_", ""]
    by = recon.set_index("kind")
    n_novel = int(by.loc["novel", "n_views"]) if "novel" in by.index else 0
    rows = [{"views": "paper (SplaTAM's eval, 190 GraspNet scenes)", "n_views": "–",
             **PAPER_RECONSTRUCTION}]
    labels = {"real": "real views (SplaTAM `eval`: the mapped frames)", "novel": "novel views, all",
              "novel_eval_nvs": "novel views `eval_nvs` keeps (hole rule)"}
    for kind, label in labels.items():
        if kind in by.index:
            r = by.loc[kind]
            rows.append({"views": label, "n_views": int(r["n_views"]), "psnr": r["psnr"], "ms_ssim": r["ms_ssim"],
                         "lpips": r["lpips"], "depth_l1_cm": 100.0 * r["depth_l1_acc"],
                         "expected_cm": 100.0 * r["depth_l1"]})
    lead = pd.DataFrame(rows).rename(columns={"psnr": "PSNR dB", "ms_ssim": "MS-SSIM", "lpips": "LPIPS",
                                              "depth_l1_cm": "depth L1 cm",
                                              "expected_cm": "depth L1 cm, expected depth"})
    terms = ("In SplaTAM's terms (its `utils/eval_helpers.py`): PSNR and MS-SSIM on the images masked by "
             "valid GT depth, PSNR over all H·W pixels; LPIPS (AlexNet) on the same masked images; depth L1 "
             "over the pixels with GT depth of the depth SplaTAM renders, the accumulated Σwᵢzᵢ, in cm = 100 × "
             "the stored metres (SplaTAM stores metres and prints them × 100 as cm, so the paper's 0.105 reads as "
             "cm, about 1 mm). The last column scores the expected depth Σwᵢzᵢ / Σwᵢ instead, the depth the "
             "detector is given.")
    lines += [terms, "", markdown_table(lead)]
    if "novel" in by.index:
        k = int(by.loc["novel_eval_nvs", "n_views"]) if "novel_eval_nvs" in by.index else 0
        holes = by.loc["novel", "hole_fraction"]
        rule = (f"{k} of {n_novel} novel views survive `eval_nvs`'s hole rule (SplaTAM skips a novel view when "
                "more than 0.1 % of its pixels are holes, pixels with GT depth the render leaves empty; "
                "`splat.render.nvs_max_hole_fraction`)")
        if np.isfinite(holes):
            rule += f"; the novel views' mean hole fraction is {100 * holes:.3f} %"
        lines += [rule + ".", ""]
    notes: list[str] = []
    for r in results:
        if "lpips_note" in r.metrics.columns:
            notes += [str(n) for n in r.metrics["lpips_note"].dropna() if str(n)]
    if notes:
        lines += [f"LPIPS not computed: {'; '.join(dict.fromkeys(notes))}.", ""]
    elif recon["lpips"].isna().all():
        lines += ["LPIPS not computed (these render artifacts do not record why).", ""]
    seen = recon[["kind", "n_views", "psnr_seen", "depth_l1_seen", "seen_fraction"]].assign(
        depth_l1_seen=lambda d: 100.0 * d["depth_l1_seen"]).rename(
        columns={"psnr_seen": "PSNR seen dB", "depth_l1_seen": "depth L1 seen cm", "seen_fraction": "seen fraction"})
    extra = ("Seen pixels (this project's own extra, not SplaTAM's): the same PSNR and depth L1 with the mask "
             "narrowed to the GT pixels some real view observes (`seen_fraction` of them); no fit can "
             "reconstruct the others.")
    lines += [extra, "", markdown_table(seen),
              "Every mean, SI units (depth in m; `reconstruction.parquet`):", "", markdown_table(recon)]
    return lines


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
        pad = max(1.0, (6 - (hi - lo)) / 2)  # a narrow range gets room on both sides, so bars read as bars
        ax.set_xlim(lo - pad, hi + pad)
    else:
        ax.text(0.5, 0.5, "no finished scenes", ha="center", va="center", transform=ax.transAxes)
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("scenes")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))  # counts of scenes
    ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))  # gains are whole numbers
    fig.tight_layout()
    return _png(fig)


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
    seen: np.ndarray | None = None,
) -> bytes:
    """Rendered vs ground-truth colour and depth for a few views: 4 rows (render, GT, depth render, depth GT),
    and a 5th with ``seen``: the GT image with the pixels no real view observes in magenta. Depth
    rows share one colour scale over the depths present (a colour bar in metres; black = no depth).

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
    import matplotlib

    fig = Figure(figsize=(2.6 * k + 0.6, 1.6 * len(rows)), layout="constrained")
    axes = np.asarray(fig.subplots(len(rows), k, squeeze=False))
    depths = np.concatenate([np.ravel(depth_gt), np.ravel(depth_pred)])
    positive = depths[np.isfinite(depths) & (depths > 0)]
    dmin, dmax = (float(positive.min()), float(positive.max())) if len(positive) else (0.0, 1.0)
    dmax = max(dmax, dmin + 1e-3)
    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="black")  # black = no depth
    depth_im = None
    for j, vid in enumerate(view_ids):
        for i, img in enumerate(row[j] for row in rows):
            ax = axes[i, j]
            if img.ndim == 3:
                ax.imshow(img)
            else:
                depth_im = ax.imshow(np.ma.masked_where(~(img > 0), img), cmap=cmap, vmin=dmin, vmax=dmax)
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(labels[i], fontsize=8)
        axes[0, j].set_title(f"view {int(vid)}", fontsize=8)
    if depth_im is not None:
        cb = fig.colorbar(depth_im, ax=axes[2:4, :].ravel().tolist(), shrink=0.9, pad=0.02)
        cb.set_label("depth, m (black: none)", fontsize=8)
        cb.ax.tick_params(labelsize=7)
    return _png(fig)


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
    from matplotlib.collections import PolyCollection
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
    panel_w = 4.4
    fig = Figure(figsize=(panel_w * len(panels), panel_w * (v1 - v0) / (u1 - u0) + 1.15))
    axes = np.atleast_1d(fig.subplots(1, len(panels), squeeze=False)[0])
    light = (0.55 * np.asarray(rgb, np.float64) + 0.45 * 255).astype(np.uint8)
    present = set()
    for ax, (p, cats, top, proj, order, layer) in zip(axes, drawn):
        ax.imshow(light, interpolation="bilinear")
        if len(order):
            base = np.array([CATEGORY_COLORS[c] for c in cats[top]], np.float64)[proj.grasp] / 255.0
            face = base.copy()
            face[:, :3] *= (0.45 + 0.55 * proj.shade)[:, None]
            ax.add_collection(PolyCollection(proj.uv[order], facecolors=face[order], edgecolors=face[order],
                                             linewidths=0.4, antialiased=True))
        present.update(cats.tolist())
        n, n_fc = len(p.grasps), int(np.sum(p.fc))
        n_free = int(np.sum(cats == "fc_free"))
        lines = [f"{n} grasps, {n_fc} force-closure, {n_free} of them collision-free"]
        extra = []
        if p.n_covered is not None and p.n_objects is not None:
            extra.append(f"{p.n_covered} of {p.n_objects} objects covered")
        if n > len(top):
            extra.append(f"{len(top)} drawn, each object's best in turn")
        sub = "\n".join(lines + ["; ".join(extra)] if extra else lines)
        ax.set_title(f"{p.label}\n{sub}", fontsize=9)
        ax.set_xlim(u0, u1)
        ax.set_ylim(v1, v0)
        ax.set_xticks([])
        ax.set_yticks([])
    shown = [c for c in reversed(CATEGORIES) if c != "fc_unchecked" or c in present]
    fig.legend(handles=[Patch(color=np.array(CATEGORY_COLORS[c]) / 255.0, label=CATEGORY_LABELS[c]) for c in shown],
               loc="lower center", ncol=len(shown), fontsize=9, frameon=False)
    top_frac = 1.0
    if title:
        fig.suptitle(title, fontsize=10, y=0.995)
        top_frac = 1 - 0.3 / fig.get_figheight()
    fig.tight_layout(rect=(0, 0.3 / fig.get_figheight(), 1, top_frac))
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


def _n_scenes(n: int) -> str:
    return f"{n} scene" if n == 1 else f"{n} scenes"


def headline(counts: pd.DataFrame, branches: Sequence[str], primary: str = "nms") -> str:
    """The answer in two sentences, from the counts table (real+nvs vs real, per scene, then the mean).

    First sentence: mean force-closure grasps and mean covered objects the novel views add, for
    ``primary`` (or the first branch when it is absent) and, in brackets, the other branches.
    Second: in how many scenes coverage grew (covered objects of real+nvs > those of real).
    """
    contrib = contributions_table(counts)
    shown = [b for b in branches if b in set(contrib["branch"])]
    if not shown:
        return ("No scene finished, so the novel views' contribution could not be measured. "
                "Coverage grew in none of the scenes, as none has results.")
    main = primary if primary in shown else shown[0]
    rest = [b for b in shown if b != main]
    g = contrib.groupby("branch")
    fc, cov = g["fc_gain"].mean(), g["covered_gain"].mean()
    grew, n = (contrib["covered_gain"] > 0).groupby(contrib["branch"]).sum(), g.size()
    others = "; ".join(f"{b}: {fc[b]:+.1f} and {cov[b]:+.1f}" for b in rest)
    first = (f"Over {_n_scenes(int(n[main]))}, adding the novel views to the real ones (real+nvs vs real) adds "
             f"on average {fc[main]:+.1f} force-closure grasps and {cov[main]:+.1f} covered objects per scene "
             f"with the {main} branch" + (f" ({others})" if others else "") + ".")
    others = "; ".join(f"{b}: {int(grew[b])} of {int(n[b])}" for b in rest)
    second = (f"Coverage grew in {int(grew[main])} of {_n_scenes(int(n[main]))} with {main}"
              + (f" ({others})" if others else "") + ".")
    return f"{first} {second}"


def data_uri(png: bytes) -> str:
    """PNG bytes as a ``data:image/png;base64,...`` URI (Prefect's UI shows such images in markdown)."""
    return "data:image/png;base64," + base64.b64encode(png).decode()


def thumbnail_png(png: bytes, max_width: int = 800) -> bytes:
    """The picture at most ``max_width`` px wide as a 256-colour PNG, or the input when that is not smaller.

    Pictures wider than ``max_width`` are downscaled (Lanczos); colours are reduced with PIL's
    fast-octree quantizer, which keeps small areas of a distinct colour (the legend's patches).
    Bytes that do not decode as an image are returned unchanged.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        img = Image.open(io.BytesIO(png))
        img.load()
    except (UnidentifiedImageError, OSError, ValueError):
        return png
    img = img.convert("RGB")
    resized = img.width > max_width
    if resized:
        img = img.resize((max_width, max(1, round(img.height * max_width / img.width))), Image.Resampling.LANCZOS)
    buf = io.BytesIO()
    img.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(buf, format="PNG", optimize=True)
    out = buf.getvalue()
    return out if resized or len(out) < len(png) else png


_PICTURE = re.compile(r"!?\[([^\]]*)\]\(([^()\s]+\.png)\)")
_FILE_LINK = re.compile(r"(?<!!)\[([^\]]*)\]\(([^()\s:]+\.glb)\)")


def inline_pictures(markdown: str, pictures: Mapping[str, bytes], max_width: int = 800) -> str:
    """Markdown with every link or image to one of ``pictures`` (by relative name) embedded as a data URI.

    Both ``[text](name.png)`` and ``![text](name.png)`` become ``![text](data:image/png;base64,...)``
    of a thumbnail at most ``max_width`` px wide (:func:`thumbnail_png`); links to other files stay.
    This is the report as the Prefect UI shows it: the UI has no file server for relative links, so
    links to the report's 3D scenes (``.glb``) become their names in the report folder, as code.
    """
    cache: dict[str, str] = {}

    def sub(m: re.Match) -> str:
        name = m.group(2)
        if name not in pictures:
            return m.group(0)
        if name not in cache:
            cache[name] = data_uri(thumbnail_png(pictures[name], max_width))
        return f"![{m.group(1)}]({cache[name]})"

    embedded = _PICTURE.sub(sub, markdown)
    return _FILE_LINK.sub(lambda m: f"`{m.group(2)}` (in the run's report folder)", embedded)


def _picture_title(name: str) -> str:
    """Alt text of a visual check from its file name (``scenes/0000/grasps_nms.png`` -> ``grasps nms``)."""
    return name.rsplit("/", 1)[-1].removesuffix(".png").replace("_", " ")


#: The histograms per branch: (file stem, contributions column, title, x label); the paper's Figs. 3
#: and 4 are the difference reading (docs/evaluate.md, Contributions).
HISTOGRAMS = (
    ("fig3_fc_gain", "fc_gain", "FC grasps added by novel views, by difference", "FC(real+nvs) − FC(real)"),
    ("fig3_fc_novel", "fc_novel", "FC grasps added by novel views, by provenance",
     "FC grasps of real+nvs from novel views"),
    ("fig4_covered_gain", "covered_gain", "objects added to coverage, by difference",
     "covered(real+nvs) − covered(real)"),
    ("fig4_covered_novel_only", "covered_novel_only", "objects added to coverage, by provenance",
     "objects of real+nvs covered only by novel-view grasps"),
)
CONTRIBUTION_LEGEND = (
    "Two readings of \"contributed by the novel views\" (docs/evaluate.md, Contributions). *By difference* "
    "(the paper's histograms): real+nvs minus real, `fc_gain`, `covered_gain`; after NMS or clustering a novel "
    "grasp can displace a real one, so it can be negative. *By provenance*: in real+nvs, the FC grasps detected "
    "in a novel view (`fc_novel`) and the objects only novel-view grasps cover (`covered_novel_only`); never "
    "negative. `*_collision_free_*`: the same counting only FC grasps whose gripper is collision-free.")


def _cell(row: pd.Series) -> str:
    return (f"{row.fc_added_mean:+.1f} ({row.fc_added_positive:.0%}) / {row.objects_added_mean:+.2f} "
            f"({row.objects_added_positive:.0%}) {'✓' if row.holds else '✗'}")


UPPER_BOUND_LEGEND = (
    "G_oracle: the grasps detected on the dataset's own images at the novel viewpoints (only where the "
    "novel viewpoints are dataset views), the same detector one view at a time; G_real is detected on the "
    "splat's renders of the real views, so real+oracle is the real views' renders plus real images at the "
    "novel poses. `fc_gain_oracle = FC(real+oracle) − FC(real)` is what a real camera at those poses adds, "
    "`fc_gain_nvs = FC(real+nvs) − FC(real)` what the novel views add, and `fc_recovered = fc_gain_nvs / "
    "fc_gain_oracle` (– when `fc_gain_oracle ≤ 0`); the same for covered objects. In the means per branch, "
    "`*_recovered` is the ratio of the mean gains. An upper bound only in a loose sense: a real camera at "
    "those poses sees real surface the splat may lack, but the detector still sees one view at a time, so "
    "the novel views can add more than it (a share above 100 %) or, after NMS, less than nothing (below 0) "
    "(docs/evaluate.md, The real-view upper bound).")


def _recovered_clause(what: str, recovered: float, nvs: str, oracle: str) -> str:
    """'<X %> of the <what> a real camera at the same poses adds (<nvs> against <oracle> ...)'."""
    if np.isfinite(recovered):
        return (f"{100 * recovered:.0f} % of the {what} a real camera at the same poses adds "
                f"({nvs} against {oracle} per scene on average)")
    return (f"an undefined share of the {what} a real camera at the same poses adds, as on average it adds "
            f"none ({nvs} against {oracle})")


def upper_bound_markdown(upper: pd.DataFrame, branches: Sequence[str]) -> list[str]:
    """report.md's section "The real-view upper bound": one sentence per branch, then the means and the
    per-scene table; nothing when ``upper`` is empty (no oracle sets in the run)."""
    if upper.empty:
        return []
    means = upper_bound_means(upper, branches)
    lines = ["## The real-view upper bound", "", UPPER_BOUND_LEGEND, ""]
    for r in means.itertuples(index=False):
        fc = _recovered_clause("FC grasps", r.fc_recovered, f"{r.fc_gain_nvs:+.1f}", f"{r.fc_gain_oracle:+.1f}")
        cov = _recovered_clause("covered objects", r.covered_recovered, f"{r.covered_gain_nvs:+.2f}",
                                f"{r.covered_gain_oracle:+.2f}")
        where = f"With the {r.branch} branch, over {_n_scenes(int(r.n_scenes))}"
        lines += [f"{where}, the novel views recover {fc}, and {cov}.", ""]
    lines += [markdown_table(means), "Per scene (`upper_bound.parquet`):", "", markdown_table(upper)]
    return lines


def sensitivity_markdown(sens: pd.DataFrame, branches: Sequence[str]) -> list[str]:
    """report.md's sensitivity section: the verdict over every reading, then one row per reading of the
    FC mode, widths, collisions and contribution, one column per branch (the NMS angle is a branch)."""
    out = ["## How much the answer depends on the paper's open choices", ""]
    if sens.empty:
        return [*out, "_(no finished scenes)_", ""]
    n, held = len(sens), int(sens["holds"].sum())
    out.append(f"Under **{held} of {n} readings** the paper's conclusion holds — on average the novel views add "
               "force-closure grasps *and* covered objects (both means > 0). Readings: force-closure mode "
               "(strict / graspnetapi), grasp widths (re-estimated / network), branch (nms = pose-NMS at 15°, "
               "nms30 = at 30°, cluster, raw), collisions counted or not, contribution by difference or by "
               "provenance (docs/evaluate.md, Readings). Each cell: mean FC grasps added (share of scenes with "
               "more than 0) / mean objects added (share of scenes) ✓ holds, ✗ does not. Medians: "
               "sensitivity.parquet.")
    fails = sens[~sens["holds"]]
    if len(fails):
        named = "; ".join(f"{r.fc_mode}, {r.widths} widths, {r.branch}, "
                          f"{'collision-free' if r.collisions else 'collisions not counted'}, by {r.contribution}"
                          for r in fails.head(8).itertuples())
        out.append("")
        out.append(f"It does not hold under: {named}" + (f"; and {len(fails) - 8} more" if len(fails) > 8 else "")
                   + ".")
    out.append("")
    keys = ["fc_mode", "widths", "collisions", "contribution"]
    rows = []
    for key, g in sens.groupby(keys, sort=False):
        row = dict(zip(["FC mode", "widths", "collisions counted", "contribution"], key))
        cells = {r.branch: _cell(r) for _, r in g.iterrows()}
        rows.append({**row, **{b: cells.get(b, "") for b in branches}})
    out += [markdown_table(pd.DataFrame(rows)), ""]
    return out


def build_report(
    results: Sequence[SceneResult],
    failed: Mapping[str, str],
    branches: Sequence[str],
    title: str = "nvsgrasp report",
    meta: Mapping[str, str] | None = None,
    scene_figures: Mapping[str, Sequence[str]] | None = None,
    primary: str = "nms",
    readings: Mapping[tuple[str, str], Sequence[SceneResult]] | None = None,
) -> Report:
    """Tables, histogram PNGs and report.md for the finished scenes; failed scenes are named.

    Args:
        results: finished scenes. failed: scene id -> error text.
        branches: post-processing branches, in display order.
        meta: extra lines for the header (dataset, profile, run key).
        scene_figures: scene -> relative names of its visual checks, in that order: PNGs (shown) and
            .glb 3D scenes (linked).
        primary: the branch the opening sentences speak of first (:func:`headline`).
        readings: (fc_mode, widths) -> the finished scenes under that reading (nvsgrasp.readings), the
            base reading (``results``) included; None = ``results`` alone, as (strict, reestimated).
    """
    from nvsgrasp.readings import sensitivity_table

    counts = counts_table(results)
    contrib = contributions_table(counts)
    upper = upper_bound_table(counts)
    recon_scene, recon = reconstruction_table(results)
    sens = sensitivity_table({k: contributions_table(counts_table(v)) for k, v in
                              (readings or {("strict", "reestimated"): results}).items()}, branches)
    figures: dict[str, bytes] = {}
    for b in branches:
        cb = contrib[contrib["branch"] == b]
        for fig, col, what, xlabel in HISTOGRAMS:
            figures[f"{fig}_{b}.png"] = histogram_png(cb[col].tolist(), f"{what} ({b})", xlabel)

    lines = [f"# {title}", "", headline(counts, branches, primary), ""]
    for k, v in (meta or {}).items():
        lines.append(f"- {k}: `{v}`")
    lines += [f"- scenes finished: {len(results)}; failed: {len(failed)}", ""]
    if failed:
        lines += ["## Failed scenes", ""]
        lines += [f"- `{sid}`: {str(err).splitlines()[0] if err else ''}" for sid, err in sorted(failed.items())]
        lines.append("")
    lines += ["## Novel-view contributions per branch (mean over scenes)", "", CONTRIBUTION_LEGEND, ""]
    if not contrib.empty:
        cols = [c for pair in CONTRIBUTION_READINGS.values() for c in pair]
        mean = contrib.groupby("branch", sort=False)[cols].mean()
        mean = mean.reindex([b for b in branches if b in mean.index]).reset_index()
        lines.append(markdown_table(mean))
    else:
        lines.append("_(no finished scenes)_\n")
    lines += upper_bound_markdown(upper, branches)
    lines += sensitivity_markdown(sens, branches)
    lines += ["## Histograms (paper Figs. 3 and 4), by difference and by provenance", ""]
    for b in branches:
        lines.append(" ".join(f"![{what}, {b}]({fig}_{b}.png)" for fig, _, what, _ in HISTOGRAMS))
    lines.append("")
    lines += ["", *reconstruction_markdown(results, recon)]
    lines += ["## Contributions per scene", "", markdown_table(contrib)]
    lines += ["## Counts per scene, branch and set", "", markdown_table(counts)]
    if scene_figures:
        lines += ["## Visual checks", "", GRASP_PICTURE_LEGEND, ""]
        for sid in sorted(scene_figures):
            lines += [f"### Scene {sid}", ""]
            for n in scene_figures[sid]:
                if n.endswith(".glb"):  # a 3D scene: a link (any glTF viewer; `nvsgrasp show` for other sets)
                    lines += [f"3D scene (objects, real-view cloud, grippers of nms / real+nvs): [{n}]({n})", ""]
                else:
                    lines += [f"![{_picture_title(n)}]({n})", ""]
    tables = {"counts": counts, "contributions": contrib, "reconstruction": recon,
              "reconstruction_per_scene": recon_scene, "sensitivity": sens, "upper_bound": upper}
    return Report(tables=tables, figures=figures, markdown="\n".join(lines))
