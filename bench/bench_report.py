"""What a run's report costs to build: the CPU seconds of rebuilding a finished run's report
(``nvsgrasp report``'s work: read the artifacts, tables, pictures, report.md and its UI copy), and
how much of it each kind of picture takes.

    .venv/bin/python -m bench.bench_report [--artifacts ARTIFACTS] [--repeats 3] [--against DIR]

ARTIFACTS is the root of a finished run (default ``./artifacts``, where ``make demo`` writes; e.g.
``nvsgrasp run --profile smoke --artifacts A``); its newest run's report is rebuilt in place, as
``nvsgrasp report`` does. Without a finished run there, the bench says so and is skipped. ``--against DIR`` names a
checkout of other code (e.g. ``git worktree add DIR main``): each round then rebuilds the report once
with that code and once with this one, alternated in separate processes, so that both figures come
from the same stretch of the machine's drifting speed.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench._machine import describe

ROOT = Path(__file__).resolve().parents[1]
#: The report's picture functions, timed by kind (their names in nvsgrasp.report.figures).
PICTURES = ("histogram_grid_png", "render_check_png", "grasp_sets_png")


def rebuild_once(artifacts: str) -> dict[str, float]:
    """Rebuild the newest run's report once (after a warm-up rebuild); CPU seconds in total and per picture kind."""
    from flows.nvs_grasp import rebuild_report
    from nvsgrasp.report import figures, markdown, visuals

    rebuild_report(artifacts)  # imports, first-use caches
    spent = dict.fromkeys(PICTURES, 0.0)

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            t = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[name] += time.process_time() - t
        return wrapper

    for name in PICTURES:
        fn = timed(name, getattr(figures, name))
        for module in (figures, markdown, visuals):
            if hasattr(module, name):
                setattr(module, name, fn)
    t, w = time.process_time(), time.perf_counter()
    rebuild_report(artifacts)
    return {"total": time.process_time() - t, "wall": time.perf_counter() - w, **spent}


def _one_process(cwd: Path, artifacts: str) -> dict[str, float]:
    r = subprocess.run([sys.executable, "-m", "bench.bench_report", "--artifacts", artifacts, "--once"], cwd=cwd,
                       capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise SystemExit(f"{cwd}: bench_report --once failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifacts", default="./artifacts", help="root of a finished run (default: make demo's)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--against", type=Path, default=None, help="a checkout of other code, timed alternately")
    ap.add_argument("--once", action="store_true", help="(internal) one rebuild in this process, as JSON")
    args = ap.parse_args()
    if args.once:
        print(json.dumps(rebuild_once(args.artifacts)))
        return
    if not list(Path(args.artifacts).glob("runs/*/run.json")):
        print(f"bench_report: skipped, {args.artifacts} holds no finished run (runs/<key>/run.json; "
              "`make demo` writes one to ./artifacts, or pass --artifacts)")
        return
    print(describe())
    variants = {"this code": ROOT} if args.against is None else {f"{args.against}": args.against, "this code": ROOT}
    rows: dict[str, list[dict[str, float]]] = {k: [] for k in variants}
    for _ in range(args.repeats):
        for name, cwd in variants.items():
            rows[name].append(_one_process(cwd, args.artifacts))
    for name, runs in rows.items():
        med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        print(f"{name}: report rebuilt in {med['total']:.2f} CPU-s ({med['wall']:.2f} s wall), median of "
              f"{len(runs)}; pictures: " + ", ".join(f"{k} {med[k]:.2f}" for k in PICTURES))
    print(describe())


if __name__ == "__main__":
    main()
