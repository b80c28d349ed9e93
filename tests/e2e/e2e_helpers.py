"""Helpers of the end-to-end tests (imported by name; tests/e2e is on sys.path): free ports, processes
started from Python and stopped by their own PID / process group, a Dask cluster of CLI processes."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Processes:
    """Processes this test started (each in a session of its own), stopped in reverse order."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}

    def spawn(self, name: str, argv: list[str], cwd: Path | str = ROOT, env: dict | None = None) -> subprocess.Popen:
        log = (self.logs / f"{name}.log").open("w")
        self.procs[name] = subprocess.Popen(argv, cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT,
                                            start_new_session=True)
        return self.procs[name]

    def log(self, name: str, tail: int = 3000) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace")[-tail:] if path.exists() else ""

    def stop_all(self, timeout: float = 20.0) -> None:
        """SIGTERM each process and its descendants, then SIGKILL what is left (by PID, never by name)."""
        for name in reversed(list(self.procs)):
            proc = self.procs[name]
            try:
                family = [psutil.Process(proc.pid), *psutil.Process(proc.pid).children(recursive=True)]
            except psutil.NoSuchProcess:
                family = []
            if proc.poll() is None:
                proc.terminate()
            _gone, alive = psutil.wait_procs(family, timeout=timeout)
            for p in alive:
                with contextlib.suppress(psutil.NoSuchProcess):
                    p.kill()
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)  # its own process group: anything it started and left
            proc.wait(timeout=10)
        leftovers = [n for n, p in self.procs.items() if p.poll() is None]
        assert not leftovers, f"still running after the teardown: {leftovers}"


def worker_dir(tmp: Path) -> Path:
    """A working directory for Dask workers holding folders named like the project's packages
    (a worker's spill space is ``<local dir>/storage``): they must not shadow the real ones."""
    wd = tmp / "dask-cwd"
    for name in ("storage", "tasks", "flows", "nvsgrasp"):
        (wd / name).mkdir(parents=True, exist_ok=True)
    return wd


@contextlib.contextmanager
def dask_cluster(procs: Processes, tmp: Path, n_workers: int = 2) -> Iterator[dict]:
    """``dask scheduler`` and ``n_workers`` × ``dask worker --nthreads 1`` on loopback (free ports),
    the workers in :func:`worker_dir` with it first on PYTHONPATH; yields the address and a client."""
    import distributed

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    wd = worker_dir(tmp)
    env = {**os.environ, "PYTHONPATH": str(wd), "PYTHONUNBUFFERED": "1"}
    dask = str(BIN / "dask")
    procs.spawn("dask-scheduler", [dask, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                   "--no-dashboard"], cwd=wd, env=env)
    for i in range(n_workers):
        procs.spawn(f"dask-worker-{i}", [dask, "worker", address, "--nthreads", "1", "--nworkers", "1",
                                         "--host", "127.0.0.1", "--no-dashboard", "--name", f"w{i}",
                                         "--local-directory", str(wd / "scratch")], cwd=wd, env=env)
    client = None
    deadline = time.monotonic() + 180
    try:
        while client is None:
            try:
                client = distributed.Client(address, timeout="5s", set_as_default=False)
            except OSError:
                if time.monotonic() > deadline or procs.procs["dask-scheduler"].poll() is not None:
                    raise AssertionError(f"dask scheduler did not come up:\n{procs.log('dask-scheduler')}") from None
                time.sleep(0.5)
        try:
            client.wait_for_workers(n_workers, timeout=max(1.0, deadline - time.monotonic()))
        except TimeoutError:
            raise AssertionError("dask workers did not join:\n" + "\n".join(
                procs.log(f"dask-worker-{i}") for i in range(n_workers))) from None
        yield {"address": address, "client": client, "cwd": wd}
    finally:
        if client is not None:
            client.close()


def manifests(root: Path) -> dict[tuple[str, str, str], dict]:
    """(scene, stage, key) -> manifest, for every artifact under the store ``root``."""
    out = {}
    for m in Path(root).glob("scenes/*/*/*/manifest.json"):
        doc = json.loads(m.read_text())
        if m.parent.name == doc["key"]:  # not a writer's .tmp-<key>-... folder (a run killed before its rename)
            out[(doc["scene"], doc["stage"], doc["key"])] = doc
    return out


def kill_a_busy_worker(client, stop: threading.Event, root: Path, stages: tuple[str, ...], out: dict) -> None:
    """SIGKILL (once) the Dask worker process that runs a task of one of ``stages``; ``out`` gets the
    worker, the stage, its PID and the manifests finished at that moment. Run in a thread."""
    while not stop.is_set():
        try:
            busy = {w: [k.split("_task-")[0] for k in keys] for w, keys in client.processing().items()}
            target = next(((w, st) for w, sts in busy.items() for st in sts if st in stages), None)
            if target:
                pid = client.run(os.getpid, workers=[target[0]])[target[0]]
                finished = manifests(root)
                os.kill(pid, signal.SIGKILL)
                out.update(worker=target[0], stage=target[1], pid=pid, finished=finished)
                return
        except (OSError, TimeoutError, KeyError):
            pass
        time.sleep(0.05)


def postgres_bindir() -> Path | None:
    """The folder holding PostgreSQL's ``initdb`` and ``pg_ctl``, found as scripts/setup.sh finds them:
    on PATH, else the newest /usr/lib/postgresql/<version>/bin (Debian keeps them off PATH)."""
    import shutil

    on_path = shutil.which("initdb")
    if on_path and shutil.which("pg_ctl"):
        return Path(os.path.realpath(on_path)).parent
    found = [d for d in Path("/usr/lib/postgresql").glob("*/bin") if (d / "initdb").exists() and (d / "pg_ctl").exists()]
    found.sort(key=lambda d: int(d.parent.name) if d.parent.name.isdigit() else -1)
    return found[-1] if found else None
