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
SENSITIVITY_LEGEND = (
    "Each reading is judged over the scenes by a paired test on the per-scene gain (real+nvs minus real): "
    "it **holds** (✓) when, for force-closure grasps and for covered objects, the seeded bootstrap 95 % "
    "interval of the mean gain lies above 0 and the one-sided sign test (ties dropped) gives p < 0.05; "
    f"**inconclusive** (?) with fewer than {MIN_SCENES} scenes, as the sign test cannot reach 5 % then "
    f"(0.5^{MIN_SCENES - 1} = {0.5 ** (MIN_SCENES - 1):.4f}); **does not hold** (✗) otherwise: the data do not "
    "support the gain at 5 %, which is not a proof of a loss. Rows whose gain is ≥ 0 by construction (the "
    "raw branch by difference, where real+nvs contains real; by provenance; newly covered) are "
    "descriptive (–) and not counted. Each cell: mean FC grasps added [95 % interval] / mean objects added "
    "[95 % interval]. Readings: FC mode (strict; graspnetAPI's rules with its μ list up to 1.2; the paper's "
    "μ list 0.2–1.0 with graspnetAPI's rules), grasp widths (re-estimated / the network's), G_real's images "
    "(the splat's renders as the paper / the camera's), branch (nms = pose-NMS at 15°, nms30 = at 30°, "
    "cluster, raw), collisions counted or not, contribution by difference, by provenance or newly covered "
    "(docs/evaluate.md, Readings and The verdict). Every p value and interval: sensitivity.parquet.")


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


def verdict_sentence(sens: pd.DataFrame, primary: str = "nms",
                     base: tuple[str, str, str] = (FC_MODES[0], WIDTHS[0], REAL_SOURCES[0])) -> str:
    """report.md's first lines: the verdict over the testable readings, then the base reading's gains
    with their intervals and its own verdict."""
    if sens.empty:
        return "**Verdict: none** — no scene finished, so no reading could be tested."
    c = verdict_counts(sens)
    n = int(sens["n_scenes"].max())
    rest = len(sens) - c["testable"]
    lead = (f"**Verdict over {n_scenes(n)}: the paper's conclusion holds under {c[HOLDS]} of {c['testable']} "
            f"testable readings, does not hold under {c[DOES_NOT_HOLD]} and is inconclusive under "
            f"{c[INCONCLUSIVE]}** ({rest} more readings are ≥ 0 by construction and not counted).")
    r = base_row(sens, base, primary)
    if r is None:
        return lead
    text = (f"Under the base reading ({describe_reading(base[0], base[1], base[2], primary)}) it "
            f"**{r.verdict if r.verdict != INCONCLUSIVE else 'is inconclusive'}**: the novel views add "
            f"{r.fc_added_mean:+.1f} force-closure grasps per scene (95 % interval "
            f"{_signed(r.fc_added_ci_low, 1)} to {_signed(r.fc_added_ci_high, 1)}, sign test p = "
            f"{r.fc_added_p:.3f}) and {r.objects_added_mean:+.2f} covered objects (95 % interval "
            f"{_signed(r.objects_added_ci_low, 2)} to {_signed(r.objects_added_ci_high, 2)}, p = {r.objects_added_p:.3f}).")
    if r.verdict == INCONCLUSIVE:
        text += (f" With {n_scenes(int(r.n_scenes))} the paired test cannot reach 5 %: it needs at least "
                 f"{int(r.scenes_needed)}.")
    return f"{lead} {text}"


def sensitivity_markdown(sens: pd.DataFrame, branches: Sequence[str]) -> list[str]:
    """report.md's sensitivity section: the rules, then one row per reading of the FC mode, widths, G_real's
    images, collisions and contribution, one column per branch (the NMS angle is a branch)."""
    out = ["## How much the answer depends on the paper's open choices", ""]
    if sens.empty:
        return [*out, "_(no finished scenes)_", ""]
    c = verdict_counts(sens)
    out += [f"Testable readings: {c['testable']}; hold: {c[HOLDS]}, do not hold: {c[DOES_NOT_HOLD]}, inconclusive: "
            f"{c[INCONCLUSIVE]}. " + SENSITIVITY_LEGEND, ""]
    keys = ["fc_mode", "widths", "real_source", "collisions", "contribution"]
    rows = []
    for key, g in sens.groupby(keys, sort=False):
        row = dict(zip(["FC mode", "widths", "G_real", "collisions counted", "contribution"], key))
        cells = {r.branch: _cell(r) for r in g.itertuples(index=False)}
        rows.append({**row, **{b: cells.get(b, "") for b in branches}})
    return [*out, markdown_table(pd.DataFrame(rows)), ""]
