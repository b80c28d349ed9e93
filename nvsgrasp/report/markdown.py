"""report.md: the answer first (:func:`headline`), then the contributions, the real-view upper
bound, the sensitivity to the paper's open choices, the histograms, the reconstruction and the
per-scene tables (:func:`build_report`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from nvsgrasp.readings import sensitivity_table
from nvsgrasp.report.common import Report, markdown_table, n_scenes
from nvsgrasp.report.figures import GRASP_PICTURE_LEGEND, histogram_png
from nvsgrasp.report.tables import (
    CONTRIBUTION_READINGS,
    SceneResult,
    contributions_table,
    counts_table,
    newly_covered_table,
    per_view_yield_table,
    reconstruction_table,
    upper_bound_means,
    upper_bound_table,
)
from nvsgrasp.report.verdict import sensitivity_markdown, verdict_sentence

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
    first = (f"Over {n_scenes(int(n[main]))}, adding the novel views to the real ones (real+nvs vs real) adds "
             f"on average {fc[main]:+.1f} force-closure grasps and {cov[main]:+.1f} covered objects per scene "
             f"with the {main} branch" + (f" ({others})" if others else "") + ".")
    others = "; ".join(f"{b}: {int(grew[b])} of {int(n[b])}" for b in rest)
    second = (f"Coverage grew in {int(grew[main])} of {n_scenes(int(n[main]))} with {main}"
              + (f" ({others})" if others else "") + ".")
    return f"{first} {second}"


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
    ("fig4_covered_new", "covered_new", "objects newly covered with the novel views",
     "|C(real+nvs) \\ C(real)|"),
)


CONTRIBUTION_LEGEND = (
    "Three readings of \"contributed by the novel views\" (docs/evaluate.md, Contributions). *By difference* "
    "(the paper's histograms): real+nvs minus real, `fc_gain`, `covered_gain`; after NMS or clustering a novel "
    "grasp can displace a real one, so it can be negative. *By provenance*: in real+nvs, the FC grasps detected "
    "in a novel view (`fc_novel`) and the objects only novel-view grasps cover (`covered_novel_only`); never "
    "negative. *Newly covered*: the objects real+nvs covers that real does not, |C(real+nvs) \\ C(real)| "
    "(`covered_new`; never negative, and unlike `covered_novel_only` it does not credit an object whose "
    "real-view grasps a novel grasp suppressed under NMS). `*_collision_free_*`: the same counting only FC "
    "grasps whose gripper is collision-free.")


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
        where = f"With the {r.branch} branch, over {n_scenes(int(r.n_scenes))}"
        lines += [f"{where}, the novel views recover {fc}, and {cov}.", ""]
    lines += [markdown_table(means), "Per scene (`upper_bound.parquet`):", "", markdown_table(upper)]
    return lines


def _header_lines(meta: Mapping[str, str] | None, n_finished: int, failed: Mapping[str, str]) -> list[str]:
    """The lines under the headline: the run's facts, the scene counts and the failed scenes' errors."""
    lines = [f"- {k}: `{v}`" for k, v in (meta or {}).items()]
    lines += [f"- scenes finished: {n_finished}; failed: {len(failed)}", ""]
    if failed:
        lines += ["## Failed scenes", ""]
        lines += [f"- `{sid}`: {str(err).splitlines()[0] if err else ''}" for sid, err in sorted(failed.items())]
        lines.append("")
    return lines


def _contributions_lines(contrib: pd.DataFrame, branches: Sequence[str]) -> list[str]:
    """The section of the contributions' means per branch, in every reading."""
    lines = ["## Novel-view contributions per branch (mean over scenes)", "", CONTRIBUTION_LEGEND, ""]
    if contrib.empty:
        return [*lines, "_(no finished scenes)_\n"]
    cols = [c for c in dict.fromkeys(c for pair in CONTRIBUTION_READINGS.values() for c in pair) if c in contrib.columns]
    mean = contrib.groupby("branch", sort=False)[cols].mean()
    mean = mean.reindex([b for b in branches if b in mean.index]).reset_index()
    return [*lines, markdown_table(mean)]


def _visual_checks_lines(scene_figures: Mapping[str, Sequence[str]]) -> list[str]:
    """The visual checks per scene: its PNGs shown, its .glb 3D scene linked."""
    if not scene_figures:
        return []
    lines = ["## Visual checks", "", GRASP_PICTURE_LEGEND, ""]
    for sid in sorted(scene_figures):
        lines += [f"### Scene {sid}", ""]
        for n in scene_figures[sid]:
            if n.endswith(".glb"):  # a 3D scene: a link (any glTF viewer; `nvsgrasp show` for other sets)
                lines += [f"3D scene (objects, real-view cloud, grippers of nms / real+nvs): [{n}]({n})", ""]
            else:
                lines += [f"![{_picture_title(n)}]({n})", ""]
    return lines


def build_report(
    results: Sequence[SceneResult],
    failed: Mapping[str, str],
    branches: Sequence[str],
    title: str = "nvsgrasp report",
    meta: Mapping[str, str] | None = None,
    scene_figures: Mapping[str, Sequence[str]] | None = None,
    primary: str = "nms",
    readings: Mapping[tuple[str, ...], Sequence[SceneResult]] | None = None,
    base: tuple[str, str, str] = ("strict", "reestimated", "render"),
) -> Report:
    """Tables, histogram PNGs and report.md for the finished scenes; failed scenes are named.

    Args:
        results: finished scenes. failed: scene id -> error text.
        branches: post-processing branches, in display order.
        meta: extra lines for the header (dataset, profile, run key).
        scene_figures: scene -> relative names of its visual checks, in that order: PNGs (shown) and
            .glb 3D scenes (linked).
        primary: the branch the opening sentences speak of first (:func:`headline`).
        readings: (fc_mode, widths, real_source) -> the finished scenes under that reading
            (nvsgrasp.readings), the base reading (``results``) included; None = ``results`` alone.
        base: the reading ``results`` are (its key in ``readings``).
    """
    counts = counts_table(results)
    contrib = contributions_table(counts, newly_covered_table(results))
    upper = upper_bound_table(counts)
    recon_scene, recon = reconstruction_table(results)
    by_reading = dict(readings or {base: results})
    sens = sensitivity_table({k: contributions_table(counts_table(v), newly_covered_table(v))
                              for k, v in by_reading.items()}, branches)
    camera = (base[0], base[1], "dataset")
    camera_upper = upper_bound_table(counts_table(by_reading[camera])) if camera in by_reading and camera != base \
        else None
    yields = per_view_yield_table(results, counts)
    figures = _histograms(contrib, branches)

    lines = [f"# {title}", "", verdict_sentence(sens, primary, base), "", headline(counts, branches, primary), ""]
    lines += _header_lines(meta, len(results), failed)
    lines += _contributions_lines(contrib, branches)
    lines += _yield_lines(yields, branches)
    lines += upper_bound_markdown(upper, branches)
    if camera_upper is not None and len(camera_upper):
        lines += ["### With G_real from the camera's images (`detect.real_source = dataset`)", "",
                  ("The same upper bound when the real views' grasps come from the camera's own images, as a "
                   "robot would detect them, instead of the splat's renders there (the paper's G_real):"), "",
                  markdown_table(upper_bound_means(camera_upper, branches)), ""]
    lines += sensitivity_markdown(sens, branches)
    lines += ["## Histograms (paper Figs. 3 and 4): by difference, by provenance, newly covered", ""]
    for b in branches:
        lines.append(" ".join(f"![{what}, {b}]({fig}_{b}.png)" for fig, col, what, _ in HISTOGRAMS
                              if f"{fig}_{b}.png" in figures))
    lines.append("")
    lines += ["", *reconstruction_markdown(results, recon)]
    lines += ["## Contributions per scene", "", markdown_table(contrib)]
    lines += ["## Counts per scene, branch and set", "", markdown_table(counts)]
    lines += _visual_checks_lines(scene_figures or {})
    tables = {"counts": counts, "contributions": contrib, "reconstruction": recon,
              "reconstruction_per_scene": recon_scene, "sensitivity": sens, "upper_bound": upper,
              "per_view_yield": yields}
    if camera_upper is not None:
        tables["upper_bound_camera"] = camera_upper
    return Report(tables=tables, figures=figures, markdown="\n".join(lines))


def _histograms(contrib: pd.DataFrame, branches: Sequence[str]) -> dict[str, bytes]:
    """The histograms of :data:`HISTOGRAMS` per branch (those whose column the contributions table has)."""
    figures: dict[str, bytes] = {}
    for b in branches:
        cb = contrib[contrib["branch"] == b]
        for fig, col, what, xlabel in HISTOGRAMS:
            if col in contrib.columns:
                figures[f"{fig}_{b}.png"] = histogram_png(cb[col].tolist(), f"{what} ({b})", xlabel)
    return figures


YIELD_LEGEND = (
    "FC grasps per view, per scene and then averaged over scenes: a set's force-closure grasps over its number "
    "of views (real: the M real views' grasps, detected on the splat's renders; novel: the N novel views'; "
    "oracle: the dataset's images at the novel poses, where they exist), so one novel view can be set against "
    "one real view whatever M and N are. Per scene: `per_view_yield.parquet`.")


def _yield_lines(yields: pd.DataFrame, branches: Sequence[str]) -> list[str]:
    if yields.empty:
        return []
    cols = ["fc_per_real_view", "fc_per_novel_view", "fc_per_oracle_view"]
    g = yields.groupby("branch", sort=False)
    mean = g[cols].mean()
    mean.insert(0, "n_scenes", g.size())
    mean = mean.reindex([b for b in branches if b in mean.index]).reset_index()
    return ["## What one view yields", "", YIELD_LEGEND, "", markdown_table(mean), ""]
