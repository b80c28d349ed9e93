"""The one scheduler of both flows: work items admitted under a bound, each stage submitted when its
upstream artifacts exist, failures recorded per item (docs/flow.md, "Scheduling").

A work item is one run of the stage graph on one scene under one config: a scene of ``nvs-grasp``
(its base reading, or an alternative reading ``"<scene> · <reading>"``), or a (scene, grid point)
of ``nvs-grasp-sweep``. :class:`Scheduler` keeps at most ``max_in_flight`` items active, and for an
active item submits every stage whose upstream artifacts are all there, through a :class:`Graph`
(the stage graph of :mod:`tasks.graph` for the flows: :class:`StageGraph`). A task's completion
puts an event on a queue (a done-callback); the scheduler's own thread records it and submits what
follows, so no worker thread ever waits on an upstream future. A failing task marks its item
failed; the other items go on. A failure for want of space (storage.store.DiskFull) stops all
admission and submission: every later write would fail too. Progress is counted in stages
(:meth:`Scheduler.stage_counts`: done of planned, reported after every finished task), not only in
finished items.

The flows decide what comes next when an item finishes (``on_finished``): ``nvs-grasp`` adds a
scene's readings once its base finished, the sweep the next grid point of a chain. :class:`Scheduler`
uses no Prefect API (only :class:`StageGraph` hands tasks to a Prefect task runner; the module
still loads Prefect through tasks/), so the tests drive it with a toy graph on a plain thread pool
(tests/flows/test_scheduler.py).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Protocol

from flows import progress
from flows.prefect_server import on_server_lost
from storage import ArtifactRef, ArtifactStore
from storage.store import DiskFull, is_disk_full, mib
from tasks import graph
from tasks.common import SceneInput, logger
from tasks.stages import TASKS


def all_branches() -> list[str]:
    """The post-processing branches every item runs (nvsgrasp.postprocess.BRANCHES)."""
    from nvsgrasp.postprocess import BRANCHES

    return list(BRANCHES)


class Graph(Protocol):
    """The stages of one item and how to submit one (a future with ``add_done_callback``)."""

    def names(self) -> list[str]:
        """Every artifact an item gets, in a valid order."""
        ...

    def ready(self, done: set[str], submitted: set[str]) -> Iterable[str]:
        """Names whose upstream artifacts are all in ``done`` and that are not in ``submitted``."""
        ...

    def submit(self, scene: str, cfg: Any, refs: dict[str, Any], name: str) -> Any:
        """Start ``name``'s task for ``scene``; a future."""
        ...

    def outcome(self, future: Any) -> Any:
        """The finished future's artifact, or the exception it failed with (returned, not raised)."""
        ...


class StageGraph:
    """The flows' :class:`Graph`: tasks.graph's nodes for ``branches``, submitted to a Prefect task runner."""

    def __init__(self, runner: Any, artifacts: str, inputs: dict[str, SceneInput], branches: Sequence[str]) -> None:
        self.runner, self.artifacts, self.inputs, self.branches = runner, artifacts, inputs, list(branches)
        self._nodes = {n.name: n for n in graph.nodes(self.branches)}

    def names(self) -> list[str]:
        return list(self._nodes)

    def ready(self, done: set[str], submitted: set[str]) -> Iterable[str]:
        return [n.name for n in graph.ready(done, submitted, self.branches)]

    def submit(self, scene: str, cfg: Any, refs: dict[str, Any], name: str) -> Any:
        node = self._nodes[name]
        params = graph.task_parameters(node, refs, cfg, self.inputs[scene], cfg.run.torch_threads)
        return self.runner.submit(TASKS[node.stage.name],
                                  parameters={"artifacts": self.artifacts, "scene": scene, **params})

    def outcome(self, future: Any) -> Any:
        try:
            value = future.result(raise_on_failure=False)
        except Exception as exc:  # noqa: BLE001 (the runner's own verdict: Dask's KilledWorker, a cancelled future)
            if hasattr(self.runner, "check_alive"):
                self.runner.check_alive()  # a lost cluster fails the run with one line, not every scene
            return exc
        if isinstance(value, BaseException | ArtifactRef):
            return value
        return RuntimeError(f"unexpected result {value!r}")

    def check(self) -> tuple[Callable[[], None], float] | None:
        """The runner's liveness check and its period, if it has one (flows.runners.DaskRunner)."""
        check = getattr(self.runner, "check_alive", None)
        return (check, self.runner.poll_s) if check is not None else None


class Scheduler:
    """Items admitted in order under ``max_in_flight``; each item's stages submitted as they become ready.

    State, read by the flows for run.json and the report: ``items`` (item -> (scene, config)),
    ``refs`` (item -> artifact name -> its artifact), ``completed`` (in finishing order), ``failed``
    (item -> ``"<stage>: <Type>: <message>"``), ``disk_full`` (the first failure for want of space).
    ``lock`` is held while an event is recorded, for readers on other threads (a lost Prefect server:
    flows.prefect_server.ServerWatch).
    """

    def __init__(self, graph: Graph, max_in_flight: int, check: tuple[Callable[[], None], float] | None = None) -> None:
        if max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {max_in_flight}")
        self.graph, self.max_in_flight, self.check = graph, max_in_flight, check
        self.names = graph.names()
        self.items: dict[str, tuple[str, Any]] = {}
        self.refs: dict[str, dict[str, Any]] = {}
        self.submitted: dict[str, set[str]] = {}
        self.inflight: dict[str, int] = {}
        self.failed: dict[str, str] = {}
        self.completed: list[str] = []
        self.disk_full: BaseException | None = None
        self.lock = threading.RLock()
        self.waiting: list[str] = []
        self.active: set[str] = set()
        self.events: queue.Queue = queue.Queue()
        self._followers: dict[str, list[str]] = {}  # item -> the items queued when it finishes
        #: Items of the run's total that will never be added (the readings of a scene that failed,
        #: flows.nvs_grasp): the flow counts them here, and :meth:`stage_counts` counts their stages done.
        self.dropped = 0
        self._total: int | None = None  # the total of the running :meth:`run`, for the stage counts

    def stage_counts(self, total_items: int) -> tuple[int, int]:
        """(stages done, stages planned) of a run of ``total_items`` items.

        Every item runs the whole graph, so ``planned = total_items × len(names)``; a stage found
        cached counts when it is found (its task returns at once). A failed item counts all its
        stages done (the rest will not run), any other its artifacts so far; a dropped item
        (:attr:`dropped`) all of its stages.
        """
        n = len(self.names)
        planned = total_items * n
        done = sum(n if item in self.failed else len(self.refs[item]) for item in self.items) + self.dropped * n
        return min(done, planned), planned

    @classmethod
    def for_stages(cls, runner: Any, artifacts: str, inputs: dict[str, SceneInput], branches: Sequence[str],
                   max_in_flight: int) -> Scheduler:
        """The flows' scheduler: the stage graph on ``runner``, checked while it waits if the runner can be."""
        stages = StageGraph(runner, artifacts, inputs, branches)
        return cls(stages, max_in_flight, stages.check())

    def records_on_server_lost(self, store: ArtifactStore, make_doc: Callable[[], dict],
                               write: Callable[[ArtifactStore, dict], str], record: str = "run.json") -> Any:
        """A context: while it is open, a lost Prefect server (flows.prefect_server.ServerWatch) writes
        ``record`` with what finished (:func:`record_unfinished`) before the command ends."""
        return on_server_lost(lambda reason: record_unfinished(store, self, reason, make_doc, write, record))

    def unless_disk_full(self, fn: Callable[[], Any]) -> Any:
        """``fn()`` (a flow's reduce) unless the disk is already full, else None; a full disk during
        it is recorded in ``disk_full`` like a stage's (and None returned), any other failure raises."""
        if self.disk_full is not None:
            return None
        try:
            return fn()
        except Exception as exc:
            if not is_disk_full(exc):
                raise
            self.disk_full = exc
            return None

    # ------------------------------------------------------------------ items
    def add(self, item: str, scene: str, cfg: Any, first: bool = False, after: str | None = None) -> None:
        """Queue ``item`` (``first``: ahead of the queue, e.g. a reading of a scene that just finished).

        ``after``: an item added before; ``item`` is queued, first, once that one finished (failed or
        not): a chain that shares its artifacts runs one link at a time (the sweep's grid points of
        one scene and M). Until then it is known (in ``items``) but not queued.
        """
        if item in self.items:
            raise ValueError(f"work item {item!r} added twice")
        if after is not None and after not in self.items:
            raise ValueError(f"work item {item!r}: {after!r} (after) was not added")
        self.items[item] = (scene, cfg)
        self.refs[item], self.submitted[item], self.inflight[item] = {}, set(), 0
        if after is not None and not self.finished(after):
            self._followers.setdefault(after, []).append(item)
        elif first:
            self.waiting.insert(0, item)
        else:
            self.waiting.append(item)

    def finished(self, item: str) -> bool:
        """The item failed or got every artifact, and no task of it is in flight."""
        return self.inflight[item] == 0 and (item in self.failed or item in self.completed)

    def stopped(self) -> bool:
        """The run cannot go on (a full disk) and nothing is in flight any more."""
        return self.disk_full is not None and not any(self.inflight.values())

    def abandon(self, reason: str) -> None:
        """Record every item that neither finished nor failed as failed with ``reason``."""
        for item in self.items:
            if item not in self.completed and item not in self.failed:
                self.failed[item] = reason

    def entry(self, item: str) -> dict:
        """run.json's entry of one item: status, error, and the artifacts it got (key and path)."""
        failed = item in self.failed
        return {"status": "failed" if failed else "completed", "error": self.failed.get(item),
                "artifacts": {n: {"key": self.refs[item][n].key, "path": self.refs[item][n].uri}
                              for n in self.names if n in self.refs[item]}}

    # ------------------------------------------------------------------ the loop
    def run(self, total: int, on_finished: Callable[[str], None] = lambda _item: None,
            on_stage: Callable[[int, int], None] = lambda _done, _planned: None) -> None:
        """Admit, submit and record until every item finished (or a full disk stopped the run).

        ``on_finished(item)`` runs on this thread as each item finishes (it may :meth:`add` more);
        ``total`` is the number of items the progress lines count to. ``on_stage(done, planned)``
        (:meth:`stage_counts`) runs on this thread after every finished task is recorded (and after
        ``on_finished``), as does the observer's ``stages``.
        """
        observer, log = progress.current(), logger()
        self._total = total
        observer.stages(*self.stage_counts(total))  # before the first stage: nothing done of the plan
        try:
            while (self.waiting or self.active) and not self.stopped():
                while self.waiting and len(self.active) < self.max_in_flight and self.disk_full is None:
                    item = self.waiting.pop(0)
                    self.active.add(item)
                    self._submit_ready(item)
                if not self.active:
                    break  # a full disk: the waiting items stay unstarted (abandon() records them)
                item = self.next_event()
                if item in self.active and self.finished(item):
                    self.active.discard(item)
                    done = len(self.completed) + len(self.failed)
                    observer.scene_finished(item, self.failed.get(item))
                    log.info("%s %s (%d/%d)", item, "failed" if item in self.failed else "finished", done, total)
                    self.waiting[:0] = self._followers.pop(item, [])
                    on_finished(item)
                    observer.stages(*self.stage_counts(total))  # on_finished may have dropped items
                on_stage(*self.stage_counts(total))
        finally:
            self._total = None

    def _submit_ready(self, item: str) -> None:
        if self.disk_full is not None:
            return  # a full artifact root fails every later write too: let what runs finish, start nothing
        scene, cfg = self.items[item]
        for name in self.graph.ready(set(self.refs[item]), self.submitted[item]):
            fut = self.graph.submit(scene, cfg, self.refs[item], name)
            self.submitted[item].add(name)
            self.inflight[item] += 1
            progress.current().stage_started(item, name)
            fut.add_done_callback(lambda f, item=item, name=name: self.events.put((item, name, f)))

    def _wait(self) -> tuple[str, str, Any]:
        if self.check is None:
            return self.events.get()
        check, poll_s = self.check
        while True:
            try:
                return self.events.get(timeout=poll_s)
            except queue.Empty:
                check()

    def next_event(self) -> str:
        """Wait for one task to finish, record it, submit what follows; returns its item."""
        item, name, fut = self._wait()
        with self.lock:
            self.inflight[item] -= 1
            progress.current().stage_finished(item, name)
            value = self.graph.outcome(fut)
            if isinstance(value, BaseException):
                if item not in self.failed:
                    self.failed[item] = f"{name}: {type(value).__name__}: {value}"
                    logger().error("%s failed at %s: %s", item, name, value)
                    if self.disk_full is None and is_disk_full(value):
                        self.disk_full = value
            elif item not in self.failed:
                self.refs[item][name] = value
                if len(self.refs[item]) == len(self.names):
                    self.completed.append(item)
            if self._total is not None:  # before what follows is submitted, so its stage lines see the count
                progress.current().stages(*self.stage_counts(self._total))
            if item not in self.failed and item not in self.completed:
                self._submit_ready(item)
        return item


# ---------------------------------------------------------------------------- a run that cannot go on
def record_unfinished(store: ArtifactStore, sched: Scheduler, reason: str, make_doc: Callable[[], dict],
                      write: Callable[[ArtifactStore, dict], str], record: str = "run.json") -> str:
    """Write the run's record with every item that did not finish failed as ``"not finished: <reason>"``
    (none marked when ``reason`` is empty); returns the clause for the error line: its path, or that
    it could not be written for want of space."""
    locked = sched.lock.acquire(timeout=10)  # from another thread (a lost server): do not wait forever
    try:
        if reason:
            sched.abandon(f"not finished: {reason}")
        doc = make_doc()
    finally:
        if locked:
            sched.lock.release()
    try:
        return f"{record} (what finished): {write(store, doc)}"
    except Exception as exc:
        if not is_disk_full(exc):
            raise
        return f"{record} could not be written either (no space)"


def out_of_space(store: ArtifactStore, sched: Scheduler, make_doc: Callable[[], dict],
                 write: Callable[[ArtifactStore, dict], str], record: str = "run.json") -> DiskFull:
    """The one-line error of a run stopped by a full artifact root, after writing its record if it fits.

    Every item that did not finish is recorded as failed ("not finished: no space left ...");
    the space needed is estimated from the folders of the scenes all of whose items finished (their
    mean size times the other scenes, less what those already wrote), and is at least what the failed
    write needed. ``record`` names the record ``write`` writes (run.json, sweep.json).
    """
    with sched.lock:
        sched.abandon(f"not finished: no space left on device under the artifact root {store.root}")
    needed = getattr(sched.disk_full, "needed", None)
    items_of: dict[str, list[str]] = {}
    for item, (scene, _cfg) in sched.items.items():
        items_of.setdefault(scene, []).append(item)
    done = [s for s, items in items_of.items() if all(i in sched.completed for i in items)]
    left = [s for s in items_of if s not in done]
    if done and left:
        per_scene = sum(store.size_of(store.scene_dir(s)) for s in done) / len(done)
        written = sum(store.size_of(store.scene_dir(s)) for s in left)
        estimate = max(int(per_scene * len(left)) - written, needed or 0)
        needs = (f"the {len(left)} unfinished scene(s) need about {mib(estimate)} more (estimated from the "
                 f"{len(done)} finished), and the report its own")
    elif needed is not None:
        what = "the report" if not left else "the run"
        needs = f"{what} needs at least {mib(needed)} more (the write that failed)"
    else:
        needs = "the space needed is not known"
    saved = record_unfinished(store, sched, "", make_doc, write, record)
    return DiskFull(f"artifacts {store.root}: no space left on device ({mib(store.free_bytes())} free); {needs}; "
                    f"free space there (or copy the root to a larger disk) and rerun: what finished is reused; "
                    f"{saved}", needed=needed)
