"""Task runners for the nvs-grasp flow, chosen from ``RunConfig`` (docs/flow.md, Task runners).

* ``threads`` (default): Prefect's ThreadPoolTaskRunner with ``max_scenes_in_flight`` workers.
  Each torch stage sets ``torch_threads`` intra-op threads, so a laptop uses about
  ``max_scenes_in_flight × torch_threads`` cores (2 × 1 on a 2-core machine; threads suffice because
  torch releases the GIL inside its operators: docs/flow.md, Task runners).
* ``dask``: prefect-dask's DaskTaskRunner connected to a running scheduler at ``dask_address``.
  prefect-dask is an optional extra (``pip install 'nvsgrasp[dask]'``), imported only here and only
  when asked for. The artifact root must then be storage every Dask worker sees (a shared path or
  an object-store URL), and the dataset path must exist on every worker.
"""

from __future__ import annotations

from typing import Any

from prefect.task_runners import ThreadPoolTaskRunner

from nvsgrasp.config import RunConfig


def make_task_runner(run: RunConfig) -> Any:
    """A started-by-caller task runner (use it as a context manager) for ``run.task_runner``.

    Raises:
        RuntimeError: ``dask`` was asked for but prefect-dask is not installed (names the extra).
    """
    if run.task_runner == "threads":
        return ThreadPoolTaskRunner(max_workers=run.max_scenes_in_flight)
    if run.task_runner == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError:
            raise RuntimeError(
                "run.task_runner = 'dask' needs prefect-dask, an optional extra: pip install 'nvsgrasp[dask]'"
            ) from None
        return DaskTaskRunner(address=run.dask_address)
    raise ValueError(f"run.task_runner {run.task_runner!r}: expected 'threads' or 'dask'")
