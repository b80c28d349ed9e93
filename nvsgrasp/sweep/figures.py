"""The sweep's figures: what the novel views add against N and M, the share of the real-image
upper bound they recover, and seconds per added grasp; matplotlib's object API (no pyplot)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd

from nvsgrasp.report.common import png
from nvsgrasp.sweep.grid import STRATEGIES, Grid

#: The report's figures, by file name.
FIGURES = ("fc_added_vs_n.png", "objects_added_vs_n.png", "recovered_vs_n.png", "added_vs_m.png",
           "cost_vs_n.png")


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
    return png(fig)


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
