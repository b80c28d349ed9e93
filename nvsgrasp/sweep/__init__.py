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

Modules: ``grid``, ``tables`` (inputs, derived, curves, summaries), ``figures`` and ``markdown``
(sweep.md); figures are drawn with matplotlib's object API (``Figure``, no pyplot), as in
nvsgrasp.report, whose ``common`` module holds the shared PNG and markdown-table helpers.
"""

from nvsgrasp.sweep.figures import FIGURES, sweep_figures
from nvsgrasp.sweep.grid import (
    NO_NOVEL,
    ORACLE_STRATEGIES,
    PAPER_POINT,
    STRATEGIES,
    SWEEP_SETS,
    Grid,
    GridError,
    GridPoint,
)
from nvsgrasp.sweep.markdown import CAPTIONS, build_sweep_report, headline_point, sweep_headline
from nvsgrasp.sweep.tables import (
    COSTS_COLUMNS,
    POINT_KEYS,
    POINTS_COLUMNS,
    QUANTITIES,
    SECONDS_COLUMNS,
    cost_table,
    curves_table,
    derived_table,
    failed_table,
    upper_bound_table,
    validate_costs,
    validate_points,
)

__all__ = [
    "CAPTIONS", "COSTS_COLUMNS", "FIGURES", "NO_NOVEL", "ORACLE_STRATEGIES", "PAPER_POINT", "POINTS_COLUMNS",
    "POINT_KEYS", "QUANTITIES", "SECONDS_COLUMNS", "STRATEGIES", "SWEEP_SETS", "Grid", "GridError", "GridPoint",
    "build_sweep_report", "cost_table", "curves_table", "derived_table", "failed_table", "headline_point",
    "sweep_figures", "sweep_headline", "upper_bound_table", "validate_costs", "validate_points",
]
