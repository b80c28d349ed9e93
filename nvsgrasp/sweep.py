"""Parameter sweep: the grid, the derived quantities, the curves over scenes and the sweep report.

A sweep runs the per-scene pipeline at every grid point (M real views, N novel views, novel-view
strategy) on several scenes and asks how what the novel views add grows with N and M, how close it
comes to what real images at the same poses would add, and what it costs (docs/sweep.md).

Pure functions on in-memory tables; the flow builds the two input tables from the artifacts and
writes what these return (figures as PNG bytes, tables as DataFrames):

* :class:`Grid` and :class:`GridPoint`: the grid, parsed from plain data with errors naming the
  key; N = 0 is one run whatever the strategy (strategy ``none``), which :meth:`Grid.expand`
  replicates to every strategy for the curves.
* the input tables, :data:`POINTS_COLUMNS` (counts per scene, point, branch and set) and
  :data:`COSTS_COLUMNS` (seconds and status per scene and point), checked by
  :func:`validate_points` and :func:`validate_costs`.
* :func:`derived_table`: per (scene, point, branch) the FC grasps and covered objects the novel
  views add (real+nvs − real), the same for the dataset's images at the novel poses (real+oracle −
  real, the real-view upper bound), the fraction of it recovered, and the seconds per added grasp.
* :func:`curves_table`: median and quartiles over scenes per (branch, M, strategy, N, quantity);
  :func:`upper_bound_table`, :func:`cost_table`: the report's two summary tables.
* :func:`sweep_figures` and :func:`build_sweep_report`.

Figures are drawn with matplotlib's object API (``Figure``, no pyplot), as nvsgrasp.report.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, get_args

import numpy as np
import pandas as pd

from nvsgrasp.config import ViewsConfig
from nvsgrasp.grasps import ORACLE_SETS, SETS
from nvsgrasp.postprocess import BRANCHES
from nvsgrasp.report import Report, _png, markdown_table

#: The novel-view strategies, in display order (``views.novel_strategy``'s values).
STRATEGIES: tuple[str, ...] = tuple(get_args(ViewsConfig.model_fields["novel_strategy"].annotation))
#: The strategy of an N = 0 point: no novel view, the same run for every strategy.
NO_NOVEL = "none"
#: The strategies whose novel views are dataset views (each with a dataset image), so that the
#: oracle sets exist; ``coverage`` only with dataset candidates (the data decides: no oracle rows, NaN).
ORACLE_STRATEGIES: tuple[str, ...] = ("dataset", "random", "coverage")
#: The grasp sets a sweep point may have, in report order.
SWEEP_SETS: tuple[str, ...] = (*SETS, *ORACLE_SETS)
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
#: The report's figures, by file name.
FIGURES = ("fc_added_vs_n.png", "objects_added_vs_n.png", "recovered_vs_n.png", "added_vs_m.png",
           "cost_vs_n.png")
#: The paper's setting (M = 3, N = 16): the headline speaks of the grid point nearest it.
PAPER_POINT = (3, 16)


# ---------------------------------------------------------------------- the grid
class GridError(ValueError):
    """A sweep grid that cannot be used; the message names the key and what is wrong."""


@dataclass(frozen=True)
class GridPoint:
    """One run per scene: M real views, N novel views chosen by ``strategy`` (``none`` iff N = 0)."""

    num_real: int
    num_novel: int
    strategy: str

    def __post_init__(self) -> None:
        if self.num_real < 1:
            raise GridError(f"grid point: num_real must be ≥ 1, got {self.num_real}")
        if self.num_novel < 0:
            raise GridError(f"grid point: num_novel must be ≥ 0, got {self.num_novel}")
        if (self.num_novel == 0) != (self.strategy == NO_NOVEL):
            raise GridError(f"grid point: strategy {self.strategy!r} with num_novel={self.num_novel}; "
                             f"N = 0 goes with strategy {NO_NOVEL!r} and only it")
        if self.strategy != NO_NOVEL and self.strategy not in STRATEGIES:
            raise GridError(f"grid point: unknown strategy {self.strategy!r}; known: {', '.join(STRATEGIES)}")

    @property
    def label(self) -> str:
        """``M3-N16-coverage``; ``M3-N0`` for the point without novel views."""
        base = f"M{self.num_real}-N{self.num_novel}"
        return base if self.strategy == NO_NOVEL else f"{base}-{self.strategy}"

    def overrides(self) -> dict[str, dict[str, Any]]:
        """The config overrides of this point (``views.novel_strategy`` omitted for N = 0)."""
        views: dict[str, Any] = {"num_real": self.num_real, "num_novel": self.num_novel}
        if self.strategy != NO_NOVEL:
            views["novel_strategy"] = self.strategy
        return {"views": views}


_ALIASES = {"num_real": "num_real", "M": "num_real", "num_novel": "num_novel", "N": "num_novel",
            "strategies": "strategies"}


def _int_values(key: str, values: Any, minimum: int, why: str) -> tuple[int, ...]:
    if isinstance(values, (int, np.integer)) and not isinstance(values, bool):
        values = [values]
    if isinstance(values, (str, bytes, Mapping)) or not isinstance(values, Iterable):
        raise GridError(f"sweep grid {key!r}: expected a list of integers, got {values!r}")
    values = list(values)
    if not values:
        raise GridError(f"sweep grid {key!r}: the list is empty; give at least one value")
    seen: set[int] = set()
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise GridError(f"sweep grid {key!r}: {v!r} is not an integer")
        if v < 0:
            raise GridError(f"sweep grid {key!r}: {v} is negative")
        if v < minimum:
            raise GridError(f"sweep grid {key!r}: {v} is below {minimum} ({why})")
        if int(v) in seen:
            raise GridError(f"sweep grid {key!r}: {v} appears more than once")
        seen.add(int(v))
    return tuple(sorted(seen))


def _strategy_values(key: str, values: Any) -> tuple[str, ...]:
    if isinstance(values, str):
        values = [values]
    if isinstance(values, (bytes, Mapping)) or not isinstance(values, Iterable):
        raise GridError(f"sweep grid {key!r}: expected a list of strategy names, got {values!r}")
    values = list(values)
    if not values:
        raise GridError(f"sweep grid {key!r}: the list is empty; give at least one of {', '.join(STRATEGIES)}")
    out: list[str] = []
    for v in values:
        if not isinstance(v, str):
            raise GridError(f"sweep grid {key!r}: {v!r} is not a strategy name (a string)")
        if v not in STRATEGIES:
            raise GridError(f"sweep grid {key!r}: unknown strategy {v!r}; known: {', '.join(STRATEGIES)}")
        if v in out:
            raise GridError(f"sweep grid {key!r}: {v!r} appears more than once")
        out.append(v)
    return tuple(out)


@dataclass(frozen=True)
class Grid:
    """The sweep's grid: every M × every N × every strategy (N = 0 once, see :meth:`points`).

    ``num_real`` and ``num_novel`` are kept sorted ascending; ``strategies`` in the order given
    (the figures' and tables' order). Construction checks the values as :meth:`parse` does.
    """

    num_real: tuple[int, ...]
    num_novel: tuple[int, ...]
    strategies: tuple[str, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "num_real", _int_values("num_real", self.num_real, 1,
                                                         "the splat needs at least one real view"))
        object.__setattr__(self, "num_novel", _int_values("num_novel", self.num_novel, 0, ""))
        object.__setattr__(self, "strategies", _strategy_values("strategies", self.strategies))

    @classmethod
    def full(cls) -> Grid:
        """The full grid: M ∈ {1, 2, 3, 5}, N ∈ {0, 2, 4, 8, 16, 32}, every strategy."""
        return cls((1, 2, 3, 5), (0, 2, 4, 8, 16, 32), STRATEGIES)

    @classmethod
    def demo(cls) -> Grid:
        """A small grid for a quick look: M ∈ {1, 3}, N ∈ {0, 4, 16}, every strategy."""
        return cls((1, 3), (0, 4, 16), STRATEGIES)

    @classmethod
    def parse(cls, obj: Mapping[str, Any] | str | Grid | None) -> Grid:
        """A grid from plain data (YAML / JSON): keys ``num_real`` (alias ``M``), ``num_novel``
        (alias ``N``), ``strategies``; a missing key takes :meth:`full`'s values. Also the names
        ``"full"`` and ``"demo"``, ``None`` (= full) and a Grid (returned as it is).

        Raises:
            GridError (a ValueError): naming the key: unknown key, a key given twice (``M`` and
                ``num_real``), not a list, empty, a non-integer, a negative value, M = 0, a duplicate,
                an unknown strategy; or an unknown grid name.
        """
        if obj is None:
            return cls.full()
        if isinstance(obj, Grid):
            return obj
        if isinstance(obj, str):
            named = {"full": cls.full, "demo": cls.demo}
            if obj not in named:
                raise GridError(f"sweep grid: unknown grid name {obj!r}; known: full, demo, or a mapping")
            return named[obj]()
        if not isinstance(obj, Mapping):
            raise GridError(f"sweep grid: expected a mapping with keys num_real (M), num_novel (N), strategies, "
                            f"or a grid name (full, demo); got {type(obj).__name__}")
        given: dict[str, tuple[str, Any]] = {}
        for key, value in obj.items():
            if key not in _ALIASES:
                raise GridError(f"sweep grid: unknown key {key!r}; known: {', '.join(_ALIASES)}")
            name = _ALIASES[key]
            if name in given:
                raise GridError(f"sweep grid: {given[name][0]!r} and {key!r} both give {name}; give one")
            given[name] = (key, value)
        full = cls.full()
        num_real, num_novel, strategies = full.num_real, full.num_novel, full.strategies
        if "num_real" in given:
            key, v = given["num_real"]
            num_real = _int_values(key, v, 1, "the splat needs at least one real view")
        if "num_novel" in given:
            key, v = given["num_novel"]
            num_novel = _int_values(key, v, 0, "")
        if "strategies" in given:
            key, v = given["strategies"]
            strategies = _strategy_values(key, v)
        return cls(num_real, num_novel, strategies)

    def to_dict(self) -> dict[str, list]:
        """Plain data that :meth:`parse` reads back."""
        return {"num_real": list(self.num_real), "num_novel": list(self.num_novel),
                "strategies": list(self.strategies)}

    def points(self) -> list[GridPoint]:
        """Every run per scene, by M, then N, then strategy; N = 0 once per M, strategy ``none``."""
        out = []
        for m in self.num_real:
            for n in self.num_novel:
                if n == 0:
                    out.append(GridPoint(m, 0, NO_NOVEL))
                else:
                    out.extend(GridPoint(m, n, s) for s in self.strategies)
        return out

    def expand(self, table: pd.DataFrame) -> pd.DataFrame:
        """``table`` with each N = 0 row (strategy ``none``) replicated once per strategy of the grid,
        so that every strategy's curve starts at N = 0; the other rows unchanged, index reset."""
        if "strategy" not in table.columns:
            raise ValueError("Grid.expand: the table has no 'strategy' column")
        shared = table["strategy"] == NO_NOVEL
        parts = [table[~shared]] + [table[shared].assign(strategy=s) for s in self.strategies]
        return pd.concat(parts, ignore_index=True)


# ---------------------------------------------------------------------- input tables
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


# ---------------------------------------------------------------------- derived quantities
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


def _branch_order(branches: Iterable[str]) -> list[str]:
    """The registry's order (nvsgrasp.postprocess.BRANCHES), then any other branch by name."""
    known = list(BRANCHES)
    return sorted(set(branches), key=lambda b: (known.index(b) if b in known else len(known), b))


def _sort(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
    order = {"strategy": {s: i for i, s in enumerate((NO_NOVEL, *STRATEGIES))},
             "branch": {b: i for i, b in enumerate(_branch_order(df["branch"]))} if "branch" in df else {},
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


# ---------------------------------------------------------------------- figures
def _colour(strategy: str) -> str:
    palette = ["#3b75af", "#e1812c", "#3a923a", "#c03d3e", "#9372b2", "#845b53"]
    return palette[STRATEGIES.index(strategy) % len(palette)] if strategy in STRATEGIES else "#7f7f7f"


def _no_data(ax, text: str = "no data") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.35", fontsize=9)


def _line(ax, x: np.ndarray, s: pd.DataFrame, colour: str, label: str | None, dashed: bool = False) -> bool:
    """Median line with its inter-quartile band (a bar for a lone point); False when nothing is finite."""
    ok = np.isfinite(s["median"].to_numpy(float))
    if not ok.any():
        return False
    x, med = x[ok], s["median"].to_numpy(float)[ok]
    lo, hi = s["q25"].to_numpy(float)[ok], s["q75"].to_numpy(float)[ok]
    ax.plot(x, med, "--" if dashed else "-", marker="o", ms=3.5, color=colour, label=label, lw=1.4)
    if not dashed:
        ax.fill_between(x, lo, hi, color=colour, alpha=0.18, lw=0)
    if len(x) == 1:
        ax.vlines(x, lo, hi, color=colour, alpha=0.6, lw=3)
    return True


def _offset(grid: Grid, strategy: str) -> float:
    """A small x shift per strategy, so that lines which tie stay visible side by side."""
    k = len(grid.strategies)
    return 0.05 * (grid.strategies.index(strategy) - (k - 1) / 2) if strategy in grid.strategies else 0.0


def _select(curves: pd.DataFrame, branch: str, quantity: str, **eq) -> pd.DataFrame:
    c = curves[(curves["branch"] == branch) & (curves["quantity"] == quantity)]
    for k, v in eq.items():
        c = c[c[k] == v]
    return c


def _positions(values: Sequence[int]) -> dict[int, int]:
    return {v: i for i, v in enumerate(values)}


def _axis(ax, values: Sequence[int], label: str) -> None:
    ax.set_xticks(range(len(values)))
    ax.set_xticklabels([str(v) for v in values])
    ax.set_xlim(-0.4, len(values) - 0.6)
    ax.set_xlabel(label)
    ax.grid(True, color="0.9", lw=0.6)


def _finish(fig, title: str, handles: dict) -> bytes:
    fig.suptitle(title, fontsize=10)
    bottom = 0.0
    if handles:
        ncol = min(len(handles), 4)
        fig.legend(list(handles.values()), list(handles.keys()), loc="lower center", ncol=ncol,
                   fontsize=8, frameon=False)
        bottom = (0.1 + 0.22 * -(-len(handles) // ncol)) / fig.get_figheight()
    fig.tight_layout(rect=(0, bottom, 1, 1))
    return _png(fig)


def _handles(ax, handles: dict) -> None:
    for h, lab in zip(*ax.get_legend_handles_labels()):
        handles.setdefault(lab, h)


def added_vs_n_png(curves: pd.DataFrame, grid: Grid, branch: str = "nms", what: str = "fc") -> bytes:
    """Added FC grasps (``what="fc"``) or covered objects (``"objects"``) vs N: one panel per M, one
    line per strategy, the median over scenes with its inter-quartile band."""
    from matplotlib.figure import Figure

    quantity, ylabel = {"fc": ("added_fc", "FC grasps added"),
                        "objects": ("added_objects", "covered objects added")}[what]
    ms = grid.num_real
    fig = Figure(figsize=(max(3.0 * len(ms) + 0.6, 5.0), 3.5))
    axes = np.atleast_1d(fig.subplots(1, len(ms), squeeze=False, sharey=True)[0])
    pos, handles = _positions(grid.num_novel), {}
    for ax, m in zip(axes, ms):
        if not _strategy_lines(ax, curves, grid, branch, quantity, m, pos):
            _no_data(ax)
        ax.axhline(0, color="0.5", lw=0.6)
        _axis(ax, grid.num_novel, "N novel views")
        ax.set_title(f"M = {m} real view{'s' if m != 1 else ''}", fontsize=9)
        _handles(ax, handles)
    axes[0].set_ylabel(f"{ylabel}\n(real+nvs − real)")
    return _finish(fig, f"{ylabel} by the novel views vs N\n({branch}; median over scenes, band = IQR)", handles)


def _strategy_lines(ax, curves: pd.DataFrame, grid: Grid, branch: str, quantity: str, m: int,
                    pos: dict[int, float]) -> bool:
    """One line per strategy of ``quantity`` vs N at M = ``m`` on ``ax``; whether any was drawn."""
    drawn = False
    for s in grid.strategies:
        c = _select(curves, branch, quantity, num_real=m, strategy=s).sort_values("num_novel")
        c = c[c["num_novel"].isin(pos)]
        drawn |= _line(ax, c["num_novel"].map(pos).to_numpy(float) + _offset(grid, s), c, _colour(s), s)
    return drawn


def recovered_vs_n_png(curves: pd.DataFrame, grid: Grid, branch: str = "nms") -> bytes:
    """Fraction of the real-view upper bound recovered vs N, FC grasps (top) and objects (bottom),
    one panel per M, one line per strategy that has an oracle set; 1 = as much as real images add."""
    from matplotlib.figure import Figure

    ms = grid.num_real
    fig = Figure(figsize=(max(3.0 * len(ms) + 0.6, 5.0), 5.8))
    axes = fig.subplots(2, len(ms), squeeze=False, sharey="row")
    pos, handles = _positions(grid.num_novel), {}
    for row, (quantity, what) in enumerate((("recovered_fc", "FC grasps"), ("recovered_objects", "objects"))):
        for ax, m in zip(axes[row], ms):
            if not _strategy_lines(ax, curves, grid, branch, quantity, m, pos):
                _no_data(ax, "no oracle set,\nor it added nothing")
            ax.axhline(1.0, color="0.3", lw=0.8, ls=":")
            ax.axhline(0.0, color="0.5", lw=0.6)
            _axis(ax, grid.num_novel, "N novel views")
            ax.set_title(f"{what}, M = {m}", fontsize=9)
            _handles(ax, handles)
        axes[row][0].set_ylabel(f"{what}:\nadded / oracle-added")
    return _finish(fig, f"Share of the real-image upper bound the novel views recover\n({branch}; median over "
                   "scenes, band = IQR)", handles)


def added_vs_m_png(curves: pd.DataFrame, grid: Grid, branch: str = "nms") -> bytes:
    """Added FC grasps (left) and objects (right) vs M at the grid's largest N, one line per strategy
    (solid: the novel views, band = IQR; dashed: the dataset's images at the same poses)."""
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    n = max(grid.num_novel)
    fig = Figure(figsize=(7.6, 3.6))
    axes = fig.subplots(1, 2, squeeze=False)[0]
    pos, handles, dashes = _positions(grid.num_real), {}, False
    for ax, (quantity, what) in zip(axes, (("fc", "FC grasps added"), ("objects", "covered objects added"))):
        drawn = False
        for s in grid.strategies:
            for oracle in (False, True):
                q = f"{'oracle_' if oracle else ''}added_{quantity}"
                if oracle and n == 0:  # no novel view, no upper bound to draw
                    continue
                c = _select(curves, branch, q, num_novel=n, strategy=s).sort_values("num_real")
                drawn |= _line(ax, c["num_real"].map(pos).to_numpy(float) + _offset(grid, s), c, _colour(s),
                               None if oracle else s, dashed=oracle)
                dashes |= oracle and bool(np.isfinite(c["median"]).any())
        if not drawn:
            _no_data(ax)
        ax.axhline(0, color="0.5", lw=0.6)
        _axis(ax, grid.num_real, "M real views")
        ax.set_ylabel(what)
        _handles(ax, handles)
    if dashes:
        handles["novel views"] = Line2D([], [], color="0.3", ls="-")
        handles["real images at the novel poses"] = Line2D([], [], color="0.3", ls="--")
    return _finish(fig, f"What N = {n} novel views add vs M\n({branch}; median over scenes)", handles)


def cost_vs_n_png(curves: pd.DataFrame, grid: Grid, branch: str = "nms") -> bytes:
    """Seconds per added FC grasp vs N, log y, one row per M: compute of the novel views (left) beside
    the camera's moves to the same poses per FC grasp their real images add (right)."""
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, LogLocator

    ms = grid.num_real
    fig = Figure(figsize=(7.6, 2.6 * len(ms) + 0.8))
    axes = fig.subplots(len(ms), 2, squeeze=False, sharey=True)
    pos, handles = _positions(grid.num_novel), {}
    panels = (("s_per_added_fc", "compute s per added FC grasp"),
              ("real_s_per_oracle_added_fc", "camera moves + detection s\nper oracle-added FC grasp"))
    any_positive = False
    for row, m in enumerate(ms):
        for ax, (quantity, what) in zip(axes[row], panels):
            drawn = False
            for s in grid.strategies:
                c = _select(curves, branch, quantity, num_real=m, strategy=s).sort_values("num_novel")
                c = c[c["num_novel"].isin(pos) & (c["median"] > 0)]
                drawn |= _line(ax, c["num_novel"].map(pos).to_numpy(float) + _offset(grid, s), c, _colour(s), s)
            if drawn:
                any_positive = True
            else:
                _no_data(ax, "nothing added,\nor seconds not recorded")
            _axis(ax, grid.num_novel, "N novel views")
            ax.set_title(f"{what}, M = {m}", fontsize=9)
            _handles(ax, handles)
    if any_positive:
        plain = FuncFormatter(lambda v, _: f"{v:g}")
        for ax in axes.ravel():
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(plain)
            ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    return _finish(fig, f"Seconds per FC grasp gained\n({branch}; median over scenes, band = IQR, log scale)",
                   handles)


def sweep_figures(curves: pd.DataFrame, grid: Grid, branch: str = "nms") -> dict[str, bytes]:
    """The five figures of :data:`FIGURES` for ``branch``, PNG bytes by file name (each drawn with a
    note where it has no data, never an exception for NaN or empty curves)."""
    return {
        "fc_added_vs_n.png": added_vs_n_png(curves, grid, branch, "fc"),
        "objects_added_vs_n.png": added_vs_n_png(curves, grid, branch, "objects"),
        "recovered_vs_n.png": recovered_vs_n_png(curves, grid, branch),
        "added_vs_m.png": added_vs_m_png(curves, grid, branch),
        "cost_vs_n.png": cost_vs_n_png(curves, grid, branch),
    }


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


# ---------------------------------------------------------------------- markdown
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
    branches = _branch_order(p["branch"]) if len(p) else []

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
    lines += ["## Failed points", ""]
    lines += [markdown_table(failed[["scene", "point", "status", "error"]]) if len(failed) else "_(none)_\n", ""]
    lines += ["## What this does and does not show", "",
              limits_paragraph(derived, grid, branch, n_scenes, len(failed), camera_move_s), ""]
    tables = {"points": p, "costs": c, "derived": derived, "curves": curves, "upper_bound": upper, "cost": cost,
              "failed": failed}
    return Report(tables=tables, figures=figures, markdown="\n".join(lines))
