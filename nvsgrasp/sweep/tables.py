"""The sweep's tables: the two inputs checked (points, costs), the derived quantities per (scene,
point, branch), the curves over scenes and the report's summary tables."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd

from nvsgrasp.postprocess import BRANCHES
from nvsgrasp.sweep.grid import NO_NOVEL, STRATEGIES, SWEEP_SETS, Grid, GridPoint

#: The columns that name a grid point.
POINT_KEYS = ["num_real", "num_novel", "strategy"]


#: The points table: one row per (scene, num_real, num_novel, strategy, branch, set).
POINTS_COLUMNS = ["scene", *POINT_KEYS, "branch", "set", "n_fc", "n_grasps", "n_covered", "n_objects"]


COUNT_COLUMNS = ["n_fc", "n_grasps", "n_covered", "n_objects"]


#: Compute seconds of a point's artifacts, as their manifests recorded them when computed.
SECONDS_COLUMNS = ["fit_s", "views_s", "render_s", "detect_novel_s", "detect_oracle_s"]


#: The costs table: one row per (scene, num_real, num_novel, strategy).
COSTS_COLUMNS = ["scene", *POINT_KEYS, "n_novel_views", *SECONDS_COLUMNS, "status", "error"]


STATUSES = ("completed", "failed")


#: What the novel views' compute is: the fit (whole), view selection, renders, detection on the renders.
NVS_COMPUTE_PARTS = ("fit_s", "views_s", "render_s", "detect_novel_s")


#: The derived quantities summarised over scenes (columns of the derived table, rows of the curves).
QUANTITIES = ("added_fc", "added_objects", "oracle_added_fc", "oracle_added_objects", "recovered_fc",
              "recovered_objects", "n_novel_views", *SECONDS_COLUMNS, "nvs_compute_s", "s_per_added_fc",
              "s_per_added_object", "camera_s", "camera_s_per_oracle_added_fc",
              "camera_s_per_oracle_added_object", "real_s", "real_s_per_oracle_added_fc")


def _require(df: pd.DataFrame, columns: Sequence[str], name: str) -> None:
    missing = [c for c in columns if c not in df.columns]
    if missing:
        raise ValueError(f"{name} table lacks column(s) {missing}; expected {list(columns)}")


def _int_column(df: pd.DataFrame, col: str, name: str, allow_na: pd.Series | None = None) -> pd.Series:
    """Column ``col`` as int64 (nullable Int64 when NaN is allowed where ``allow_na``), checked."""
    v = pd.to_numeric(df[col], errors="coerce").astype("float64")
    bad_type = v.isna() & df[col].notna()
    if bad_type.any():
        raise ValueError(f"{name} table, column {col!r}: {df.loc[bad_type, col].iloc[0]!r} is not a number")
    na = v.isna()
    if na.any() and (allow_na is None or (na & ~allow_na).any()):
        raise ValueError(f"{name} table, column {col!r}: missing value(s) in {int(na.sum())} row(s)")
    if (v[~na] != np.round(v[~na])).any():
        raise ValueError(f"{name} table, column {col!r}: {v[~na][v[~na] != np.round(v[~na])].iloc[0]} "
                         "is not an integer")
    if (v[~na] < 0).any():
        raise ValueError(f"{name} table, column {col!r}: negative value {v[~na][v[~na] < 0].iloc[0]:g}")
    return v.astype("Int64") if na.any() or allow_na is not None else v.astype("int64")


def _point_keys(df: pd.DataFrame, name: str, grid: Grid | None) -> pd.DataFrame:
    out = df.copy()
    out["scene"] = out["scene"].astype(str)
    for c in ("num_real", "num_novel"):
        out[c] = _int_column(out, c, name)
    strategy = out["strategy"].astype(object)
    strategy[out["num_novel"] == 0] = NO_NOVEL  # N = 0 is the same run whatever strategy it was given
    out["strategy"] = strategy.astype(str)
    unknown = ~out["strategy"].isin([*STRATEGIES, NO_NOVEL])
    if unknown.any():
        raise ValueError(f"{name} table: unknown strategy {out.loc[unknown, 'strategy'].iloc[0]!r}; "
                         f"known: {', '.join(STRATEGIES)} ({NO_NOVEL!r} with num_novel = 0)")
    bad = (out["strategy"] == NO_NOVEL) & (out["num_novel"] > 0)
    if bad.any():
        raise ValueError(f"{name} table: strategy {NO_NOVEL!r} with num_novel = {out.loc[bad, 'num_novel'].iloc[0]}")
    if grid is not None and len(out):
        keys = set(map(tuple, out[POINT_KEYS].drop_duplicates().itertuples(index=False)))
        allowed = {(p.num_real, p.num_novel, p.strategy) for p in grid.points()}
        outside = sorted(keys - allowed)
        if outside:
            labels = [GridPoint(*k).label for k in outside[:5]]
            raise ValueError(f"{name} table: {len(outside)} point(s) outside the grid {grid.to_dict()}: "
                             + ", ".join(labels) + (", …" if len(outside) > 5 else ""))
    return out


def _unique(df: pd.DataFrame, keys: list[str], name: str) -> None:
    dup = df.duplicated(keys, keep=False)
    if dup.any():
        row = df.loc[dup, keys].iloc[0]
        raise ValueError(f"{name} table: more than one row for " + ", ".join(f"{k}={row[k]!r}" for k in keys)
                         + " (N = 0 rows count as one, whatever their strategy)")


def validate_points(points: pd.DataFrame, grid: Grid | None = None) -> pd.DataFrame:
    """The points table checked and normalised: :data:`POINTS_COLUMNS` in that order, counts int64,
    strategy ``none`` wherever num_novel = 0, one row per (scene, point, branch, set), sets among
    :data:`SWEEP_SETS` and, with ``grid``, every point in the grid.

    Raises:
        ValueError: naming the missing column, the bad value or the duplicated row.
    """
    _require(points, POINTS_COLUMNS, "points")
    out = _point_keys(points[POINTS_COLUMNS], "points", grid)
    out["branch"] = out["branch"].astype(str)
    out["set"] = out["set"].astype(str)
    unknown = ~out["set"].isin(SWEEP_SETS)
    if unknown.any():
        raise ValueError(f"points table: unknown set {out.loc[unknown, 'set'].iloc[0]!r}; "
                         f"known: {', '.join(SWEEP_SETS)}")
    for c in COUNT_COLUMNS:
        out[c] = _int_column(out, c, "points")
    _unique(out, ["scene", *POINT_KEYS, "branch", "set"], "points")
    return out.reset_index(drop=True)


def validate_costs(costs: pd.DataFrame, grid: Grid | None = None) -> pd.DataFrame:
    """The costs table checked and normalised: :data:`COSTS_COLUMNS` in that order, seconds float64
    (NaN = not recorded), n_novel_views Int64 (may be missing only on failed rows), status one of
    :data:`STATUSES`, error a string or None, one row per (scene, point).

    Raises:
        ValueError: naming the missing column, the bad value or the duplicated row.
    """
    _require(costs, COSTS_COLUMNS, "costs")
    out = _point_keys(costs[COSTS_COLUMNS], "costs", grid)
    out["status"] = out["status"].astype(str)
    bad = ~out["status"].isin(STATUSES)
    if bad.any():
        raise ValueError(f"costs table, column 'status': {out.loc[bad, 'status'].iloc[0]!r}; "
                         f"expected one of {', '.join(STATUSES)}")
    out["n_novel_views"] = _int_column(out, "n_novel_views", "costs", allow_na=out["status"] == "failed")
    for c in SECONDS_COLUMNS:
        v = pd.to_numeric(out[c], errors="coerce").astype("float64")
        if (v.isna() & out[c].notna()).any():
            raise ValueError(f"costs table, column {c!r}: {out.loc[v.isna() & out[c].notna(), c].iloc[0]!r} "
                             "is not a number")
        if (v < 0).any():
            raise ValueError(f"costs table, column {c!r}: negative seconds {v[v < 0].iloc[0]:g}")
        out[c] = v
    out["error"] = [None if e is None or (isinstance(e, float) and np.isnan(e)) else str(e) for e in out["error"]]
    out["error"] = out["error"].astype(object)
    _unique(out, ["scene", *POINT_KEYS], "costs")
    return out.reset_index(drop=True)


def _ratio(num: pd.Series, den: pd.Series) -> pd.Series:
    """num / den where den > 0, NaN elsewhere (also where either is NaN)."""
    num, den = num.astype("float64"), den.astype("float64")
    return (num / den.where(den > 0)).astype("float64")


DERIVED_COLUMNS = ["scene", *POINT_KEYS, "branch", "status", "n_objects", "n_fc_real", "n_fc_real_nvs",
                   "n_fc_real_oracle", "n_covered_real", "n_covered_real_nvs", "n_covered_real_oracle",
                   *QUANTITIES]


def derived_table(points: pd.DataFrame, costs: pd.DataFrame, camera_move_s: float = 2.0) -> pd.DataFrame:
    """Per (scene, point, branch) with counts: what the novel views add, the upper bound and the cost.

    * ``added_fc = n_fc(real+nvs) − n_fc(real)``, ``added_objects = n_covered(real+nvs) − n_covered(real)``;
    * ``oracle_added_fc``, ``oracle_added_objects``: the same with real+oracle (NaN without an oracle set);
    * ``recovered_fc = added_fc / oracle_added_fc`` (objects likewise), NaN where the oracle added ≤ 0;
    * ``nvs_compute_s = fit_s + views_s + render_s + detect_novel_s`` (the fit charged whole to each point);
    * ``s_per_added_fc = nvs_compute_s / added_fc`` (objects likewise), NaN where added ≤ 0;
    * ``camera_s = n_novel_views × camera_move_s``; ``camera_s_per_oracle_added_fc = camera_s /
      oracle_added_fc`` (objects likewise), NaN where the oracle added ≤ 0;
    * ``real_s = camera_s + detect_oracle_s`` (the moves and the detection on the images taken there),
      ``real_s_per_oracle_added_fc = real_s / oracle_added_fc``: the real camera's whole cost.

    At N = 0 a missing real+nvs or real+oracle set is taken to be the real set (nothing added). The
    status comes from the costs table (a point with counts and no costs row: completed, costs NaN).
    Float columns are float64 with NaN; counts of a missing set are NaN too.
    """
    if not np.isfinite(camera_move_s) or camera_move_s < 0:
        raise ValueError(f"camera_move_s must be a finite number of seconds ≥ 0, got {camera_move_s!r}")
    p, c = validate_points(points), validate_costs(costs)
    keys = ["scene", *POINT_KEYS, "branch"]
    if p.empty:
        return pd.DataFrame({col: pd.Series(dtype="object" if col in ("scene", "strategy", "branch", "status")
                                            else "float64") for col in DERIVED_COLUMNS})
    wide = p.set_index([*keys, "set"])[["n_fc", "n_covered", "n_objects"]].unstack("set")

    def count(q: str, s: str) -> pd.Series:
        return wide[(q, s)].astype("float64") if (q, s) in wide.columns else pd.Series(np.nan, index=wide.index)

    n0 = wide.index.get_level_values("num_novel") == 0
    d = pd.DataFrame(index=wide.index)
    d["n_objects"] = count("n_objects", "real")
    for q, stem in (("n_fc", "n_fc"), ("n_covered", "n_covered")):
        real = count(q, "real")
        d[f"{stem}_real"] = real
        for s, suffix in (("real+nvs", "real_nvs"), ("real+oracle", "real_oracle")):
            v = count(q, s)
            d[f"{stem}_{suffix}"] = v.where(~(n0 & v.isna()), real)
    d["added_fc"] = d["n_fc_real_nvs"] - d["n_fc_real"]
    d["added_objects"] = d["n_covered_real_nvs"] - d["n_covered_real"]
    d["oracle_added_fc"] = d["n_fc_real_oracle"] - d["n_fc_real"]
    d["oracle_added_objects"] = d["n_covered_real_oracle"] - d["n_covered_real"]
    d["recovered_fc"] = _ratio(d["added_fc"], d["oracle_added_fc"])
    d["recovered_objects"] = _ratio(d["added_objects"], d["oracle_added_objects"])
    d = d.reset_index().merge(c, on=["scene", *POINT_KEYS], how="left")
    d["status"] = d["status"].fillna("completed").astype(str)
    d["n_novel_views"] = d["n_novel_views"].astype("float64")
    d["nvs_compute_s"] = d[list(NVS_COMPUTE_PARTS)].sum(axis=1, skipna=False)
    d["s_per_added_fc"] = _ratio(d["nvs_compute_s"], d["added_fc"])
    d["s_per_added_object"] = _ratio(d["nvs_compute_s"], d["added_objects"])
    d["camera_s"] = d["n_novel_views"] * float(camera_move_s)
    d["camera_s_per_oracle_added_fc"] = _ratio(d["camera_s"], d["oracle_added_fc"])
    d["camera_s_per_oracle_added_object"] = _ratio(d["camera_s"], d["oracle_added_objects"])
    d["real_s"] = d["camera_s"] + d["detect_oracle_s"]
    d["real_s_per_oracle_added_fc"] = _ratio(d["real_s"], d["oracle_added_fc"])
    return _sort(d[DERIVED_COLUMNS], ["scene", *POINT_KEYS, "branch"])


def branch_order(branches: Iterable[str]) -> list[str]:
    """The registry's order (nvsgrasp.postprocess.BRANCHES), then any other branch by name."""
    known = list(BRANCHES)
    return sorted(set(branches), key=lambda b: (known.index(b) if b in known else len(known), b))


def _sort(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    order = {"strategy": {s: i for i, s in enumerate((NO_NOVEL, *STRATEGIES))},
             "branch": {b: i for i, b in enumerate(branch_order(df["branch"]))} if "branch" in df else {},
             "quantity": {q: i for i, q in enumerate(QUANTITIES)}}

    def key(col: pd.Series) -> pd.Series:
        return col.map(order[col.name]) if col.name in order else col

    return df.sort_values(by, key=key, ignore_index=True, kind="stable")


def curves_table(derived: pd.DataFrame, grid: Grid) -> pd.DataFrame:
    """Median, 25th and 75th percentile (linear interpolation) and number of scenes, over the scenes
    with a finite value, per (branch, num_real, strategy, num_novel, quantity), completed points only;
    the N = 0 rows replicated to every strategy of ``grid``. Combinations without any finite value
    have no row."""
    cols = ["branch", "num_real", "strategy", "num_novel", "quantity", "median", "q25", "q75", "n_scenes"]
    d = derived[derived["status"] == "completed"] if len(derived) else derived
    if d.empty:
        return pd.DataFrame({c: pd.Series(dtype="object" if c in ("branch", "strategy", "quantity") else
                                          "int64" if c in ("num_real", "num_novel", "n_scenes") else "float64")
                             for c in cols})
    d = grid.expand(d)
    long = d.melt(id_vars=["branch", "num_real", "strategy", "num_novel", "scene"], value_vars=list(QUANTITIES),
                  var_name="quantity", value_name="value")
    long["value"] = long["value"].astype("float64")
    long = long[np.isfinite(long["value"])]
    g = long.groupby(["branch", "num_real", "strategy", "num_novel", "quantity"], sort=False)["value"]
    out = pd.DataFrame({"median": g.median(), "q25": g.quantile(0.25), "q75": g.quantile(0.75),
                        "n_scenes": long.groupby(["branch", "num_real", "strategy", "num_novel", "quantity"],
                                                 sort=False)["scene"].nunique()}).reset_index()
    out["n_scenes"] = out["n_scenes"].astype("int64")
    return _sort(out, ["branch", "quantity", "num_real", "strategy", "num_novel"])[cols]


def _medians(curves: pd.DataFrame, columns: Mapping[str, str], count: str) -> pd.DataFrame:
    """Wide table of the curves' medians, N > 0 only: index (branch, strategy, num_real, num_novel),
    one column per ``columns`` item (quantity -> column name), n_scenes of quantity ``count``."""
    idx = ["branch", "strategy", "num_real", "num_novel"]
    c = curves[(curves["num_novel"] > 0) & curves["quantity"].isin(list(columns))]
    if c.empty:
        return pd.DataFrame(columns=[*idx, "n_scenes", *columns.values()])
    wide = c.pivot_table(index=idx, columns="quantity", values="median", aggfunc="first")
    wide = wide.reindex(columns=list(columns)).rename(columns=dict(columns))
    n = c[c["quantity"] == count].set_index(idx)["n_scenes"]
    wide.insert(0, "n_scenes", n.reindex(wide.index).fillna(0).astype("int64"))
    out = wide.reset_index()
    out.columns.name = None
    return _sort(out, ["branch", "strategy", "num_real", "num_novel"])


UPPER_BOUND_COLUMNS = {"added_fc": "nvs_added_fc", "oracle_added_fc": "oracle_added_fc",
                       "recovered_fc": "recovered_fc", "added_objects": "nvs_added_objects",
                       "oracle_added_objects": "oracle_added_objects", "recovered_objects": "recovered_objects"}


COST_TABLE_COLUMNS = {"n_novel_views": "n_novel_views", "fit_s": "fit_s", "views_s": "views_s",
                      "render_s": "render_s", "detect_novel_s": "detect_novel_s", "nvs_compute_s": "nvs_compute_s",
                      "s_per_added_fc": "s_per_added_fc", "s_per_added_object": "s_per_added_object",
                      "detect_oracle_s": "detect_oracle_s", "camera_s": "camera_s",
                      "camera_s_per_oracle_added_fc": "camera_s_per_oracle_added_fc", "real_s": "real_s",
                      "real_s_per_oracle_added_fc": "real_s_per_oracle_added_fc"}


def upper_bound_table(curves: pd.DataFrame) -> pd.DataFrame:
    """Per branch × strategy × M × N > 0, medians over scenes: FC grasps and objects added by the
    novel views (``nvs_added_*``) and by the dataset's images at the same poses (``oracle_added_*``),
    and the median per-scene fraction recovered (``recovered_*``; NaN without an oracle).
    ``n_scenes``: scenes with an added-FC value."""
    return _medians(curves, UPPER_BOUND_COLUMNS, "added_fc")


def cost_table(curves: pd.DataFrame) -> pd.DataFrame:
    """Per branch × strategy × M × N > 0, medians over scenes of the compute parts, the novel
    views' compute, compute seconds per added FC grasp / object, and the camera's seconds (and per
    oracle-added FC grasp). ``n_scenes``: scenes with a known nvs_compute_s."""
    return _medians(curves, COST_TABLE_COLUMNS, "nvs_compute_s")


def failed_table(points: pd.DataFrame, costs: pd.DataFrame, grid: Grid) -> pd.DataFrame:
    """The (scene, point)s that did not complete: ``failed`` in the costs table, and ``missing``
    (a grid point of a scene in either table with neither counts nor costs); with the error's first line."""
    cols = ["scene", "point", *POINT_KEYS, "status", "error"]
    rows = []
    for r in costs[costs["status"] == "failed"].itertuples(index=False):
        err = r.error.splitlines()[0] if isinstance(r.error, str) and r.error else ""
        rows.append({"scene": r.scene, "point": GridPoint(r.num_real, r.num_novel, r.strategy).label,
                     "num_real": r.num_real, "num_novel": r.num_novel, "strategy": r.strategy, "status": "failed",
                     "error": err})
    have = set(map(tuple, pd.concat([points[["scene", *POINT_KEYS]], costs[["scene", *POINT_KEYS]]])
                   .itertuples(index=False)))
    for scene in sorted({k[0] for k in have}):
        for p in grid.points():
            if (scene, p.num_real, p.num_novel, p.strategy) not in have:
                rows.append({"scene": scene, "point": p.label, "num_real": p.num_real, "num_novel": p.num_novel,
                             "strategy": p.strategy, "status": "missing", "error": "no row in either table"})
    if not rows:
        return pd.DataFrame({c: pd.Series(dtype="int64" if c in ("num_real", "num_novel") else "object")
                             for c in cols})
    return _sort(pd.DataFrame(rows)[cols], ["scene", *POINT_KEYS])
