"""Task runners for the nvs-grasp flow, chosen from ``RunConfig`` (docs/flow.md, Task runners).

* ``threads`` (default): Prefect's ThreadPoolTaskRunner with ``max_scenes_in_flight`` workers.
  Each torch stage sets ``torch_threads`` intra-op threads, so a laptop uses about
  ``max_scenes_in_flight × torch_threads`` cores (2 × 1 on a 2-core machine; threads suffice because
  torch releases the GIL inside its operators: docs/flow.md, Task runners).
* ``dask``: prefect-dask's DaskTaskRunner connected to a running scheduler at ``dask_address``
  (:class:`DaskRunner`), with bounded waits: the scheduler must answer and a first worker join
  within ``dask_worker_timeout_s``, and a cluster left with no worker for that long fails the run
  (:meth:`DaskRunner.check_alive`), each with one line naming ``run.dask_address``.
  prefect-dask is an optional extra (``pip install 'nvsgrasp[dask]'``), imported only here and only
  when asked for. The artifact root must then be storage every Dask worker sees (a shared path or
  an object-store URL), and the dataset path must exist on every worker.
"""

from __future__ import annotations

import logging
import time
from typing import Any, Self

from prefect.task_runners import ThreadPoolTaskRunner

from flows.errors import ClusterError
from nvsgrasp.config import RunConfig

log = logging.getLogger("flows.runners")


class DaskRunner:
    """prefect-dask's ``DaskTaskRunner(address=...)`` with bounded waits on the cluster.

    Entering it connects to the scheduler (``Client(timeout=...)``) and waits for at least one
    worker (``Client.wait_for_workers``), each up to ``worker_timeout_s``. While the flow waits for
    a task to finish it calls :meth:`check_alive` every ``poll_s`` seconds: a scheduler that stopped
    answering, or a cluster with no worker for ``worker_timeout_s``, raises :class:`ClusterError`.
    (Tasks submitted to a scheduler without workers wait there forever: Dask keeps them
    ``no-worker`` until one joins.) A worker that dies while running a task is Dask's to handle:
    the scheduler reruns the task on another worker (docs/flow.md, Task runners).
    """

    def __init__(self, address: str, worker_timeout_s: float, poll_s: float | None = None) -> None:
        from prefect_dask import DaskTaskRunner

        self.address, self.timeout_s = address, float(worker_timeout_s)
        self.poll_s = poll_s if poll_s is not None else min(2.0, max(0.2, self.timeout_s / 4))
        self.inner = DaskTaskRunner(address=address, client_kwargs={"timeout": f"{self.timeout_s}s"})
        self._no_workers_since: float | None = None

    def _error(self, what: str) -> ClusterError:
        return ClusterError(f"run.dask_address {self.address}: {what}")

    def __enter__(self) -> Self:
        self.inner.__enter__()
        try:
            _wait_for_cluster(lambda: self.inner.client, self.address, self.timeout_s)
        except BaseException:
            self.inner.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.inner.__exit__(*exc)

    @property
    def client(self) -> Any:
        return self.inner.client

    def submit(self, task: Any, parameters: dict[str, Any]) -> Any:
        return self.inner.submit(task, parameters=parameters)

    def workers(self) -> dict[str, int]:
        """Worker address -> threads, asked of the scheduler now."""
        try:
            return dict(self.client.nthreads())
        except (OSError, TimeoutError) as exc:
            raise self._error(f"the Dask scheduler stopped answering: {str(exc).splitlines()[0]}") from None

    def check_alive(self) -> None:
        """Raise :class:`ClusterError` if the scheduler is gone or has had no worker for ``timeout_s``."""
        if self.client.status not in ("running", "connecting", "newly-created"):
            raise self._error(f"lost the connection to the Dask scheduler (client {self.client.status})")
        if self.workers():
            self._no_workers_since = None
            return
        now = time.monotonic()
        if self._no_workers_since is None:
            self._no_workers_since = now
            log.warning("Dask cluster %s has no workers; waiting up to %g s (run.dask_worker_timeout_s)",
                        self.address, self.timeout_s)
        elif now - self._no_workers_since >= self.timeout_s:
            raise self._error(f"the Dask cluster has had no workers for {self.timeout_s:g} s "
                              f"(run.dask_worker_timeout_s) while tasks were waiting; start workers with "
                              f"`dask worker {self.address}` and run again (finished artifacts are reused)")


def _wait_for_cluster(connect: Any, address: str, timeout_s: float) -> dict[str, int]:
    """Connect (``connect()`` returns a distributed Client) and wait for a first worker, each up to
    ``timeout_s``; returns worker address -> threads. Raises :class:`ClusterError` (one line)."""
    from distributed.comm import get_address_host_port

    try:
        get_address_host_port(address)
    except ValueError as exc:  # a Client built on a bad address would linger until garbage collection
        raise ClusterError(f"run.dask_address {address}: not a Dask scheduler address (tcp://host:port): {exc}"
                           ) from None
    try:
        client = connect()
    except (OSError, TimeoutError, ValueError) as exc:
        raise ClusterError(f"run.dask_address {address}: no Dask scheduler answered within {timeout_s:g} s "
                           f"(run.dask_worker_timeout_s): {str(exc).splitlines()[0]}") from None
    try:
        client.wait_for_workers(1, timeout=timeout_s)
        workers = dict(client.nthreads())
    except (OSError, TimeoutError):
        raise ClusterError(f"run.dask_address {address}: no Dask worker joined the scheduler within "
                           f"{timeout_s:g} s (run.dask_worker_timeout_s); start one with `dask worker {address}`"
                           ) from None
    log.info("Dask cluster %s: %d worker(s), %d thread(s)", address, len(workers), sum(workers.values()))
    return workers


def check_cluster(run: RunConfig) -> dict[str, int] | None:
    """For the ``dask`` runner, what a run can check before Prefect starts: the scheduler at
    ``run.dask_address`` answers and has a worker (bounded by ``run.dask_worker_timeout_s``).
    Returns worker address -> threads (None for the ``threads`` runner).

    Raises:
        ClusterError: naming ``run.dask_address``; RuntimeError: prefect-dask is not installed.
    """
    if run.task_runner != "dask":
        return None
    make_task_runner(run)  # the missing-extra and missing-address errors, before connecting
    import distributed

    clients: list[Any] = []

    def connect() -> Any:
        clients.append(distributed.Client(run.dask_address, timeout=f"{run.dask_worker_timeout_s}s",
                                          set_as_default=False))
        return clients[0]

    try:
        return _wait_for_cluster(connect, run.dask_address, run.dask_worker_timeout_s)
    finally:
        for c in clients:
            c.close()


def make_task_runner(run: RunConfig) -> Any:
    """A started-by-caller task runner (use it as a context manager) for ``run.task_runner``.

    Raises:
        RuntimeError: ``dask`` was asked for but prefect-dask is not installed (names the extra).
    """
    if run.task_runner == "threads":
        return ThreadPoolTaskRunner(max_workers=run.max_scenes_in_flight)
    if run.task_runner == "dask":
        try:
            import prefect_dask  # noqa: F401
        except ImportError:
            raise RuntimeError(
                "run.task_runner = 'dask' needs prefect-dask, an optional extra: pip install 'nvsgrasp[dask]'"
            ) from None
        if not run.dask_address:
            raise ValueError("run.dask_address is required when run.task_runner = 'dask'")
        return DaskRunner(run.dask_address, run.dask_worker_timeout_s)
    raise ValueError(f"run.task_runner {run.task_runner!r}: expected 'threads' or 'dask'")
