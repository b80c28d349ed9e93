"""Per-set counts and object coverage from an evaluation table."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

__all__ = ["SUMMARY_COLUMNS", "summarize"]

SUMMARY_COLUMNS = [
    "set", "n_grasps", "n_fc", "n_fc_collision_free", "n_objects",
    "n_covered", "coverage", "n_covered_collision_free", "coverage_collision_free",
    "n_fc_novel", "n_covered_novel_only", "n_fc_collision_free_novel", "n_covered_collision_free_novel_only",
]
#: Integer count columns of the summary (nullable: <NA> where not computed).
_COUNTS = ("n_grasps", "n_fc", "n_fc_collision_free", "n_objects", "n_covered", "n_covered_collision_free",
           "n_fc_novel", "n_covered_novel_only", "n_fc_collision_free_novel", "n_covered_collision_free_novel_only")


def _provenance(owner: np.ndarray, ok: np.ndarray, novel: np.ndarray) -> tuple[int, int]:
    """(grasps passing ``ok`` from novel views, objects only novel-view grasps passing ``ok`` cover)."""
    by_novel = set(np.unique(owner[ok & novel]).tolist())
    by_real = set(np.unique(owner[ok & ~novel]).tolist())
    return int((ok & novel).sum()), len(by_novel - by_real)


def summarize(table: pd.DataFrame, object_ids: Sequence[int], sets: Sequence[str],
              view_kind: np.ndarray | None = None) -> pd.DataFrame:
    """One row per set: grasp counts, force-closure counts and coverage, and what novel views add by provenance.

    coverage = (objects owning at least one FC grasp of the set) / (objects in the scene);
    ``*_collision_free`` the same with FC and collision-free grasps. Provenance (the grasp's view is
    novel, ``view_kind``): ``n_fc_novel`` = FC grasps of the set detected in a novel view,
    ``n_covered_novel_only`` = objects whose FC grasps in the set all come from novel views (covered
    only thanks to them); the same ``*_collision_free*``. In ``real+nvs`` these are what the novel
    views contribute *by provenance* (docs/evaluate.md, Contributions). Only ``novel`` is novel:
    grasps of kind ``oracle`` (the dataset's images at the novel viewpoints) count as not novel, so
    in ``oracle`` and ``real+oracle`` the provenance figures are 0. Sets listed in ``sets``
    come first (with zero counts when empty), then any other set found in the table. When collision
    was not checked (``collision`` is <NA>), the collision-free figures are <NA>; without
    ``view_kind`` the provenance figures are.

    Args:
        table: evaluation table with columns set, owner_object_id, fc, fc_collision_free.
        object_ids: ids of every object in the scene.
        sets: set names in report order.
        view_kind: per table row, ``real``, ``novel`` or ``oracle`` (the post-processed grasps' ``view_kind``).
    """
    n_obj = len(object_ids)
    names = list(sets) + [s for s in pd.unique(table["set"]) if s not in sets]
    checked = not table["fc_collision_free"].isna().any()
    novel_all = None if view_kind is None else np.asarray(view_kind).astype(str) == "novel"
    if novel_all is not None and len(novel_all) != len(table):
        raise ValueError(f"view_kind: {len(novel_all)} entries for {len(table)} table rows")
    set_col = table["set"].to_numpy()
    rows = []
    for name in names:
        sel = set_col == name
        t = table[sel]
        fc = t["fc"].to_numpy(bool)
        owner = t["owner_object_id"].to_numpy()
        covered = len(np.unique(owner[fc]))
        row = {
            "set": name, "n_grasps": len(t), "n_fc": int(fc.sum()), "n_objects": n_obj,
            "n_covered": covered, "coverage": covered / n_obj if n_obj else np.nan,
        }
        fcf = t["fc_collision_free"].to_numpy(bool) if checked else None
        if fcf is not None:
            cf = len(np.unique(owner[fcf]))
            row.update(n_fc_collision_free=int(fcf.sum()), n_covered_collision_free=cf,
                       coverage_collision_free=cf / n_obj if n_obj else np.nan)
        else:
            row.update(n_fc_collision_free=pd.NA, n_covered_collision_free=pd.NA, coverage_collision_free=np.nan)
        if novel_all is not None:
            novel = novel_all[sel]
            row["n_fc_novel"], row["n_covered_novel_only"] = _provenance(owner, fc, novel)
            if fcf is not None:
                row["n_fc_collision_free_novel"], row["n_covered_collision_free_novel_only"] = _provenance(
                    owner, fcf, novel)
        rows.append(row)
    out = pd.DataFrame(rows, columns=SUMMARY_COLUMNS)
    for c in _COUNTS:
        out[c] = out[c].astype("Int64")
    out["set"] = out["set"].astype(str)
    return out


def newly_covered(table: pd.DataFrame, base: str = "real", extended: str = "real+nvs") -> tuple[int, object]:
    """Objects the ``extended`` set covers that ``base`` does not: |C(extended) \\ C(base)|, where C(set)
    is the objects owning at least one FC grasp of the set (as ``n_covered``); then the same with FC
    and collision-free grasps (<NA> when collision was not checked).

    Unlike ``n_covered_novel_only`` (objects whose FC grasps in the extended set all come from novel
    views), this compares the two sets as post-processed: an object a real-view grasp covers in
    ``real`` but whose real-view grasps NMS suppressed in ``real+nvs`` in favour of a novel one counts
    there, not here (docs/evaluate.md, Contributions).
    """
    set_col = table["set"].to_numpy()
    owner = table["owner_object_id"].to_numpy()
    checked = not table["fc_collision_free"].isna().any()

    def covered(name: str, col: str) -> set:
        sel = set_col == name
        return set(np.unique(owner[sel][table[col].to_numpy(bool)[sel]]).tolist())

    n = len(covered(extended, "fc") - covered(base, "fc"))
    n_free = len(covered(extended, "fc_collision_free") - covered(base, "fc_collision_free")) if checked else pd.NA
    return n, n_free
