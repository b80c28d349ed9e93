"""Machine description printed by every benchmark (figures mean little without it)."""

from __future__ import annotations

import os
import platform


def describe() -> str:
    """One line: CPU model, cores, memory, load average, Python, torch threads."""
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
    load = ", load avg %.2f/%.2f/%.2f" % os.getloadavg() if hasattr(os, "getloadavg") else ""
    try:
        import torch

        tt = f", torch {torch.__version__} ({torch.get_num_threads()} threads)"
    except ImportError:
        tt = ""
    return f"machine: {cpu}, {os.cpu_count()} cores{mem}{load}, Python {platform.python_version()}{tt}"


if __name__ == "__main__":
    print(describe())
