"""Per-set counts and object coverage from an evaluation table."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

__all__ = ["SUMMARY_COLUMNS", "summarize"]

SUMMARY_COLUMNS = [
    "set", "n_grasps", "n_fc", "n_fc_collision_free", "n_objects",
    "n_covered", "coverage", "n_covered_collision_free", "coverage_collision_free",
]


def summarize(table: pd.DataFrame, object_ids: Sequence[int], sets: Sequence[str]) -> pd.DataFrame:
    """One row per set: grasp counts, force-closure counts and coverage.

    coverage = (objects owning at least one FC grasp of the set) / (objects in the scene);
    ``*_collision_free`` the same with FC and collision-free grasps. Sets listed in ``sets`` come
    first (with zero counts when empty), then any other set found in the table. When collision
    was not checked (``collision`` is <NA>), the collision-free figures are <NA>.

    Args:
        table: evaluation table with columns set, owner_object_id, fc, fc_collision_free.
        object_ids: ids of every object in the scene.
        sets: set names in report order.
    """
    n_obj = len(object_ids)
    names = list(sets) + [s for s in pd.unique(table["set"]) if s not in sets]
    checked = not table["fc_collision_free"].isna().any()
    rows = []
    for name in names:
        t = table[table["set"] == name]
        fc = t["fc"].to_numpy(bool)
        covered = len(np.unique(t["owner_object_id"].to_numpy()[fc]))
        row = {
            "set": name, "n_grasps": len(t), "n_fc": int(fc.sum()), "n_objects": n_obj,
            "n_covered": covered, "coverage": covered / n_obj if n_obj else np.nan,
        }
        if checked:
            fcf = t["fc_collision_free"].to_numpy(bool)
            cf = len(np.unique(t["owner_object_id"].to_numpy()[fcf]))
            row.update(n_fc_collision_free=int(fcf.sum()), n_covered_collision_free=cf,
                       coverage_collision_free=cf / n_obj if n_obj else np.nan)
        else:
            row.update(n_fc_collision_free=pd.NA, n_covered_collision_free=pd.NA, coverage_collision_free=np.nan)
        rows.append(row)
    out = pd.DataFrame(rows, columns=SUMMARY_COLUMNS)
    for c in ("n_grasps", "n_fc", "n_fc_collision_free", "n_objects", "n_covered", "n_covered_collision_free"):
        out[c] = out[c].astype("Int64")
    out["set"] = out["set"].astype(str)
    return out
