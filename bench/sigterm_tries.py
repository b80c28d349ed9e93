"""SIGTERM a `nvsgrasp run` as its flow begins, many times, and count how each run ended.

    .venv/bin/python -m bench.sigterm_tries --tries 24 --busy

Each try starts `nvsgrasp run --profile smoke --num-scenes 1` on a new Prefect home and artifact root
(temporary folders), waits until Prefect logs "Beginning flow run" in the log file the command names,
sends SIGTERM and waits up to ``--wait`` seconds. Printed per try: the exit status (130: it unwound
like Ctrl-C; 143: the SIGTERM watchdog ended it, flows/cli/console.py) and the seconds from the
signal to the exit, or "still running" (then it is killed). ``--busy`` keeps both cores busy with
two loops for the whole measurement, which is where a lost interrupt was seen (docs/flow.md,
SIGTERM). Not a unit test: the race it looks for is rare.
"""

from __future__ import annotations

import argparse
import collections
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench._machine import describe

ROOT = Path(__file__).resolve().parents[1]


def _flow_began(output: Path) -> bool:
    for line in output.read_text(errors="replace").splitlines():
        if line.startswith("log: ") and " (Prefect's own lines" in line:
            log = Path(line[len("log: "):line.index(" (Prefect's own lines")])
            return log.exists() and "Beginning flow run" in log.read_text(errors="replace")
    return False


def one_try(delay_s: float, wait_s: float) -> str:
    """One run, SIGTERM'd ``delay_s`` after its flow began: "exit N after S s" or "still running"."""
    with tempfile.TemporaryDirectory() as tmp:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
        env.update(PREFECT_HOME=os.path.join(tmp, "home"), PYTHONUNBUFFERED="1")
        output = Path(tmp) / "output.log"
        with output.open("w") as fh:
            proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", "--profile", "smoke", "--num-scenes",
                                     "1", "--artifacts", os.path.join(tmp, "artifacts")], cwd=ROOT, env=env,
                                    stdout=fh, stderr=subprocess.STDOUT)
        try:
            while not _flow_began(output):
                if proc.poll() is not None:
                    return f"ended before its flow began (exit {proc.returncode})"
                time.sleep(0.25)
            time.sleep(delay_s)
            t0 = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=wait_s)
            except subprocess.TimeoutExpired:
                return "still running"
            return f"exit {proc.returncode} after {time.monotonic() - t0:.1f} s"
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            time.sleep(1.0)  # the temporary server follows its parent within a second (flows.prefect_server)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tries", type=int, default=6)
    p.add_argument("--busy", action="store_true", help="two busy loops hold both cores meanwhile")
    p.add_argument("--wait", type=float, default=45.0, help="seconds to wait for the exit after the signal")
    args = p.parse_args()
    print(describe())
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2 if args.busy else 0)]
    outcomes: collections.Counter[str] = collections.Counter()
    try:
        for i in range(args.tries):
            got = one_try(delay_s=0.05 * (i % 4), wait_s=args.wait)
            print(f"try {i + 1}: {got}", flush=True)
            outcomes[got.split(" after ")[0]] += 1
    finally:
        for lp in loops:
            lp.kill()
            lp.wait()
    print("outcomes: " + ", ".join(f"{k}: {v}" for k, v in sorted(outcomes.items())))
    print(describe())


if __name__ == "__main__":
    main()
