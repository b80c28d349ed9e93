"""The readings of the paper's terms, and how much its conclusion depends on each (docs/evaluate.md, Readings).

The paper leaves five choices open (docs/evaluate.md has the sources); each has two defensible
readings:

======================  ===========================================  ===================================
choice                  readings                                     where it is decided
======================  ===========================================  ===================================
force-closure mode      ``strict`` / ``graspnetapi``                 ``evaluate.mode`` (eval stage)
collisions              not counted / counted (collision-free FC)    the eval table (both are there)
pose-NMS angle          15° (branch ``nms``) / 30° (``nms30``)       the post-processing branches
"contributed by"        difference / provenance                      the contributions table (both)
grasp widths            re-estimated / the network's own             ``detect.contact_graspnet.widths``
======================  ===========================================  ===================================

Three of them are read off one run's tables. The two that change what is computed — the FC mode
and the widths — need the run's stages again with the other setting: :func:`alternative_readings`
lists those configurations; the flow runs them after a scene's base run, and the artifact store
shares everything upstream (the graspnetapi reading recomputes only the evaluations, the network
widths reading the detections and what follows). :func:`sensitivity_table` then crosses all five
choices.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from nvsgrasp.config import PipelineConfig

#: The two readings of the stage-computed choices; the first of each is what a default config runs.
FC_MODES = ("strict", "graspnetapi")
WIDTHS = ("reestimated", "network")
#: The table-derived choices: (collisions counted?, contribution reading) -> the contributions table's
#: (FC grasps added, objects added) columns (nvsgrasp.report.contributions_table).
CONTRIBUTION_COLUMNS: dict[tuple[bool, str], tuple[str, str]] = {
    (False, "difference"): ("fc_gain", "covered_gain"),
    (True, "difference"): ("fc_collision_free_gain", "covered_collision_free_gain"),
    (False, "provenance"): ("fc_novel", "covered_novel_only"),
    (True, "provenance"): ("fc_collision_free_novel", "covered_collision_free_novel_only"),
}
#: Columns of :func:`sensitivity_table`.
SENSITIVITY_COLUMNS = [
    "fc_mode", "widths", "branch", "collisions", "contribution", "n_scenes",
    "fc_added_mean", "fc_added_median", "fc_added_positive",
    "objects_added_mean", "objects_added_median", "objects_added_positive", "holds",
]


@dataclass(frozen=True)
class Reading:
    """One configuration of the stage-computed choices.

    Attributes:
        fc_mode: ``evaluate.mode`` of the reading.
        widths: ``detect.contact_graspnet.widths`` of the reading (``reestimated`` for other detectors).
        overrides: nested config overrides that turn the base config into this reading ({} for the base).
    """

    fc_mode: str
    widths: str
    overrides: Mapping[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """``graspnetapi``, ``network widths``, ``graspnetapi, network widths`` ("" for strict, re-estimated)."""
        parts = ([self.fc_mode] if self.fc_mode != FC_MODES[0] else []) + (
            [f"{self.widths} widths"] if self.widths != WIDTHS[0] else [])
        return ", ".join(parts)


def base_reading(cfg: PipelineConfig | Mapping[str, Any]) -> Reading:
    """The reading a config itself computes; also from a config as plain data (a run.json's, where fields
    that did not exist yet read as their first reading)."""
    data = cfg.model_dump(mode="json") if isinstance(cfg, PipelineConfig) else cfg
    detect = data.get("detect", {})
    cgn = detect.get("detector", "contact_graspnet") == "contact_graspnet"
    widths = detect.get("contact_graspnet", {}).get("widths", WIDTHS[0]) if cgn else WIDTHS[0]
    return Reading(data.get("evaluate", {}).get("mode", FC_MODES[0]), widths)


def alternative_readings(cfg: PipelineConfig) -> list[Reading]:
    """The other readings of the FC mode and (for Contact-GraspNet, the only detector with both) the
    widths, each with the overrides that make it from ``cfg``: three for Contact-GraspNet, one otherwise."""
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
                over["evaluate"] = {"mode": m}
            if w != base.widths:
                # It detects again anyway; G_oracle is left out: the sensitivity table reads real and
                # real+nvs only, and the oracle images would double its detections.
                over["detect"] = {"contact_graspnet": {"widths": w}, "oracle": False}
            out.append(Reading(m, w, over))
    return out


def prerequisites(reading: Reading, readings: Sequence[Reading]) -> list[Reading]:
    """The readings among ``readings`` that change a strict part of what ``reading`` changes: run them
    first and ``reading`` finds what it shares with them in the cache (graspnetapi with network widths
    reuses the network-widths reading's detections instead of computing them beside it)."""
    mine = set(reading.overrides)
    return [r for r in readings if r is not reading and set(r.overrides) < mine]


def _stats(v: np.ndarray) -> tuple[float, float, float]:
    return float(np.mean(v)), float(np.median(v)), float(np.mean(v > 0))


def sensitivity_table(contributions: Mapping[tuple[str, str], pd.DataFrame], branches: Sequence[str]) -> pd.DataFrame:
    """Every reading crossed: (FC mode, widths) from ``contributions``, then branch, collisions, contribution.

    Args:
        contributions: (fc_mode, widths) -> that reading's contributions table
            (nvsgrasp.report.contributions_table: one row per scene and branch).
        branches: branches in display order (the NMS angle is the branch: nms = 15°, nms30 = 30°).

    Returns:
        One row per reading, columns :data:`SENSITIVITY_COLUMNS`: over the scenes, the mean and median
        FC grasps and objects the novel views add and the fraction of scenes where each is > 0;
        ``holds`` = the paper's conclusion holds under that reading: on average the novel views add
        force-closure grasps *and* covered objects (both means > 0). Readings are compared on the
        scenes every reading finished.
    """
    rows = []
    common: set[str] | None = None
    for table in contributions.values():
        s = set(table["scene"])
        common = s if common is None else common & s
    for (mode, widths), table in contributions.items():
        t = table[table["scene"].isin(common or set())]
        for branch in branches:
            tb = t[t["branch"] == branch]
            if tb.empty:
                continue
            for (collisions, reading), (fc_col, obj_col) in CONTRIBUTION_COLUMNS.items():
                fc = _stats(tb[fc_col].to_numpy(np.float64))
                obj = _stats(tb[obj_col].to_numpy(np.float64))
                rows.append({"fc_mode": mode, "widths": widths, "branch": branch, "collisions": collisions,
                             "contribution": reading, "n_scenes": len(tb),
                             "fc_added_mean": fc[0], "fc_added_median": fc[1], "fc_added_positive": fc[2],
                             "objects_added_mean": obj[0], "objects_added_median": obj[1],
                             "objects_added_positive": obj[2], "holds": fc[0] > 0 and obj[0] > 0})
    out = pd.DataFrame(rows, columns=SENSITIVITY_COLUMNS)
    return out.astype({"n_scenes": "int64", "collisions": bool, "holds": bool})
