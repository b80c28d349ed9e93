"""The readings of the paper's terms, and how much its conclusion depends on each (docs/evaluate.md, Readings).

The paper leaves several choices open (docs/evaluate.md has the sources); each has defensible
readings:

======================  ==============================================  ===================================
choice                  readings                                        where it is decided
======================  ==============================================  ===================================
force-closure mode      ``strict`` / ``graspnetapi`` (μ up to 1.2) /    ``evaluate.mode`` and
                        ``paper`` (graspnetAPI's rules, μ 0.2–1.0)      ``evaluate.graspnetapi_friction_coefficients``
collisions              not counted / counted (collision-free FC)       the eval table (both are there)
pose-NMS angle          15° (branch ``nms``) / 30° (``nms30``)          the post-processing branches
"contributed by"        difference / provenance / newly covered         the contributions table (all three)
grasp widths            re-estimated / the network's own                ``detect.contact_graspnet.widths``
G_real's images         the splat's renders (the paper) / the camera's  ``detect.real_source``
======================  ==============================================  ===================================

Three of them are read off one run's tables. The others change what is computed and need the
run's stages again with the other setting: :func:`alternative_readings` lists those
configurations; the flow runs them after a scene's base run, and the artifact store shares
everything upstream (an FC-mode reading recomputes only the evaluations, the network widths
reading the detections and what follows, the camera-images reading the real views' detections
and what follows). :func:`sensitivity_table` then crosses every choice and gives each reading a
paired verdict over the scenes (nvsgrasp.stats).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from nvsgrasp.config import EvaluateConfig, PipelineConfig
from nvsgrasp.stats import ALPHA, MIN_SCENES, bootstrap_mean_interval, sign_test_greater

#: The readings of the stage-computed choices; the first of each is what a default config runs.
FC_MODES = ("strict", "graspnetapi", "paper")
WIDTHS = ("reestimated", "network")
REAL_SOURCES = ("render", "dataset")
#: The paper's μ list (Dex-Net force closure, μ ∈ {0.2, ..., 1.0}; docs/evaluate.md, Readings): the
#: ``paper`` FC reading is graspnetAPI's rules with this list instead of graspnetAPI's own (up to 1.2).
PAPER_FRICTION_COEFFICIENTS = (0.2, 0.4, 0.6, 0.8, 1.0)
#: graspnetAPI's own μ list (its evaluation's default, the config's default).
GRASPNETAPI_FRICTION_COEFFICIENTS = tuple(EvaluateConfig().graspnetapi_friction_coefficients)
#: The table-derived choices: (collisions counted?, contribution reading) -> the contributions table's
#: (FC grasps added, objects added) columns (nvsgrasp.report.contributions_table). "newly covered"
#: counts objects only (|C(real+nvs) \ C(real)|); its FC column is provenance's.
CONTRIBUTION_COLUMNS: dict[tuple[bool, str], tuple[str, str]] = {
    (False, "difference"): ("fc_gain", "covered_gain"),
    (True, "difference"): ("fc_collision_free_gain", "covered_collision_free_gain"),
    (False, "provenance"): ("fc_novel", "covered_novel_only"),
    (True, "provenance"): ("fc_collision_free_novel", "covered_collision_free_novel_only"),
    (False, "newly covered"): ("fc_novel", "covered_new"),
    (True, "newly covered"): ("fc_collision_free_novel", "covered_collision_free_new"),
}
#: The verdicts of a reading (docs/evaluate.md, The verdict).
HOLDS, DOES_NOT_HOLD, INCONCLUSIVE, NOT_TESTABLE = "holds", "does not hold", "inconclusive", "not testable"
_QUANTITY_COLUMNS = ["mean", "median", "positive", "ci_low", "ci_high", "p", "n_nonzero"]
#: Columns of :func:`sensitivity_table`.
SENSITIVITY_COLUMNS = [
    "fc_mode", "widths", "real_source", "branch", "collisions", "contribution", "n_scenes",
    *(f"fc_added_{c}" for c in _QUANTITY_COLUMNS), *(f"objects_added_{c}" for c in _QUANTITY_COLUMNS),
    "testable", "verdict", "scenes_needed", "holds",
]


@dataclass(frozen=True)
class Reading:
    """One configuration of the stage-computed choices.

    Attributes:
        fc_mode: ``strict``, ``graspnetapi`` or ``paper`` (:func:`fc_mode_of`).
        widths: ``detect.contact_graspnet.widths`` of the reading (``reestimated`` for other detectors).
        real_source: ``detect.real_source`` of the reading.
        overrides: nested config overrides that turn the base config into this reading ({} for the base).
    """

    fc_mode: str
    widths: str
    real_source: str = REAL_SOURCES[0]
    overrides: Mapping[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> tuple[str, str, str]:
        return self.fc_mode, self.widths, self.real_source

    @property
    def name(self) -> str:
        """``graspnetapi``, ``network widths``, ``G_real from the camera``, ... ("" for the default reading)."""
        parts = ([self.fc_mode] if self.fc_mode != FC_MODES[0] else []) + (
            [f"{self.widths} widths"] if self.widths != WIDTHS[0] else []) + (
            ["G_real from the camera"] if self.real_source != REAL_SOURCES[0] else [])
        return ", ".join(parts)


def fc_mode_of(evaluate: Mapping[str, Any]) -> str:
    """The FC reading of an evaluate section as plain data: ``strict``; ``paper`` for graspnetapi mode
    with the paper's μ list; else ``graspnetapi``."""
    mode = evaluate.get("mode", FC_MODES[0])
    mu = tuple(float(m) for m in evaluate.get("graspnetapi_friction_coefficients", GRASPNETAPI_FRICTION_COEFFICIENTS))
    return "paper" if mode == "graspnetapi" and mu == PAPER_FRICTION_COEFFICIENTS else mode


def _mode_overrides(fc_mode: str) -> dict[str, Any]:
    if fc_mode == "strict":
        return {"mode": "strict"}
    mu = PAPER_FRICTION_COEFFICIENTS if fc_mode == "paper" else GRASPNETAPI_FRICTION_COEFFICIENTS
    return {"mode": "graspnetapi", "graspnetapi_friction_coefficients": list(mu)}


def base_reading(cfg: PipelineConfig | Mapping[str, Any]) -> Reading:
    """The reading a config itself computes; also from a config as plain data (a run.json's, where fields
    that did not exist yet read as their first reading)."""
    data = cfg.model_dump(mode="json") if isinstance(cfg, PipelineConfig) else cfg
    detect = data.get("detect", {})
    cgn = detect.get("detector", "contact_graspnet") == "contact_graspnet"
    widths = detect.get("contact_graspnet", {}).get("widths", WIDTHS[0]) if cgn else WIDTHS[0]
    return Reading(fc_mode_of(data.get("evaluate", {})), widths, detect.get("real_source", REAL_SOURCES[0]))


def alternative_readings(cfg: PipelineConfig) -> list[Reading]:
    """The other readings of the FC mode crossed with (for Contact-GraspNet, the only detector with both)
    the widths, each with the overrides that make it from ``cfg``; then, with the base FC mode and
    widths, G_real from the camera's images (when the base detects it on renders)."""
    base = base_reading(cfg)
    modes = [base.fc_mode, *[m for m in FC_MODES if m != base.fc_mode]]
    widths = [base.widths]
    if cfg.detect.detector == "contact_graspnet":
        widths += [w for w in WIDTHS if w != base.widths]
    out = []
    for w in widths:
        for m in modes:
            if (m, w) == (base.fc_mode, base.widths):
                continue
            over: dict[str, Any] = {}
            if m != base.fc_mode:
                over["evaluate"] = _mode_overrides(m)
            if w != base.widths:
                # It detects again anyway; G_oracle is left out: the sensitivity table reads real and
                # real+nvs only, and the oracle images would double its detections.
                over["detect"] = {"contact_graspnet": {"widths": w}, "oracle": False}
            out.append(Reading(m, w, base.real_source, over))
    if base.real_source == "render":
        # G_oracle stays: the upper-bound section is drawn under this reading too.
        out.append(Reading(base.fc_mode, base.widths, "dataset", {"detect": {"real_source": "dataset"}}))
    return out


def _sub(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Whether every setting of ``a`` is in ``b`` with the same value (nested sections compared inside)."""
    for k, v in a.items():
        if k not in b:
            return False
        if isinstance(v, Mapping) and isinstance(b[k], Mapping):
            if not _sub(v, b[k]):
                return False
        elif v != b[k]:
            return False
    return True


def prerequisites(reading: Reading, readings: Sequence[Reading]) -> list[Reading]:
    """The readings among ``readings`` whose overrides are a strict part of ``reading``'s: run them first
    and ``reading`` finds what it shares with them in the cache (graspnetapi with network widths reuses
    the network-widths reading's detections instead of computing them beside it)."""
    return [r for r in readings if r is not reading and r.overrides != reading.overrides
            and _sub(r.overrides, reading.overrides)]


def is_testable(branch: str, contribution: str) -> bool:
    """Whether a row's gain can come out below 0: not by provenance or newly covered (counts of what the
    novel views bring, ≥ 0 by definition) and not the raw branch by difference (real+nvs is then a
    superset of real, so its counts are ≥ real's)."""
    return contribution == "difference" and branch != "raw"


def _quantity(prefix: str, v: np.ndarray) -> dict[str, float | int]:
    p, n_nonzero, _ = sign_test_greater(v)
    lo, hi = bootstrap_mean_interval(v)
    return {f"{prefix}_mean": float(np.mean(v)), f"{prefix}_median": float(np.median(v)),
            f"{prefix}_positive": float(np.mean(v > 0)), f"{prefix}_ci_low": lo, f"{prefix}_ci_high": hi,
            f"{prefix}_p": p, f"{prefix}_n_nonzero": n_nonzero}


def verdict(row: Mapping[str, Any]) -> str:
    """A reading's verdict from its row (docs/evaluate.md, The verdict): ``not testable`` (≥ 0 by
    construction), ``inconclusive`` (fewer scenes than the sign test needs to reach 5 %), ``holds``
    (for FC grasps and for objects: the interval's lower bound > 0 and p < 5 %), else ``does not hold``."""
    if not row["testable"]:
        return NOT_TESTABLE
    if row["n_scenes"] < MIN_SCENES:
        return INCONCLUSIVE
    ok = all(row[f"{q}_ci_low"] > 0 and row[f"{q}_p"] < ALPHA for q in ("fc_added", "objects_added"))
    return HOLDS if ok else DOES_NOT_HOLD


def sensitivity_table(contributions: Mapping[tuple[str, ...], pd.DataFrame], branches: Sequence[str]) -> pd.DataFrame:
    """Every reading crossed, with a paired verdict over the scenes (docs/evaluate.md, The verdict).

    Args:
        contributions: (fc_mode, widths[, real_source]) -> that reading's contributions table
            (nvsgrasp.report.contributions_table: one row per scene and branch).
        branches: branches in display order (the NMS angle is the branch: nms = 15°, nms30 = 30°).

    Returns:
        One row per (reading, branch, collisions, contribution), columns :data:`SENSITIVITY_COLUMNS`:
        over the scenes every reading finished, per quantity (FC grasps and objects the novel views
        add, per scene): mean, median, share of scenes > 0, the seeded bootstrap 95 % interval of
        the mean, the one-sided sign test's p and its number of non-zero scenes; ``testable``
        (:func:`is_testable`), ``verdict`` (:func:`verdict`), ``scenes_needed`` (the fewest scenes for
        which the test can reach 5 %), ``holds`` = verdict is ``holds``.
    """
    rows = []
    common: set[str] | None = None
    for table in contributions.values():
        s = set(table["scene"])
        common = s if common is None else common & s
    for key, table in contributions.items():
        mode, widths, source = (*key, REAL_SOURCES[0])[:3]
        t = table[table["scene"].isin(common or set())]
        for branch in branches:
            tb = t[t["branch"] == branch]
            if tb.empty:
                continue
            for (collisions, reading), (fc_col, obj_col) in CONTRIBUTION_COLUMNS.items():
                if fc_col not in tb.columns or obj_col not in tb.columns:
                    continue
                row = {"fc_mode": mode, "widths": widths, "real_source": source, "branch": branch,
                       "collisions": collisions, "contribution": reading, "n_scenes": len(tb),
                       **_quantity("fc_added", tb[fc_col].to_numpy(np.float64)),
                       **_quantity("objects_added", tb[obj_col].to_numpy(np.float64)),
                       "testable": is_testable(branch, reading), "scenes_needed": MIN_SCENES}
                row["verdict"] = verdict(row)
                row["holds"] = row["verdict"] == HOLDS
                rows.append(row)
    out = pd.DataFrame(rows, columns=SENSITIVITY_COLUMNS)
    ints = {c: "int64" for c in ("n_scenes", "fc_added_n_nonzero", "objects_added_n_nonzero", "scenes_needed")}
    return out.astype({**ints, "collisions": bool, "testable": bool, "holds": bool})


def verdict_counts(sens: pd.DataFrame) -> dict[str, int]:
    """How many testable readings hold, do not hold and are inconclusive (and how many are testable)."""
    t = sens[sens["testable"]] if len(sens) else sens
    v = t["verdict"].value_counts().to_dict() if len(t) else {}
    return {"testable": len(t), HOLDS: int(v.get(HOLDS, 0)), DOES_NOT_HOLD: int(v.get(DOES_NOT_HOLD, 0)),
            INCONCLUSIVE: int(v.get(INCONCLUSIVE, 0))}
