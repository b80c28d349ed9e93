"""report.md's verdict: the sentence that opens it and the sensitivity section, from the sensitivity
table's paired tests (nvsgrasp.readings.sensitivity_table; the rules: docs/evaluate.md, The verdict)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from nvsgrasp.readings import (
    DOES_NOT_HOLD,
    FC_MODES,
    HOLDS,
    INCONCLUSIVE,
    REAL_SOURCES,
    WIDTHS,
    verdict_counts,
)
from nvsgrasp.report.common import markdown_table, n_scenes
from nvsgrasp.stats import MIN_SCENES

#: One mark per verdict in the sensitivity table's cells.
MARKS = {HOLDS: "✓", DOES_NOT_HOLD: "✗", INCONCLUSIVE: "?"}
FC_MODE_LABELS = {"strict": "strict FC", "graspnetapi": "graspnetAPI's FC (μ ≤ 1.2)",
                  "paper": "the paper's FC (graspnetAPI's rules, μ ≤ 1.0)"}
WIDTH_LABELS = {"reestimated": "re-estimated widths", "network": "the network's widths"}
SENSITIVITY_RULES = (
    "Each reading is judged over the scenes by a paired test on the per-scene gain (real+nvs minus real): "
    "it **holds** (✓) when, for force-closure grasps and for covered objects, the seeded bootstrap 95 % "
    "interval of the mean gain lies above 0 and the one-sided sign test (ties dropped) gives p < 0.05; "
    f"**inconclusive** (?) with fewer than {MIN_SCENES} scenes, as the sign test cannot reach 5 % then "
    f"(0.5^{MIN_SCENES - 1} = {0.5 ** (MIN_SCENES - 1):.4f}); **does not hold** (✗) otherwise: the data do not "
    "support the gain at 5 %, which is not a proof of a loss. Rows whose gain is ≥ 0 by construction (the "
    "raw branch by difference, where real+nvs contains real; by provenance; newly covered) are "
    "descriptive (–) and not counted. Each cell: mean FC grasps added [95 % interval] / mean objects added "
    "[95 % interval]. Every p value and interval: `sensitivity.parquet`; the readings: docs/evaluate.md, "
    "Readings and The verdict.")
BRANCH_LABELS = {"nms": "pose-NMS at 15°", "nms30": "pose-NMS at 30°", "cluster": "top 50 % + clustering",
                 "raw": "no post-processing"}
SOURCE_LABELS = {"render": "G_real from the splat's renders (the paper's)", "dataset": "G_real from the camera's images"}
CONTRIBUTION_LABELS = {"difference": "by difference", "provenance": "by provenance", "newly covered": "newly covered"}


def readings_legend(sens: pd.DataFrame) -> str:
    """What the readings of this table are, naming only those it has (a run without ``run.readings``
    has one FC mode, one widths rule and one G_real source)."""
    def present(col: str, labels: dict[str, str]) -> str:
        return "; ".join(labels.get(v, str(v)) for v in dict.fromkeys(sens[col]))

    return ("Readings in this table: FC mode (" + present("fc_mode", FC_MODE_LABELS) + "), grasp widths ("
            + present("widths", WIDTH_LABELS) + "), " + present("real_source", SOURCE_LABELS) + ", branch ("
            + "; ".join(f"{b} = {BRANCH_LABELS.get(b, b)}" for b in dict.fromkeys(sens["branch"]))
            + "), collisions counted or not, contribution ("
            + present("contribution", CONTRIBUTION_LABELS) + ").")


def _signed(v: float, digits: int) -> str:
    return "–" if not np.isfinite(v) else f"{v:+.{digits}f}"


def _interval(lo: float, hi: float, digits: int) -> str:
    return f"[{_signed(lo, digits)}, {_signed(hi, digits)}]"


def _cell(r) -> str:
    mark = MARKS.get(r.verdict, "–")
    return (f"{r.fc_added_mean:+.1f} {_interval(r.fc_added_ci_low, r.fc_added_ci_high, 1)} / "
            f"{r.objects_added_mean:+.2f} {_interval(r.objects_added_ci_low, r.objects_added_ci_high, 2)} {mark}")


def base_row(sens: pd.DataFrame, base: tuple[str, str, str], primary: str) -> pd.Series | None:
    """The sensitivity row of the base reading: its FC mode, widths and G_real source, ``primary``,
    collisions not counted, by difference (None when the table has no such row)."""
    if sens.empty:
        return None
    m = ((sens["fc_mode"] == base[0]) & (sens["widths"] == base[1]) & (sens["real_source"] == base[2])
         & (sens["branch"] == primary) & ~sens["collisions"] & (sens["contribution"] == "difference"))
    return sens[m].iloc[0] if m.any() else None


def describe_reading(fc_mode: str, widths: str, real_source: str, branch: str) -> str:
    g_real = "G_real from the splat's renders" if real_source == REAL_SOURCES[0] else "G_real from the camera's images"
    return (f"{FC_MODE_LABELS.get(fc_mode, fc_mode)}, {WIDTH_LABELS.get(widths, widths)}, {g_real}, branch {branch}, "
            "collisions not counted, by difference")


def _base_or_none(sens: pd.DataFrame, primary: str, base: tuple[str, str, str]) -> tuple[str, pd.Series | None]:
    """(the branch the answer speaks of, its base-reading row): ``primary``, or the first testable branch
    the table has when ``primary`` is missing."""
    r = base_row(sens, base, primary)
    if r is None and not sens.empty:
        for b in dict.fromkeys(sens["branch"]):
            if (r := base_row(sens, base, b)) is not None and bool(r.testable):
                return b, r
    return primary, r


def _verdict_words(verdict: str) -> str:
    return {HOLDS: "holds", DOES_NOT_HOLD: "does not hold", INCONCLUSIVE: "is inconclusive"}.get(verdict, verdict)


def verdict_sentence(sens: pd.DataFrame, primary: str = "nms",
                     base: tuple[str, str, str] = (FC_MODES[0], WIDTHS[0], REAL_SOURCES[0])) -> str:
    """report.md's first sentence: over how many scenes, the verdict of the base reading (the
    sensitivity rules, docs/evaluate.md, The verdict) and its gains with their 95 % intervals."""
    if sens.empty:
        return "**No scene finished, so the novel views' contribution could not be measured.**"
    branch, r = _base_or_none(sens, primary, base)
    n = int(sens["n_scenes"].max())
    if r is None:
        return (f"**Over {n_scenes(n)}, the base reading has no row in the sensitivity table**, so the run "
                "gives no verdict (see the section on the paper's open choices).")
    return (f"**Over {n_scenes(int(r.n_scenes))}, the paper's conclusion that novel views add force-closure grasps "
            f"and covered objects {_verdict_words(r.verdict)}** under the base reading ({branch} branch): "
            f"real+nvs has {r.fc_added_mean:+.1f} force-closure grasps per scene more than real (95 % interval "
            f"{_signed(r.fc_added_ci_low, 1)} to {_signed(r.fc_added_ci_high, 1)}, sign test p = {r.fc_added_p:.3f}) "
            f"and {r.objects_added_mean:+.2f} covered objects (95 % interval {_signed(r.objects_added_ci_low, 2)} "
            f"to {_signed(r.objects_added_ci_high, 2)}, p = {r.objects_added_p:.3f}).")


def verdict_details(sens: pd.DataFrame, primary: str = "nms",
                    base: tuple[str, str, str] = (FC_MODES[0], WIDTHS[0], REAL_SOURCES[0])) -> str:
    """The paragraph under the answer table: what the base reading is, why an inconclusive verdict is
    one, and how the testable readings of the sensitivity section come out ("" without rows)."""
    if sens.empty:
        return ""
    branch, r = _base_or_none(sens, primary, base)
    c = verdict_counts(sens)
    parts = []
    if r is not None:
        parts.append(f"The base reading: {describe_reading(base[0], base[1], base[2], branch)}.")
        if r.verdict == INCONCLUSIVE:
            parts.append(f"With {n_scenes(int(r.n_scenes))} the paired test cannot reach 5 %: it needs at least "
                         f"{int(r.scenes_needed)}.")
    rest = len(sens) - c["testable"]
    parts.append(f"Over all {c['testable']} testable readings (the section on the paper's open choices) the "
                 f"conclusion holds under {c[HOLDS]}, does not hold under {c[DOES_NOT_HOLD]} and is inconclusive "
                 f"under {c[INCONCLUSIVE]}; {rest} more readings are ≥ 0 by construction and not counted.")
    return " ".join(parts)


def answer_table(sens: pd.DataFrame, contrib: pd.DataFrame, branches: Sequence[str],
                 base: tuple[str, str, str] = (FC_MODES[0], WIDTHS[0], REAL_SOURCES[0])) -> pd.DataFrame:
    """The compact table under the answer: per branch, under the base reading (by difference, collisions
    not counted), the FC grasps and covered objects added per scene with their 95 % intervals, in how
    many scenes coverage grew, and the verdict (– where the gain is ≥ 0 by construction)."""
    rows = []
    for b in branches:
        r = base_row(sens, base, b)
        cb = contrib[contrib["branch"] == b] if len(contrib) else contrib
        if r is None or cb.empty:
            continue
        rows.append({
            "branch": b,
            "FC grasps added / scene [95 %]": f"{r.fc_added_mean:+.1f} {_interval(r.fc_added_ci_low, r.fc_added_ci_high, 1)}",
            "objects added / scene [95 %]":
                f"{r.objects_added_mean:+.2f} {_interval(r.objects_added_ci_low, r.objects_added_ci_high, 2)}",
            "coverage grew in": f"{int((cb['covered_gain'] > 0).sum())} of {n_scenes(len(cb))}",
            "verdict": f"{MARKS[r.verdict]} {r.verdict}" if r.verdict in MARKS else "– (≥ 0 always)",
        })
    return pd.DataFrame(rows)


def _reading_label(key: tuple, varying: Sequence[bool]) -> str:
    """A row's reading, naming only the choices that vary over the table (the legend names the others)."""
    fc_mode, widths, real_source, collisions, contribution = key
    parts = [FC_MODE_LABELS.get(fc_mode, fc_mode).split(" (")[0], WIDTH_LABELS.get(widths, widths),
             "G_real: renders" if real_source == REAL_SOURCES[0] else "G_real: camera",
             "collisions counted" if collisions else "collisions not counted",
             CONTRIBUTION_LABELS.get(contribution, contribution)]
    return " · ".join(p for p, v in zip(parts, varying, strict=True) if v)


def sensitivity_markdown(sens: pd.DataFrame, branches: Sequence[str]) -> list[str]:
    """report.md's sensitivity section: the rules and the readings present, then one row per reading of
    the FC mode, widths, G_real's images, collisions and contribution, one column per branch (the NMS
    angle is a branch)."""
    out = ["## How much the answer depends on the paper's open choices", ""]
    if sens.empty:
        return [*out, "_(no finished scenes)_", ""]
    c = verdict_counts(sens)
    out += [f"Testable readings: {c['testable']}; hold: {c[HOLDS]}, do not hold: {c[DOES_NOT_HOLD]}, inconclusive: "
            f"{c[INCONCLUSIVE]}. " + SENSITIVITY_RULES, "", readings_legend(sens), ""]
    keys = ["fc_mode", "widths", "real_source", "collisions", "contribution"]
    rows = []
    varying = [sens[k].nunique() > 1 for k in keys]
    for key, g in sens.groupby(keys, sort=False):
        cells = {r.branch: _cell(r) for r in g.itertuples(index=False)}
        rows.append({"reading": _reading_label(key, varying), **{b: cells.get(b, "") for b in branches if b in cells}})
    return [*out, markdown_table(pd.DataFrame(rows).fillna("")), ""]
