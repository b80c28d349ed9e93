"""Machine description printed by every benchmark (figures mean little without it)."""

from __future__ import annotations

import os
import platform
import statistics
import time


def speed_probe_ms(repeats: int = 5) -> float:
    """Median wall time of a fixed single-threaded pure-Python loop, ms.

    A shared VM's speed drifts (in slow phases the same work takes up to twice the CPU time); printed
    beside every figure, this says whether the machine was fast or slow when the figure was taken.
    """
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sum(i * i for i in range(200_000))
        times.append(time.perf_counter() - t0)
    return 1000.0 * statistics.median(times)


def describe() -> str:
    """One line: CPU model, cores, memory, load average, Python, torch threads, speed probe."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem = ""
    try:
        with open("/proc/meminfo") as f:
            kb = int(f.readline().split()[1])
            mem = f", {kb / 2**20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    load = ", load avg {:.2f}/{:.2f}/{:.2f}".format(*os.getloadavg()) if hasattr(os, "getloadavg") else ""
    try:
        import torch

        tt = f", torch {torch.__version__} ({torch.get_num_threads()} threads)"
    except ImportError:
        tt = ""
    return (f"machine: {cpu}, {os.cpu_count()} cores{mem}{load}, Python {platform.python_version()}{tt}, "
            f"speed probe {speed_probe_ms():.1f} ms (fixed pure-Python loop; larger = slower right now)")


if __name__ == "__main__":
    print(describe())
