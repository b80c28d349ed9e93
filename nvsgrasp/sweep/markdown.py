"""sweep.md: the answer at the grid point nearest the paper's (M = 3, N = 16), the figures with
their captions, the upper-bound and cost tables, failed points and what the sweep does not show."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from nvsgrasp.report.common import Report, markdown_table
from nvsgrasp.sweep.figures import FIGURES, sweep_figures
from nvsgrasp.sweep.grid import PAPER_POINT, Grid
from nvsgrasp.sweep.tables import (
    branch_order,
    cost_table,
    curves_table,
    derived_table,
    failed_table,
    upper_bound_table,
    validate_costs,
    validate_points,
)

#: One-line captions: how to read each figure.
CAPTIONS = {
    "fc_added_vs_n.png": "FC grasps the novel views add (real+nvs − real) vs N, one panel per M: the median over "
                         "scenes per strategy, the band its inter-quartile range; above 0 = more FC grasps.",
    "objects_added_vs_n.png": "Covered objects the novel views add vs N, read as the one above: above 0 = objects "
                              "no real-view grasp covered.",
    "recovered_vs_n.png": "Median per-scene share of what the dataset's real images at the same poses add that the "
                          "novel views recover (1 = as much as a real camera there; only strategies with such "
                          "images; scenes where those images add nothing are left out).",
    "added_vs_m.png": "At the largest N, what the novel views add (solid, IQR band) and what real images at the "
                      "same poses add (dashed) vs M: whether the gain shrinks as real views grow.",
    "cost_vs_n.png": "Seconds per FC grasp gained, log scale: compute of the novel views (fit charged whole) per "
                     "added grasp (left) beside the camera moves to the same poses per grasp their real images "
                     "add (right); lower is cheaper.",
}


def _signed(v: float) -> str:
    if not np.isfinite(v):
        return "n/a"
    return f"{v:+.0f}" if float(v).is_integer() else f"{v:+.1f}"


def _pct(v: float) -> str:
    return f"{100 * v:.0f} %" if np.isfinite(v) else "n/a"


def headline_point(grid: Grid) -> tuple[int, int]:
    """(M, N) the headline speaks of: the grid's values nearest the paper's M = 3, N = 16 (N > 0
    when the grid has one; ties go to the smaller M and the larger N)."""
    m = min(grid.num_real, key=lambda v: (abs(v - PAPER_POINT[0]), v))
    ns = [n for n in grid.num_novel if n > 0] or list(grid.num_novel)
    n = min(ns, key=lambda v: (abs(v - PAPER_POINT[1]), -v))
    return m, n


def sweep_headline(upper: pd.DataFrame, grid: Grid, branch: str, n_scenes: int) -> str:
    """The answer in one sentence at :func:`headline_point`, per strategy: median FC grasps and
    objects the novel views add, and the share of the real-image upper bound they recover."""
    m, n = headline_point(grid)
    u = upper[(upper["branch"] == branch) & (upper["num_real"] == m) & (upper["num_novel"] == n)] \
        if len(upper) else upper
    if n == 0 or u.empty:
        return (f"No completed sweep point with novel views for the {branch} branch at M = {m}, N = {n}, so what "
                "novel views add could not be measured.")
    parts = []
    for s in grid.strategies:
        r = u[u["strategy"] == s]
        if r.empty:
            continue
        r = r.iloc[0]
        text = f"{s} {_signed(r['nvs_added_fc'])} FC grasps and {_signed(r['nvs_added_objects'])} objects"
        notes = [f"{int(r['n_scenes'])} of {n_scenes} scenes"] if int(r["n_scenes"]) < n_scenes else []
        if np.isfinite(r["recovered_fc"]) or np.isfinite(r["recovered_objects"]):
            notes.append(f"{_pct(r['recovered_fc'])} and {_pct(r['recovered_objects'])} of what real images at the "
                         "same poses add")
        parts.append(text + (f" ({'; '.join(notes)})" if notes else ""))
    return (f"Over {n_scenes} scene{'s' if n_scenes != 1 else ''} with the {branch} branch, at M = {m} real views "
            f"and N = {n} novel views, the novel views add per scene (median): " + "; ".join(parts) + ".")


def limits_paragraph(derived: pd.DataFrame, grid: Grid, branch: str, n_scenes: int, n_failed: int,
                     camera_move_s: float) -> str:
    """"What this does and does not show", from the data: how many scenes and points, how noisy the
    medians are, where the upper bound is missing or undefined, what the seconds are."""
    done = derived[(derived["status"] == "completed") & (derived["branch"] == branch)] if len(derived) else derived
    n_points = len(grid.points())
    out = [(f"This sweep covers {n_scenes} scene{'s' if n_scenes != 1 else ''} at {n_points} grid point"
            f"{'s' if n_points != 1 else ''} each ({n_failed} scene-point{'s' if n_failed != 1 else ''} failed or "
            "missing, left out of every curve).")]
    if n_scenes == 0:
        out.append("No scene has a completed point, so this report measures nothing yet.")
    elif n_scenes < 20:
        out.append(f"Every median and quartile is taken over at most {n_scenes} value{'s' if n_scenes != 1 else ''}, "
                   "so it is noisy: a difference between strategies or values of N smaller than the inter-quartile "
                   "bands is not evidence of a difference, and a band from one or two scenes says nothing about "
                   "spread.")
    else:
        out.append(f"Medians and quartiles are over up to {n_scenes} scenes; they describe these scenes, "
                   "with no test of significance.")
    if len(done):
        nov = done[done["num_novel"] > 0]
        has_oracle = nov["oracle_added_fc"].notna()
        undefined = int((has_oracle & nov["recovered_fc"].isna()).sum())
        if has_oracle.any():
            out.append(f"The upper bound (the dataset's real images at the novel poses) exists for "
                       f"{int(has_oracle.sum())} of {len(nov)} {branch} scene-points with novel views; in "
                       f"{undefined} of them those images added no FC grasp, so the recovered share is undefined "
                       "there and its median is over the others only.")
        else:
            out.append("No completed point has an oracle set, so nothing here measures the real-image upper bound.")
    if "synthesized" in grid.strategies:
        out.append("The synthesized strategy's poses have no dataset image, so it has no upper bound.")
    out.append("Compute seconds are what each artifact took when it was computed (read from its manifest, also "
               "when this sweep reused it, so possibly on another machine), with the whole fit charged to every "
               f"point; camera seconds are an assumed {camera_move_s:g} s per novel view, not a measurement, and "
               "leave out detection on those images.")
    out.append("Force closure and coverage are evaluated against the true meshes at their true poses; no grasp "
               "was executed, and the counts are per scene, not per object.")
    return " ".join(out)


def _summary_lines(upper: pd.DataFrame, cost: pd.DataFrame, branch: str, camera_move_s: float) -> list[str]:
    """sweep.md's two summary sections for ``branch``: the real-view upper bound and the cost."""
    lines: list[str] = []
    show = ["strategy", "num_real", "num_novel"]
    lines += [f"## Real-view upper bound ({branch})", "",
              ("Per strategy, M and N > 0, medians over scenes: FC grasps and covered objects the novel views add "
               "(`nvs_added_*`), what the dataset's real images at the same poses add (`oracle_added_*`), and the "
               "median per-scene share recovered (`recovered_*`, scenes where the oracle added nothing left out; "
               "– where there is no oracle). All branches: `upper_bound.parquet`."), ""]
    ub = upper[upper["branch"] == branch].drop(columns="branch") if len(upper) else upper
    lines += [markdown_table(ub[[*show, *[c for c in ub.columns if c not in show]]] if len(ub) else ub), ""]
    lines += [f"## Cost ({branch})", "",
              ("Medians over scenes, seconds: `nvs_compute_s` = fit + views + render + detection on the renders "
               "(the fit charged whole), per FC grasp and per object the novel views add; `camera_s` = novel "
               f"views × {camera_move_s:g} s (camera moves only) and `real_s` = camera_s + detection on the real "
               "images there, per FC grasp those images add. Every part: `cost.parquet`."),
              ""]
    cs = cost[cost["branch"] == branch] if len(cost) else cost
    keep = [*show, "n_scenes", "n_novel_views", "nvs_compute_s", "s_per_added_fc", "s_per_added_object", "camera_s",
            "camera_s_per_oracle_added_fc", "real_s", "real_s_per_oracle_added_fc"]
    lines += [markdown_table(cs[keep] if len(cs) else cs), ""]
    return lines


def build_sweep_report(
    points: pd.DataFrame,
    costs: pd.DataFrame,
    grid: Grid | Mapping[str, Any] | str,
    camera_move_s: float = 2.0,
    branch: str = "nms",
    meta: Mapping[str, str] | None = None,
    title: str = "nvsgrasp sweep report",
) -> Report:
    """Tables, figures and sweep.md for a finished sweep.

    Args:
        points, costs: the input tables (:data:`POINTS_COLUMNS`, :data:`COSTS_COLUMNS`), every point in ``grid``.
        grid: the sweep's grid, or what :meth:`Grid.parse` reads (its ``to_dict()``, ``"demo"``, …).
        camera_move_s: assumed seconds for the camera to move to one novel viewpoint.
        branch: the post-processing branch of the figures and the markdown's tables (all branches in
            the tables' Parquet form).
        meta: extra header lines (dataset, profile, run key).

    Returns:
        Report with tables ``points``, ``costs``, ``derived``, ``curves``, ``upper_bound``, ``cost``,
        ``failed`` and the figures of :data:`FIGURES`.
    """
    grid = Grid.parse(grid)
    p, c = validate_points(points, grid), validate_costs(costs, grid)
    derived = derived_table(p, c, camera_move_s)
    curves = curves_table(derived, grid)
    upper, cost = upper_bound_table(curves), cost_table(curves)
    failed = failed_table(p, c, grid)
    figures = sweep_figures(curves, grid, branch)
    done = derived[derived["status"] == "completed"]
    n_scenes = int(done["scene"].nunique()) if len(done) else 0
    branches = branch_order(p["branch"]) if len(p) else []

    lines = [f"# {title}", "", sweep_headline(upper, grid, branch, n_scenes), ""]
    for k, v in (meta or {}).items():
        lines.append(f"- {k}: `{v}`")
    ms, ns = ", ".join(map(str, grid.num_real)), ", ".join(map(str, grid.num_novel))
    lines += [(f"- grid: M ∈ {{{ms}}}, N ∈ {{{ns}}}, strategies {', '.join(grid.strategies)} "
               f"({len(grid.points())} points per scene)"),
              f"- scenes with results: {n_scenes}; scene-points failed or missing: {len(failed)}",
              f"- branch shown: {branch}" + (f" (tables hold all: {', '.join(branches)})" if branches else ""),
              f"- camera move: {camera_move_s:g} s per novel view (assumed)", ""]
    if branch not in branches:
        lines += [f"_No counts for branch {branch!r}; the figures below are empty._", ""]
    lines += ["## Figures", ""]
    for name in FIGURES:
        lines += [f"![{name.removesuffix('.png').replace('_', ' ')}]({name})", "", CAPTIONS[name], ""]
    lines += _summary_lines(upper, cost, branch, camera_move_s)
    lines += ["## Failed points", ""]
    lines += [markdown_table(failed[["scene", "point", "status", "error"]]) if len(failed) else "_(none)_\n", ""]
    lines += ["## What this does and does not show", "",
              limits_paragraph(derived, grid, branch, n_scenes, len(failed), camera_move_s), ""]
    tables = {"points": p, "costs": c, "derived": derived, "curves": curves, "upper_bound": upper, "cost": cost,
              "failed": failed}
    return Report(tables=tables, figures=figures, markdown="\n".join(lines))
