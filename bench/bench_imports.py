"""What a new interpreter pays before it can read an artifact: the CPU seconds of importing a module
(default ``storage.codecs``, what every reader of a Parquet or NPZ payload imports), in fresh processes.

    .venv/bin/python -m bench.bench_imports [--module storage.codecs] [--repeats 8] [--against DIR]

``--against DIR`` names a checkout of other code (e.g. ``git worktree add DIR main``, with its own
``.venv``): each round then imports the module once with that code and once with this one,
alternated, so that both figures come from the same stretch of the machine's drifting speed.
Printed: the mean and the range of the CPU seconds (user + system of the import alone, measured in
the process) and the modules loaded.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
from pathlib import Path

from bench._machine import describe

ROOT = Path(__file__).resolve().parents[1]
PROBE = ("import sys, time; c = time.process_time(); import {module}; "
         "print(time.process_time() - c, len(sys.modules))")


def import_once(checkout: Path, module: str) -> tuple[float, int]:
    """(CPU seconds, modules loaded) of ``import module`` in a new interpreter of ``checkout``'s venv."""
    python = checkout / ".venv" / "bin" / "python"
    out = subprocess.run([str(python), "-c", PROBE.format(module=module)], cwd=checkout, capture_output=True,
                         text=True, check=True).stdout.split()
    return float(out[0]), int(out[1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--module", default="storage.codecs")
    ap.add_argument("--repeats", type=int, default=8)
    ap.add_argument("--against", type=Path, help="another checkout (with .venv), alternated with this one")
    args = ap.parse_args(argv)
    print(describe())
    checkouts = [ROOT] if args.against is None else [args.against.resolve(), ROOT]
    runs: dict[Path, list[tuple[float, int]]] = {c: [] for c in checkouts}
    for c in checkouts:  # warm-up: bytecode caches written, files in the page cache
        import_once(c, args.module)
    for _ in range(args.repeats):
        for c in checkouts:
            runs[c].append(import_once(c, args.module))
    for c, r in runs.items():
        cpu = [t for t, _ in r]
        print(f"{c}: import {args.module}: {statistics.mean(cpu):.3f} CPU-s mean ({min(cpu):.3f}-{max(cpu):.3f}, "
              f"{len(cpu)} runs), {r[0][1]} modules loaded")
    print(describe())


if __name__ == "__main__":
    main()
