"""Live progress of a run for the person at the terminal: scenes done, each active scene's stage, time.

The flow reports what its scheduler does to the *current* observer (a no-op unless a command set
one with :func:`observing`), so a run under a worker logs exactly as before. ``nvsgrasp run``
installs :class:`TerminalProgress`: a live ``rich`` display when stderr is a terminal, plain
timestamped lines otherwise (CI, a worker's log, a pipe), nothing with ``--quiet``. Progress is
counted in stages (done of planned: the scheduler's ``stage_counts``), so it moves as each task
finishes, beside the work items (scenes, or scene runs under other readings) finished. Prefect's
log lines that reach the console (warnings and errors; every line with ``--verbose``) print above
the live display.
"""

from __future__ import annotations

import contextlib
import logging
import sys
import threading
import time
from collections.abc import Iterator
from typing import TextIO


class RunObserver:
    """What the flow reports; every method is a no-op here (the default observer)."""

    def run_started(self, run_key: str, scenes: list[str], title: str | None = None) -> None:
        """``scenes``: the work items (``"<scene> · <reading or grid point>"`` beside plain scenes);
        ``title``: the first line to show instead of the default one."""

    def stage_started(self, scene: str, stage: str) -> None: ...

    def stage_finished(self, scene: str, stage: str) -> None: ...

    def stages(self, done: int, planned: int) -> None:
        """The run's stages done of those planned (every item's whole graph; a cached stage counts
        when it is found, a failed item's remaining ones count done), after each finished task."""

    def scene_finished(self, scene: str, failed: str | None) -> None:
        """``failed``: None when the scene completed, else the error (``"<stage>: <message>"``)."""

    def run_finished(self) -> None: ...

    def note(self, text: str) -> None:
        """A message for the person watching (e.g. the sweep's plan before it starts)."""


_current: RunObserver = RunObserver()


def current() -> RunObserver:
    return _current


@contextlib.contextmanager
def observing(observer: RunObserver) -> Iterator[RunObserver]:
    """Make ``observer`` the flow's observer for the duration (then the no-op one again)."""
    global _current
    previous, _current = _current, observer
    try:
        yield observer
    finally:
        _current = previous


def _hms(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def _group(stage: str) -> str:
    """``post-nms`` -> ``post``: the three branches of a stage show as one."""
    return stage.split("-", 1)[0]


class RunState:
    """The numbers both displays show, updated from the flow's thread and read from the display's."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.t0 = time.monotonic()
        self.run_key = ""
        self.total = 0
        self.unit = "scenes"  # "scene runs" when scenes also run under other readings
        self.done: list[str] = []
        self.failed: dict[str, str] = {}
        self.active: dict[str, dict[str, float]] = {}  # scene -> in-flight stage -> start time
        self.stages_done = 0
        self.stages_planned = 0

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def eta(self) -> float | None:
        """Seconds left at the throughput so far (stages done per second), None before the first stage."""
        if self.stages_done == 0 or self.stages_planned == 0:
            return None
        return self.elapsed() / self.stages_done * (self.stages_planned - self.stages_done)

    def stage_fraction(self) -> str:
        """``stages 120/315 (38 %)``; "" before the first count."""
        d, p = self.stages_done, self.stages_planned
        return f"stages {d}/{p} ({100 * d // p} %)" if p else ""

    def stage_of(self, scene: str) -> str:
        stages = self.active.get(scene, {})
        groups = sorted({_group(s) for s in stages}, key=lambda g: min(stages[s] for s in stages if _group(s) == g))
        return ", ".join(f"{g} ×{n}" if (n := sum(_group(s) == g for s in stages)) > 1 else g for g in groups)

    def headline(self) -> str:
        """``stages 120/315 (38 %) · scenes 1/3 finished · elapsed 0:01:02 · ~0:02:10 left``."""
        eta, n = self.eta(), len(self.done) + len(self.failed)
        over = (self.total > 0 and n >= self.total) or (
            self.stages_planned > 0 and self.stages_done >= self.stages_planned)
        left = "" if over else (
            f" · ~{_hms(eta)} left" if eta is not None else " · time left: known after the first stage")
        failed = f", {len(self.failed)} failed" if self.failed else ""
        fraction = self.stage_fraction()
        return (f"{fraction + ' · ' if fraction else ''}{self.unit} {n}/{self.total} finished{failed} "
                f"· elapsed {_hms(self.elapsed())}{left}")


class TerminalProgress(RunObserver):
    """The observer of ``nvsgrasp run``: live in a terminal, plain lines elsewhere."""

    def __init__(self, stream: TextIO | None = None, live: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.live_mode = self.stream.isatty() if live is None else live
        self.state = RunState()
        self._live = None
        self._swapped: list[tuple[logging.Handler, object]] = []
        self._shown: dict[str, str] = {}  # plain lines: the last stage group printed per scene

    # -- observer
    def run_started(self, run_key: str, scenes: list[str], title: str | None = None) -> None:
        st = self.state
        n_read = sum(" · " in s for s in scenes)  # "<scene> · <reading>": a scene under another reading
        with st.lock:
            st.t0, st.run_key, st.total = time.monotonic(), run_key, len(scenes)
            st.unit = "scene runs" if n_read else "scenes"
        if self.live_mode:
            self._start_live()
        else:
            more = f", and {n_read} run(s) of them under other readings" if n_read else ""
            self._line(title or f"run {run_key}: {len(scenes) - n_read} scene(s){more}")

    def stage_started(self, scene: str, stage: str) -> None:
        st = self.state
        with st.lock:
            st.active.setdefault(scene, {})[stage] = time.monotonic()
        if not self.live_mode and self._shown.get(scene) != _group(stage):
            self._shown[scene] = _group(stage)
            with st.lock:
                fraction = st.stage_fraction()
            self._line(f"scene {scene}: {_group(stage)}" + (f" — {fraction}" if fraction else ""))

    def stage_finished(self, scene: str, stage: str) -> None:
        with self.state.lock:
            self.state.active.get(scene, {}).pop(stage, None)

    def stages(self, done: int, planned: int) -> None:
        with self.state.lock:
            self.state.stages_done, self.state.stages_planned = done, planned

    def scene_finished(self, scene: str, failed: str | None) -> None:
        st = self.state
        with st.lock:
            st.active.pop(scene, None)
            if failed is None:
                st.done.append(scene)
            else:
                st.failed[scene] = failed
            head = st.headline()
        if not self.live_mode:
            what = "finished" if failed is None else f"FAILED in {failed.splitlines()[0][:300]}"
            self._line(f"scene {scene} {what} — {head}")
        elif failed is not None and self._live is not None:
            self._live.console.print(f"[red]scene {scene} failed in[/red] {failed.splitlines()[0][:300]}",
                                     markup=True, highlight=False)

    def run_finished(self) -> None:
        if self._live is not None:
            self._live.refresh()
            self._live.stop()
            self._live = None
            self._restore_log_consoles()
        else:
            with self.state.lock:
                head = self.state.headline()
            self._line(f"done — {head}")

    def note(self, text: str) -> None:
        for line in text.splitlines():
            self._line(line)

    # -- plain lines
    def _line(self, text: str) -> None:
        # Written to the stream, not print(): the flow's log_prints would turn a print into a log record.
        self.stream.write(f"[{_hms(self.state.elapsed())}] {text}\n")
        self.stream.flush()

    # -- live display
    def _render(self):
        from rich.console import Group
        from rich.table import Table
        from rich.text import Text

        st = self.state
        with st.lock:
            table = Table(box=None, show_header=bool(st.active), pad_edge=False)
            table.add_column("scene")
            table.add_column("stage")
            table.add_column("in stage", justify="right")
            now = time.monotonic()
            for scene in sorted(st.active):
                starts = st.active[scene].values()
                table.add_row(scene, st.stage_of(scene) or "queued",
                              _hms(now - min(starts)) if starts else "")
            lines = [Text(f"nvs-grasp run {st.run_key}", style="bold"), Text(st.headline(), style="bold"), table]
            for scene, err in sorted(st.failed.items()):
                lines.append(Text(f"scene {scene} failed in {err.splitlines()[0][:200]}", style="red"))
        return Group(*lines)

    def _start_live(self) -> None:
        from rich.console import Console
        from rich.live import Live

        console = Console(file=self.stream)
        self._live = Live(get_renderable=self._render, console=console, refresh_per_second=2,
                          redirect_stdout=False, redirect_stderr=False, transient=False)
        self._live.start()
        self._route_log_consoles(console)

    def _route_log_consoles(self, console) -> None:
        """Prefect's console log handlers print through the live console, above the display."""
        from prefect.logging.handlers import PrefectConsoleHandler

        loggers = [logging.getLogger()] + [lg for lg in logging.Logger.manager.loggerDict.values()
                                           if isinstance(lg, logging.Logger)]
        for lg in loggers:
            for h in lg.handlers:
                if isinstance(h, PrefectConsoleHandler) and all(h is not s for s, _ in self._swapped):
                    self._swapped.append((h, h.console))
                    h.console = console

    def _restore_log_consoles(self) -> None:
        for h, console in self._swapped:
            h.console = console  # type: ignore[attr-defined]
        self._swapped.clear()
