"""The sweep's grid: M real views, N novel views and the novel-view strategies, parsed from plain
data with errors naming the key (:class:`Grid`, :class:`GridPoint`)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, get_args

import numpy as np
import pandas as pd

from nvsgrasp.config import ViewsConfig
from nvsgrasp.grasps import ORACLE_SETS, SETS

#: The novel-view strategies, in display order (``views.novel_strategy``'s values).
STRATEGIES: tuple[str, ...] = tuple(get_args(ViewsConfig.model_fields["novel_strategy"].annotation))


#: The strategy of an N = 0 point: no novel view, the same run for every strategy.
NO_NOVEL = "none"


#: The strategies whose novel views are dataset views (each with a dataset image), so that the
#: oracle sets exist; ``coverage`` only with dataset candidates (the data decides: no oracle rows, NaN).
ORACLE_STRATEGIES: tuple[str, ...] = ("dataset", "random", "coverage")


#: The grasp sets a sweep point may have, in report order.
SWEEP_SETS: tuple[str, ...] = (*SETS, *ORACLE_SETS)


#: The paper's setting (M = 3, N = 16): the headline speaks of the grid point nearest it.
PAPER_POINT = (3, 16)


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
