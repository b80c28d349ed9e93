"""flows.scheduler on its own: a toy stage graph on a plain thread pool, no Prefect and no data.

The toy graph is ``a → b → (c1, c2)``; each task sleeps a little and logs (item, stage, start, end),
so the tests can check the admission bound, that a stage starts only after its upstream ended, that
one item's failure leaves the others alone, the order of admission, and the stop on a full disk.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor

import pytest

from flows.scheduler import Scheduler
from storage.store import DiskFull

UPSTREAM = {"a": (), "b": ("a",), "c1": ("b",), "c2": ("b",)}


class Ref:
    def __init__(self, item: str, name: str) -> None:
        self.key, self.uri = f"{item}-{name}", f"mem://{item}/{name}"


class ToyGraph:
    """The :class:`flows.scheduler.Graph` of the toy stages; ``fail`` maps (scene, stage) to an exception."""

    def __init__(self, pool: ThreadPoolExecutor, fail: dict | None = None, sleep: float = 0.02) -> None:
        self.pool, self.fail, self.sleep = pool, fail or {}, sleep
        self.log: list[tuple[str, str, float, float]] = []
        self._lock = threading.Lock()

    def names(self) -> list[str]:
        return list(UPSTREAM)

    def ready(self, done, submitted):
        return [n for n, ups in UPSTREAM.items() if n not in submitted and all(u in done for u in ups)]

    def submit(self, scene, cfg, refs, name) -> Future:
        missing = [u for u in UPSTREAM[name] if u not in refs]
        assert not missing, f"{scene}/{name} submitted before {missing}"

        def task():
            t0 = time.monotonic()
            time.sleep(self.sleep)
            with self._lock:
                self.log.append((cfg, name, t0, time.monotonic()))
            if (scene, name) in self.fail:
                raise self.fail[(scene, name)]
            return Ref(cfg, name)

        return self.pool.submit(task)

    def outcome(self, future: Future):
        return future.exception() or future.result()


@pytest.fixture
def pool():
    with ThreadPoolExecutor(max_workers=4) as p:
        yield p


def _items_in_flight(log) -> int:
    """The largest number of items with a task running at one moment."""
    spans: dict[str, list[float]] = {}
    for item, _name, t0, t1 in log:
        s = spans.setdefault(item, [t0, t1])
        s[0], s[1] = min(s[0], t0), max(s[1], t1)
    moments = sorted(t for s in spans.values() for t in s)
    return max(sum(1 for a, b in spans.values() if a <= t < b) for t in moments)


@pytest.mark.parametrize("bound", [1, 2, 3])
def test_at_most_the_bound_of_items_run_at_once_and_every_item_finishes(pool, bound):
    g = ToyGraph(pool)
    sched = Scheduler(g, max_in_flight=bound)
    for i in range(6):
        sched.add(f"s{i}", f"s{i}", f"s{i}")
    sched.run(total=6)
    assert sorted(sched.completed) == [f"s{i}" for i in range(6)] and not sched.failed
    assert _items_in_flight(g.log) == bound  # the bound is reached, and never passed
    assert all(set(sched.refs[f"s{i}"]) == set(UPSTREAM) for i in range(6))


def test_a_stage_starts_only_after_its_upstream_ended(pool):
    g = ToyGraph(pool)
    sched = Scheduler(g, max_in_flight=3)
    for i in range(3):
        sched.add(f"s{i}", f"s{i}", f"s{i}")
    sched.run(total=3)
    times = {(item, name): (t0, t1) for item, name, t0, t1 in g.log}
    for (item, name), (t0, _t1) in times.items():
        for up in UPSTREAM[name]:
            assert times[(item, up)][1] <= t0, (item, name, up)
    # the two branches after b run side by side (both were submitted when b finished)
    assert any(times[(f"s{i}", "c1")][0] < times[(f"s{i}", "c2")][1] and
               times[(f"s{i}", "c2")][0] < times[(f"s{i}", "c1")][1] for i in range(3))


def test_one_item_failing_leaves_the_others_alone(pool):
    g = ToyGraph(pool, fail={("s1", "b"): RuntimeError("bad input in s1")})
    sched = Scheduler(g, max_in_flight=2)
    for i in range(4):
        sched.add(f"s{i}", f"s{i}", f"s{i}")
    sched.run(total=4)
    assert sched.failed == {"s1": "b: RuntimeError: bad input in s1"}
    assert sorted(sched.completed) == ["s0", "s2", "s3"]
    assert {name for item, name, *_ in g.log if item == "s1"} == {"a", "b"}  # nothing after the failure
    assert sched.entry("s1") == {"status": "failed", "error": "b: RuntimeError: bad input in s1",
                                 "artifacts": {"a": {"key": "s1-a", "path": "mem://s1/a"}}}


def test_items_start_in_order_and_on_finished_can_put_one_first(pool):
    """What the flows build on: the sweep's chains (the next grid point of a scene next) and the
    readings of a scene that just finished, ahead of the scenes still waiting."""
    g = ToyGraph(pool)
    sched = Scheduler(g, max_in_flight=1)
    for i in range(3):
        sched.add(f"s{i}", f"s{i}", f"s{i}")
    order: list[str] = []

    def on_finished(item: str) -> None:
        order.append(item)
        if "·" not in item:
            sched.add(f"{item} · r", item, f"{item} · r", first=True)

    sched.run(total=6, on_finished=on_finished)
    assert order == ["s0", "s0 · r", "s1", "s1 · r", "s2", "s2 · r"]
    with pytest.raises(ValueError, match="added twice"):
        sched.add("s0", "s0", "s0")


def test_a_full_disk_stops_admission_and_submission(pool):
    full = DiskFull("artifacts /r: no space left on device writing s0/b/k (1.0 MiB to write, 0.0 MiB free)",
                    needed=1 << 20)
    g = ToyGraph(pool, fail={("s0", "b"): full})
    sched = Scheduler(g, max_in_flight=1)
    for i in range(3):
        sched.add(f"s{i}", f"s{i}", f"s{i}")
    sched.run(total=3)
    assert sched.disk_full is full and sched.stopped()
    assert {item for item, *_ in g.log} == {"s0"}  # s1 and s2 never started
    sched.abandon("not finished: no space")
    assert sched.failed["s1"] == sched.failed["s2"] == "not finished: no space"


def test_a_bound_below_one_is_refused(pool):
    with pytest.raises(ValueError, match="max_in_flight must be >= 1"):
        Scheduler(ToyGraph(pool), max_in_flight=0)


def test_a_chain_runs_one_link_at_a_time_whatever_its_links_do(pool):
    """``after``: the sweep's grid points of one (scene, M) share a fit, so they run in turn; a link
    that fails does not stop the next one (its grid point is another question)."""
    g = ToyGraph(pool, fail={("x", "c1"): RuntimeError("boom")})
    sched = Scheduler(g, max_in_flight=2)
    for chain in (["x1", "x2", "x3"], ["y1", "y2"]):
        prev = None
        for it in chain:
            sched.add(it, "x" if it == "x2" else it, it, after=prev)
            prev = it
    assert sched.waiting == ["x1", "y1"]  # the other links are known, not queued
    sched.run(total=5)
    assert sched.failed == {"x2": "c1: RuntimeError: boom"} and sorted(sched.completed) == ["x1", "x3", "y1", "y2"]
    span = {it: (min(t0 for i, _n, t0, _ in g.log if i == it), max(t1 for i, _n, _, t1 in g.log if i == it))
            for it in ("x1", "x2", "x3", "y1", "y2")}
    assert span["x1"][1] <= span["x2"][0] and span["x2"][1] <= span["x3"][0] and span["y1"][1] <= span["y2"][0]
    with pytest.raises(ValueError, match="was not added"):
        sched.add("z", "z", "z", after="nope")


def test_the_reduce_runs_unless_the_disk_is_full_and_a_full_disk_in_it_is_recorded(pool):
    sched = Scheduler(ToyGraph(pool), max_in_flight=1)
    assert sched.unless_disk_full(lambda: "report") == "report"
    with pytest.raises(RuntimeError, match="not a full disk"):
        sched.unless_disk_full(lambda: (_ for _ in ()).throw(RuntimeError("not a full disk")))
    full = DiskFull("artifacts /r: no space left on device writing the report", needed=10)
    assert sched.unless_disk_full(lambda: (_ for _ in ()).throw(full)) is None and sched.disk_full is full
    called = []
    assert sched.unless_disk_full(lambda: called.append(1)) is None and not called  # full: not run at all


def test_progress_is_counted_in_stages_after_every_finished_task(pool):
    """``stage_counts`` and ``on_stage``: the count moves as each task finishes, not only when an
    item does; a failed item counts its remaining stages done, and so do the dropped items."""
    from flows import progress

    class Recorder(progress.RunObserver):
        def __init__(self) -> None:
            self.seen: list[tuple[str, object]] = []

        def stages(self, done, planned):
            self.seen.append(("stages", (done, planned)))

        def scene_finished(self, scene, failed):
            self.seen.append(("finished", scene))

    g = ToyGraph(pool, fail={("s1", "b"): RuntimeError("bad input in s1")})
    sched = Scheduler(g, max_in_flight=1)
    for i in range(3):
        sched.add(f"s{i}", f"s{i}", f"s{i}")
    assert sched.stage_counts(3) == (0, 12)  # 3 items × 4 stages
    reported: list[tuple[int, int]] = []
    rec = Recorder()
    with progress.observing(rec):
        sched.run(total=3, on_stage=lambda done, planned: reported.append((done, planned)))
    # one report per finished task (s0: 4, s1: 2, s2: 4); s1's failure at b counts its c1 and c2 done
    assert reported == [(1, 12), (2, 12), (3, 12), (4, 12), (5, 12), (8, 12), (9, 12), (10, 12), (11, 12), (12, 12)]
    assert sched.stage_counts(3) == (12, 12)
    # the observer saw the stages move before the first item finished, and reach the end
    first = rec.seen.index(("finished", "s0"))
    assert [v for kind, v in rec.seen[:first] if kind == "stages"] == [(0, 12), (1, 12), (2, 12), (3, 12), (4, 12)]
    assert [v for kind, v in rec.seen if kind == "stages"][-1] == (12, 12)
    # items of the total that will never be added (a failed scene's readings) count their stages done
    sched.dropped = 1
    assert sched.stage_counts(4) == (16, 16)
