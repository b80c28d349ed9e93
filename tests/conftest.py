"""Test-session order, for pytest-xdist (``make test``: ``--dist loadfile --no-loadscope-reorder``, so
each file stays on one worker and the files are handed out in this order): the longest files first,
so that the short ones fill the workers' time at the end instead of one long file running alone
after the others. Longest: the end-to-end files (marker ``e2e``: minutes each), then the files whose
tests run flows (they use the ``prefect_api`` fixture), then the files marked ``slow`` (tens of
seconds without a server), then the rest; within each group the collection order is kept.

OpenMP threads wait passively here (``OMP_WAIT_POLICY=PASSIVE``, read when torch loads its OpenMP
runtime, so before any test module imports torch; subprocesses inherit it): two xdist workers each
running torch with two threads on two cores otherwise spin-wait for each other's cores, which
doubled the CPU time of tests/detect and tests/splat (docs/measurements.md, Flow and runners).

One intra-op thread per test (torch, and numba's rasterizer, which takes torch's count): the suite
runs one xdist worker per core, so a second thread in each only adds CPU time (a 4,096-point
network pass took 0.47 CPU-s on one thread and 0.65 on two: docs/measurements.md, "one torch
thread per test under two xdist workers"). Tests of the threaded paths set their thread counts
themselves (tests/splat/test_rasterize_numba.py, independent of the thread count)."""

import os

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@pytest.fixture(autouse=True)
def _one_torch_thread():
    import torch

    torch.set_num_threads(1)


def _rank(item) -> int:
    if item.get_closest_marker("e2e") is not None:
        return 0
    if "prefect_api" in getattr(item, "fixturenames", ()):
        return 1
    return 2 if item.get_closest_marker("slow") is not None else 3


def pytest_collection_modifyitems(session, config, items):
    rank: dict = {}
    for item in items:  # a file's rank: its highest-ranked test's
        rank[item.path] = min(rank.get(item.path, 3), _rank(item))
    items.sort(key=lambda item: rank[item.path])  # stable: the order within each group is kept
