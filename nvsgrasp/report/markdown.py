"""report.md: the answer first (the verdict sentence and one compact table), then the contributions,
the real-view upper bound, the sensitivity to the paper's open choices, the histograms, the
reconstruction, one per-scene table and a bounded gallery of scenes (:func:`build_report`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd

from nvsgrasp.readings import sensitivity_table
from nvsgrasp.report.common import Report, markdown_table, n_scenes
from nvsgrasp.report.figures import GRASP_PICTURE_LEGEND, histogram_grid_png
from nvsgrasp.report.tables import (
    SceneResult,
    contributions_table,
    counts_table,
    newly_covered_table,
    per_view_yield_table,
    reconstruction_table,
    upper_bound_means,
    upper_bound_table,
)
from nvsgrasp.report.verdict import answer_table, sensitivity_markdown, verdict_details, verdict_sentence

#: The paper's reconstruction figures (Sec. IV-A, mean over 190 GraspNet scenes): PSNR dB, MS-SSIM,
#: LPIPS, depth L1 read as cm (SplaTAM prints its metres × 100 as "cm"; docs/splat.md, Metrics).
PAPER_RECONSTRUCTION = {"psnr": 30.608, "ms_ssim": 0.984, "lpips": 0.053, "depth_l1_cm": 0.105}


#: What the report says after "LPIPS not computed" (docs/splat.md, Metrics).
LPIPS_HOWTO = (
    "To compute it, copy torchvision's ImageNet AlexNet checkpoint `alexnet-owt-7be5be79.pth` (from "
    "https://download.pytorch.org/models/alexnet-owt-7be5be79.pth, on a machine that can reach it) into "
    "`$TORCH_HOME/hub/checkpoints/` (default `~/.cache/torch/hub/checkpoints/`), or give its path with "
    "`--set splat.render.lpips_backbone=FILE`, and run again: the render stage is computed again, as "
    "whether the file is found is part of its key.")


def _lpips_lines(results: Sequence[SceneResult], recon: pd.DataFrame) -> list[str]:
    """"LPIPS not computed: <why>. <how to provide the weights>" once, when some view has no LPIPS."""
    notes: list[str] = []
    for r in results:
        if "lpips_note" in r.metrics.columns:
            notes += [str(n) for n in r.metrics["lpips_note"].dropna() if str(n)]
    if notes:
        return [f"LPIPS not computed: {'; '.join(dict.fromkeys(notes))}. {LPIPS_HOWTO}", ""]
    if recon["lpips"].isna().all():
        return ["LPIPS not computed (these render artifacts do not record why).", ""]
    return []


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
    lines += _lpips_lines(results, recon)
    seen = recon[["kind", "n_views", "psnr_seen", "depth_l1_seen", "seen_fraction"]].assign(
        depth_l1_seen=lambda d: 100.0 * d["depth_l1_seen"]).rename(
        columns={"psnr_seen": "PSNR seen dB", "depth_l1_seen": "depth L1 seen cm", "seen_fraction": "seen fraction"})
    extra = ("Seen pixels (this project's own extra, not SplaTAM's): the same PSNR and depth L1 with the mask "
             "narrowed to the GT pixels some real view observes (`seen_fraction` of them); no fit can "
             "reconstruct the others.")
    lines += [extra, "", markdown_table(seen),
              ("Every mean in SI units (depth in m), per view kind: [reconstruction.parquet](reconstruction.parquet); "
              "per scene: [reconstruction_per_scene.parquet](reconstruction_per_scene.parquet)."), ""]
    return lines


def _picture_title(name: str) -> str:
    """Alt text of a visual check from its file name (``scenes/0000/grasps_nms.png`` -> ``grasps nms``)."""
    return name.rsplit("/", 1)[-1].removesuffix(".png").replace("_", " ")


#: The histograms: (file stem, contributions column, title, x label), one figure each with a panel per
#: branch; the paper's Figs. 3 and 4 are the difference reading (docs/evaluate.md, Contributions).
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
    lines += [markdown_table(means), "Per scene: [upper_bound.parquet](upper_bound.parquet).", ""]
    return lines


def _header_lines(meta: Mapping[str, str] | None, n_finished: int, failed: Mapping[str, str]) -> list[str]:
    """The lines under the answer: the run's facts, the scene counts and the failed scenes' errors."""
    lines = [f"- {k}: `{v}`" for k, v in (meta or {}).items()]
    lines += [f"- scenes finished: {n_finished}; failed: {len(failed)}", ""]
    if failed:
        lines += ["## Failed scenes", ""]
        lines += [f"- `{sid}`: {str(err).splitlines()[0] if err else ''}" for sid, err in sorted(failed.items())]
        lines.append("")
    return lines


#: The contributions' means in report.md, one table per reading group (each at most 8 columns wide).
CONTRIBUTION_TABLES = (
    ("By difference (the paper's histograms)",
     ["fc_gain", "covered_gain", "fc_collision_free_gain", "covered_collision_free_gain"]),
    ("By provenance, and newly covered",
     ["fc_novel", "covered_novel_only", "covered_new", "fc_collision_free_novel", "covered_collision_free_novel_only",
      "covered_collision_free_new"]),
)


def _contributions_lines(contrib: pd.DataFrame, branches: Sequence[str]) -> list[str]:
    """The section of the contributions' means per branch, in every reading."""
    lines = ["## Novel-view contributions per branch (mean over scenes)", "", CONTRIBUTION_LEGEND, ""]
    if contrib.empty:
        return [*lines, "_(no finished scenes)_\n"]
    for title, cols in CONTRIBUTION_TABLES:
        cols = [c for c in cols if c in contrib.columns]
        mean = contrib.groupby("branch", sort=False)[cols].mean()
        mean = mean.reindex([b for b in branches if b in mean.index]).reset_index()
        lines += [f"{title}:", "", markdown_table(mean)]
    return [*lines, "Per scene and branch: [contributions.parquet](contributions.parquet).", ""]


#: Scenes whose pictures report.md shows: this many most and this many least improved (by the primary
#: branch's FC gain); the others' pictures are named by path. Keeps report.md's UI copy bounded.
GALLERY_EACH_END = 2
#: Rows of the per-scene table in report.md (all of them are in contributions.parquet).
MAX_SCENE_ROWS = 200


def gallery_scenes(contrib: pd.DataFrame, primary: str, scenes: Sequence[str]) -> list[tuple[str, str]]:
    """(scene, why) of the scenes whose pictures report.md shows: the :data:`GALLERY_EACH_END` with the
    largest FC gain of ``primary`` and as many with the smallest (ties by scene id), then, when no scene
    has ``primary``'s contributions, the first scenes of ``scenes``; each scene once."""
    cb = contrib[(contrib["branch"] == primary) & contrib["scene"].isin(set(scenes))] if len(contrib) else contrib
    k = GALLERY_EACH_END
    if cb.empty:
        return [(sid, "") for sid in sorted(scenes)[:2 * k]]
    order = cb.sort_values(["fc_gain", "covered_gain", "scene"], ascending=[False, False, True])
    if len(order) <= 2 * k:  # every scene is shown: no "most" or "least"
        picks = [(r, "") for r in order.itertuples(index=False)]
    else:
        picks = [(r, "most improved: ") for r in order.head(k).itertuples(index=False)]
        picks += [(r, "least improved: ") for r in order.tail(k).itertuples(index=False)]
    return [(r.scene, f"{why}{r.fc_gain:+d} FC grasps, {r.covered_gain:+d} covered objects with {primary}")
            for r, why in picks]


def _visual_checks_lines(scene_figures: Mapping[str, Sequence[str]], contrib: pd.DataFrame, primary: str) -> list[str]:
    """The visual checks: the pictures of the :func:`gallery_scenes` shown (their .glb linked), the
    other scenes named with the folder their pictures are in."""
    if not scene_figures:
        return []
    lines = ["## Visual checks", "", GRASP_PICTURE_LEGEND, ""]
    shown = gallery_scenes(contrib, primary, list(scene_figures))
    for sid, why in shown:
        lines += [f"### Scene {sid}" + (f" ({why})" if why else ""), ""]
        for n in scene_figures[sid]:
            if n.endswith(".glb"):  # a 3D scene: a link (any glTF viewer; `nvsgrasp show` for other sets)
                lines += [f"3D scene (objects, real-view cloud, grippers of nms / real+nvs): [{n}]({n})", ""]
            else:
                lines += [f"![{_picture_title(n)}]({n})", ""]
    rest = sorted(set(scene_figures) - {sid for sid, _ in shown})
    if rest:
        names = sorted({n.rsplit("/", 1)[-1] for sid in rest for n in scene_figures[sid]})
        lines += [(f"The pictures of the other {len(rest)} scene(s) are in the report folder under "
                  f"`scenes/<scene>/` ({', '.join(f'`{n}`' for n in names)}): {', '.join(rest)}."), ""]
    return lines


def _per_scene_lines(contrib: pd.DataFrame, primary: str) -> list[str]:
    """One row per scene for ``primary``: FC grasps and covered objects of real and real+nvs and the
    gains (at most :data:`MAX_SCENE_ROWS` rows; every scene and branch in the Parquet files)."""
    lines = [f"## Per scene ({primary} branch)", ""]
    cb = contrib[contrib["branch"] == primary] if len(contrib) else contrib
    if cb.empty:
        return [*lines, "_(no finished scenes)_", ""]
    cols = ["scene", "n_fc_real", "n_fc_real_nvs", "fc_gain", "n_covered_real", "n_covered_real_nvs",
            "covered_gain", "n_objects"]
    shown = cb[cols].sort_values("scene").head(MAX_SCENE_ROWS)
    more = (f" The table shows the first {MAX_SCENE_ROWS} of {len(cb)} scenes." if len(cb) > MAX_SCENE_ROWS else "")
    return [*lines, markdown_table(shown),
            ("Every branch: [contributions.parquet](contributions.parquet); every set's counts: "
            f"[counts.parquet](counts.parquet).{more}"), ""]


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

    report.md opens with the answer (:func:`~nvsgrasp.report.verdict.verdict_sentence`: one sentence),
    the compact table per branch (:func:`~nvsgrasp.report.verdict.answer_table`) and the paragraph on
    the base reading; then the run's facts, the contributions, the upper bound, the sensitivity
    section, the histograms (one figure per quantity, the branches as panels), the reconstruction,
    one per-scene table and the visual checks of a few scenes (:func:`gallery_scenes`). Its tables are
    at most 8 columns wide; the full tables are the Parquet files it links.

    Args:
        results: finished scenes. failed: scene id -> error text.
        branches: post-processing branches, in display order.
        meta: extra lines for the header (dataset, profile, run key).
        scene_figures: scene -> relative names of its visual checks, in that order: PNGs (shown) and
            .glb 3D scenes (linked).
        primary: the branch the answer speaks of (the first testable branch when it is absent).
        readings: (fc_mode, widths, real_source) -> the finished scenes under that reading
            (nvsgrasp.readings), the base reading (``results``) included; None = ``results`` alone.
        base: the reading ``results`` are (its key in ``readings``).
    """
    tables = report_tables(results, branches, readings, base)
    contrib, sens = tables["contributions"], tables["sensitivity"]
    upper, recon, yields = tables["upper_bound"], tables["reconstruction"], tables["per_view_yield"]
    figures = _histograms(contrib, branches)

    lines = [f"# {title}", "", verdict_sentence(sens, primary, base), ""]
    answer = answer_table(sens, contrib, branches, base)
    if len(answer):
        lines += [markdown_table(answer)]
    details = verdict_details(sens, primary, base)
    lines += [details, ""] if details else []
    lines += _header_lines(meta, len(results), failed)
    lines += _contributions_lines(contrib, branches)
    lines += _yield_lines(yields, branches)
    lines += upper_bound_markdown(upper, branches)
    lines += _camera_upper_lines(tables.get("upper_bound_camera"), branches)
    lines += sensitivity_markdown(sens, branches)
    lines += ["## Histograms (paper Figs. 3 and 4): by difference, by provenance, newly covered", "",
              "One figure per quantity, one panel per branch.", ""]
    lines += [f"![{what}]({fig}.png)\n" for fig, _col, what, _ in HISTOGRAMS if f"{fig}.png" in figures]
    lines += ["", *reconstruction_markdown(results, recon)]
    lines += _per_scene_lines(contrib, primary if primary in set(contrib.get("branch", [])) else
                              next(iter(branches), primary))
    lines += _visual_checks_lines(scene_figures or {}, contrib, primary)
    return Report(tables=tables, figures=figures, markdown="\n".join(lines))


def report_tables(results: Sequence[SceneResult], branches: Sequence[str],
                  readings: Mapping[tuple[str, ...], Sequence[SceneResult]] | None = None,
                  base: tuple[str, str, str] = ("strict", "reestimated", "render")) -> dict[str, pd.DataFrame]:
    """The report's tables (its Parquet files), by name: counts, contributions, reconstruction and its
    per-scene means, sensitivity (over ``readings``), upper_bound, per_view_yield, and
    upper_bound_camera where the readings include G_real from the camera (:func:`build_report`'s args)."""
    counts = counts_table(results)
    recon_scene, recon = reconstruction_table(results)
    by_reading = dict(readings or {base: results})
    tables = {"counts": counts, "contributions": contributions_table(counts, newly_covered_table(results)),
              "reconstruction": recon, "reconstruction_per_scene": recon_scene,
              "sensitivity": sensitivity_table({k: contributions_table(counts_table(v), newly_covered_table(v))
                                                for k, v in by_reading.items()}, branches),
              "upper_bound": upper_bound_table(counts), "per_view_yield": per_view_yield_table(results, counts)}
    camera = (base[0], base[1], "dataset")
    if camera in by_reading and camera != base:
        tables["upper_bound_camera"] = upper_bound_table(counts_table(by_reading[camera]))
    return tables


def _camera_upper_lines(camera_upper: pd.DataFrame | None, branches: Sequence[str]) -> list[str]:
    """The upper bound under the reading G_real from the camera's images, where the run has it."""
    if camera_upper is None or not len(camera_upper):
        return []
    return ["### With G_real from the camera's images (`detect.real_source = dataset`)", "",
            ("The same upper bound when the real views' grasps come from the camera's own images, as a "
             "robot would detect them, instead of the splat's renders there (the paper's G_real):"), "",
            markdown_table(upper_bound_means(camera_upper, branches)),
            "Per scene: [upper_bound_camera.parquet](upper_bound_camera.parquet).", ""]


def _histograms(contrib: pd.DataFrame, branches: Sequence[str]) -> dict[str, bytes]:
    """One figure per quantity of :data:`HISTOGRAMS` (whose column the contributions table has), a panel
    per branch."""
    figures: dict[str, bytes] = {}
    for fig, col, what, xlabel in HISTOGRAMS:
        if col in contrib.columns:
            panels = {b: contrib.loc[contrib["branch"] == b, col].tolist() for b in branches}
            figures[f"{fig}.png"] = histogram_grid_png(panels, what, xlabel)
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
