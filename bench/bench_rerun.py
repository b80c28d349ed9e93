"""A smoke run's Prefect client back-offs and wall time, with Prefect's plain client and with ours.

    .venv/bin/python -m bench.bench_rerun [--runs 4] [--fresh 2]

One synthetic smoke scene is generated first and one warm-up run made (not counted); then, on one
temporary Prefect server (SQLite), per client in turn: ``--fresh`` one-scene smoke runs on a new
artifact root each, then ``--runs`` cached reruns of the last one (everything reused, the report
current), all in this process (flows.nvs_grasp.run_pipeline). The clients are what deletes and
lists the flow run's UI artifacts (tasks.reduce.create_listed_after / create_listed_first):
``prefect``, Prefect's plain sync client (what the flow used before), and ``quick``,
tasks.reduce.artifact_client (a DELETE answered 503 sent again after 50 ms). Per run: wall and CPU
seconds, the back-offs Prefect's client slept (counted where it sleeps, in prefect.client.base) and
the seconds they took, and the quick transport's retries. The server's count of "database is
locked" answers comes from its log (``PREFECT_API_LOG_RETRYABLE_ERRORS``). The machine line
(bench/_machine.py) is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
os.environ["PREFECT_API_LOG_RETRYABLE_ERRORS"] = "true"  # the server logs each 503 it answers

from bench._machine import describe


class _CountingSleep:
    """Stands in for a module's ``time``: counts and sums its ``sleep`` calls, then sleeps."""

    def __init__(self) -> None:
        self.calls: list[float] = []

    def __getattr__(self, name: str):
        return getattr(time, name)

    def sleep(self, seconds: float) -> None:
        self.calls.append(seconds)
        time.sleep(seconds)


def _runs(clients: dict, dataset: str, tmp: Path, fresh: int, cached: int, sleeps: tuple) -> list[tuple]:
    """Per client: ``fresh`` runs on new roots, then ``cached`` reruns of the last; one row per run."""
    import tasks.reduce
    from flows.nvs_grasp import run_pipeline

    prefect_sleeps, quick_sleeps = sleeps
    rows = []
    for name, make in clients.items():
        tasks.reduce.artifact_client = make
        for i in range(fresh + cached):
            root = tmp / f"{name}-{min(i, fresh - 1)}"
            n_p, n_q = len(prefect_sleeps.calls), len(quick_sleeps.calls)
            w0, c0 = time.perf_counter(), time.process_time()
            run_pipeline(dataset=dataset, num_scenes=1, profile="smoke", artifacts=str(root))
            back = prefect_sleeps.calls[n_p:]
            rows.append((name, "fresh" if i < fresh else "cached", time.perf_counter() - w0,
                         time.process_time() - c0, len(back), sum(back), len(quick_sleeps.calls) - n_q))
            r = rows[-1]
            print(f"  {r[0]:<7} {r[1]:<6} wall {r[2]:6.2f} s  cpu {r[3]:6.2f} s  "
                  f"Prefect back-offs {r[4]} ({r[5]:.1f} s)  quick retries {r[6]}", flush=True)
    return rows


def _table(clients: dict, rows: list[tuple], locked: int) -> None:
    print(f"{'client':<8} {'runs':<7} {'n':>2} {'wall s (mean)':>14} {'back-offs':>10} {'slept s':>8} {'quick retries':>14}")
    for name in clients:
        for kind in ("fresh", "cached"):
            sel = [r for r in rows if r[0] == name and r[1] == kind]
            if sel:
                print(f"{name:<8} {kind:<7} {len(sel):>2} {sum(r[2] for r in sel) / len(sel):>14.2f} "
                      f"{sum(r[4] for r in sel):>10d} {sum(r[5] for r in sel):>8.1f} {sum(r[6] for r in sel):>14d}")
    print(f"server: {locked} requests answered 503 (retryable database errors), both clients together")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=4, help="cached reruns per client")
    p.add_argument("--fresh", type=int, default=2, help="runs on a new artifact root per client")
    args = p.parse_args()

    import prefect.client.base
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings

    import tasks.reduce
    from flows.nvs_grasp import run_pipeline
    from flows.prefect_server import TemporaryServer
    from nvsgrasp.config import build_config
    from nvsgrasp.data.synthetic import generate_dataset

    sleeps = _CountingSleep(), _CountingSleep()
    prefect.client.base.time = sleeps[0]  # Prefect's back-off sleeps there
    tasks.reduce.time = sleeps[1]  # the quick transport's retries sleep there
    clients = {"prefect": lambda: get_client(sync_client=True), "quick": tasks.reduce.artifact_client}

    print(describe())
    tmp = Path(tempfile.mkdtemp(prefix="bench-rerun-"))
    server = None
    try:
        ds = build_config("smoke").dataset
        dataset = str(tmp / "dataset")
        generate_dataset(dataset, num_scenes=1, seed=ds.synthetic_seed, width=ds.synthetic_width,
                         height=ds.synthetic_height, num_views=ds.synthetic_views)
        with temporary_settings(updates={PREFECT_HOME: str(tmp / "home")}):
            server = TemporaryServer(tmp / "home")
            url = server.start(600)
            with temporary_settings(updates={PREFECT_API_URL: url}):
                w0 = time.perf_counter()
                run_pipeline(dataset=dataset, num_scenes=1, profile="smoke", artifacts=str(tmp / "warm-up"))
                print(f"  warm-up run (imports, first calls; not counted): {time.perf_counter() - w0:.1f} s", flush=True)
                rows = _runs(clients, dataset, tmp, args.fresh, args.runs, sleeps)
            locked = server.log_path.read_text(errors="replace").count("Encountered retryable exception in request")
    finally:
        if server is not None:
            server.stop()
        shutil.rmtree(tmp, ignore_errors=True)
    _table(clients, rows, locked)
    print(describe())


if __name__ == "__main__":
    main()
