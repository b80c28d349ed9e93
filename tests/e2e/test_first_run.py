"""`nvsgrasp run` the way a newcomer meets it: a fresh Prefect home, a busy machine, an interrupted run.

* A first run on a fresh Prefect home creates and migrates the server's database; while two busy
  loops held both cores that took longer than Prefect's 20 s ephemeral-server wait, and the run
  died with "Timed out while attempting to connect to ephemeral Prefect API server" and a
  "database is locked" traceback. It must finish (the loops hold the cores for the first 25 s, or
  until the flow begins if that is sooner).
* The first start on a machine keeps its migrated, empty database as a template; a later first start
  on another new home begins from a copy of it (checked after the busy run, on its template).
* A run killed with SIGKILL or SIGTERM must not leave its temporary Prefect server running (it did
  in 7 of 7 tries, ~200 MB each), and that server must have Prefect's analytics off.
"""

import contextlib
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from flows.prefect_server import DB_CACHE_ENV, TemporaryServer, _db_template, seed_database

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
NVSGRASP = [sys.executable, "-m", "flows.cli"]


def _fresh_env(home: Path, db_cache: Path | None = None) -> dict[str, str]:
    """The user's environment without any Prefect setting, and a new, empty Prefect home (and, with
    ``db_cache``, that folder as the database templates' cache)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(home), PYTHONUNBUFFERED="1")
    if db_cache is not None:
        env[DB_CACHE_ENV] = str(db_cache)
    return env


@pytest.fixture
def busy_cores():
    """Two sibling processes that keep both cores busy until the test stops them."""
    loops = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        yield loops
    finally:
        for p in loops:
            p.kill()
            p.wait()


def _wait_for(text: str, log: Path, proc: subprocess.Popen, timeout: float = 1500) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in log.read_text(errors="replace") or proc.poll() is not None:
            return
        time.sleep(0.5)
    raise AssertionError(f"{text!r} not printed within {timeout} s:\n{log.read_text()[-3000:]}")


def _command_log(output: Path) -> Path | None:
    """The log file the command named on stderr (``log: <path> (Prefect's own lines; ...)``), if it has yet."""
    for line in output.read_text(errors="replace").splitlines():
        if line.startswith("log: ") and " (Prefect's own lines" in line:
            return Path(line[len("log: "):line.index(" (Prefect's own lines")])
    return None


def _flow_began(output: Path) -> bool:
    """Prefect logged "Beginning flow run" (its server answered and the flow began) in the log file
    the command names in ``output``."""
    log = _command_log(output)
    return log is not None and log.exists() and "Beginning flow run" in log.read_text(errors="replace")


def _wait_for_flow_start(output: Path, proc: subprocess.Popen, timeout: float) -> bool:
    """Wait until the flow began (:func:`_flow_began`); False if the command ended first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        if _flow_began(output):
            return True
        time.sleep(0.5)
    raise AssertionError(f"the flow did not start within {timeout} s:\n{output.read_text()[-3000:]}")


#: How long the busy loops hold both cores at most: past the 20 s that Prefect's ephemeral server
#: waited for its first start (what timed out), so a run that still gave up there fails here.
BUSY_FOR_S = 25.0


def test_first_run_on_a_busy_machine_finishes(tmp_path, busy_cores, monkeypatch):
    """Both cores are busy from the start until the flow begins or :data:`BUSY_FOR_S` has passed,
    through the server's start and database migration (what timed out); then the loops stop, so the
    rest of the run costs what it costs. An empty template cache: the worst case, the first start on
    a machine, which migrates."""
    home, cache = tmp_path / "prefect-home", tmp_path / "db-cache"
    assert not home.exists()
    out_log, err_log = tmp_path / "stdout.log", tmp_path / "stderr.log"
    with out_log.open("w") as out_fh, err_log.open("w") as err_fh:
        proc = subprocess.Popen([*NVSGRASP, "run", "--profile", "smoke", "--num-scenes", "1", "--artifacts",
                                 str(tmp_path / "artifacts")], cwd=ROOT, env=_fresh_env(home, cache), stdout=out_fh,
                                stderr=err_fh, text=True)
    try:
        busy_until = time.monotonic() + BUSY_FOR_S
        while time.monotonic() < busy_until and proc.poll() is None and not _flow_began(err_log):
            time.sleep(0.5)
        assert all(p.poll() is None for p in busy_cores)  # the cores really were busy until then
        for p in busy_cores:
            p.kill()
        proc.wait(timeout=1500)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = out_log.read_text() + err_log.read_text()
    assert proc.returncode == 0, out[-6000:]
    assert "Traceback" not in out, out[-6000:]
    assert list((tmp_path / "artifacts").glob("runs/*/run.json")), out[-3000:]
    # stderr is a file here, so the progress comes as plain lines
    stderr = err_log.read_text()
    assert "scene 0000: splat" in stderr and "scene 0000 finished — stages 14/14 (100 %) · scenes 1/1 finished" in stderr, \
        stderr[-3000:]
    # the temporary server is named as such, with no "View at" link to a UI it does not serve
    assert "Prefect: a temporary server at http://127.0.0.1:" in stderr and "View at" not in out, stderr[-3000:]
    # Prefect's own lines went to the log file under the artifact root, named first on stderr, not here
    log = _command_log(err_log)
    assert log is not None and log.parent == tmp_path / "artifacts" / "logs", stderr[-3000:]
    lines = stderr.splitlines()
    named = lines.index(f"log: {log} (Prefect's own lines; --verbose shows them here)")
    assert named < min(i for i, ln in enumerate(lines) if "Prefect: a temporary server" in ln), stderr[-3000:]
    for prefect_line in ("Beginning flow run", "Created task run", "Finished in state", "computed artifact"):
        assert prefect_line not in out, (prefect_line, out[-3000:])
    logged = log.read_text()
    assert all(t in logged for t in ("Beginning flow run", "Finished in state Completed()", "computed artifact")), \
        logged[-3000:]
    # the progress counts stages: 14 per scene, the last line at all of them
    assert "scene 0000: splat — stages " in stderr and "done — stages 14/14 (100 %) · scenes 1/1 finished" in stderr, \
        stderr[-3000:]
    # the final block repeats the report's headline once, then each path once
    stdout = out_log.read_text()
    assert "Over 1 scene, the paper's conclusion that novel views add" in stdout and "**" not in stdout, stdout[-3000:]
    assert stdout.count("run.json:") == 1 and stdout.count("report.md") == 1, stdout[-3000:]
    assert stdout.splitlines()[-1] == f"log:      {log}", stdout[-3000:]
    monkeypatch.setenv(DB_CACHE_ENV, str(cache))
    _check_the_template(tmp_path, home, cache)


def _check_the_template(tmp_path: Path, used_home: Path, cache: Path) -> None:
    """The first start kept its migrated, empty database as the cache's template; a first start on
    another home copies it (a table added to the template shows up in the new home's database) and
    answers; a home with a database (the run's) is left alone by the copying step."""
    from prefect.settings import PREFECT_HOME, temporary_settings

    template = _db_template()
    assert template.parent == cache and [p.name for p in cache.iterdir()] == [template.name]  # kept for the next home
    with contextlib.closing(sqlite3.connect(template)) as db:
        assert db.execute("select count(*) from flow_run").fetchone() == (0,)  # migrated and empty
        db.execute("create table copied_from_the_template (x)")
        db.commit()

    def start(home: Path) -> None:
        with temporary_settings(updates={PREFECT_HOME: str(home)}):
            server = TemporaryServer(home)
            try:
                server.start(600)
            finally:
                server.stop()

    def tables(home: Path) -> set[str]:
        with contextlib.closing(sqlite3.connect(home / "prefect.db")) as db:
            return {r[0] for r in db.execute("select name from sqlite_master where type = 'table'")}

    start(tmp_path / "another-home")  # DB_CACHE_ENV names ``cache`` (the caller set it)
    assert {"copied_from_the_template", "flow_run"} <= tables(tmp_path / "another-home")
    with temporary_settings(updates={PREFECT_HOME: str(used_home)}):  # the step of start() that copies
        assert seed_database() == (None, False)  # an existing database is never replaced
    assert "copied_from_the_template" not in tables(used_home) and "flow_run" in tables(used_home)


def _descendants_when_flow_started(proc: subprocess.Popen, log: Path, timeout: float = 600) -> list[psutil.Process]:
    """Wait until the flow has begun (so its server answered), then list every process below ``proc``."""
    if not _wait_for_flow_start(log, proc, timeout):
        raise AssertionError(f"run exited early ({proc.returncode}):\n{log.read_text()[-3000:]}")
    return psutil.Process(proc.pid).children(recursive=True)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["kill-9", "sigterm"])
def test_a_killed_run_leaves_no_server_behind(tmp_path, sig):
    log = tmp_path / "run.log"
    with log.open("w") as fh:
        proc = subprocess.Popen([*NVSGRASP, "run", "--profile", "smoke", "--num-scenes", "1", "--artifacts",
                                 str(tmp_path / "artifacts")], cwd=ROOT, env=_fresh_env(tmp_path / "home"),
                                stdout=fh, stderr=subprocess.STDOUT)
    children: list[psutil.Process] = []
    try:
        children = _descendants_when_flow_started(proc, log)
        servers = [c for c in children if "uvicorn" in " ".join(c.cmdline()) or "prefect_server" in " ".join(c.cmdline())]
        assert servers, [c.cmdline() for c in children]
        analytics = {s.pid: s.environ().get("PREFECT_SERVER_ANALYTICS_ENABLED") for s in servers}
        os.kill(proc.pid, sig)
        proc.wait(timeout=60)
        _gone, alive = psutil.wait_procs(children, timeout=30)
        assert not alive, f"still running after the run was killed: {[p.cmdline() for p in alive]}"
        # the server nvsgrasp started sends no telemetry (offline, it logs "Failed to send telemetry")
        assert set(analytics.values()) == {"false"}, analytics
        if sig == signal.SIGKILL:  # a killed run cannot remove its server's log; the next start does
            stale = tmp_path / "home" / f"nvsgrasp-server-{proc.pid}.log"
            assert stale.exists(), sorted(p.name for p in (tmp_path / "home").iterdir())
            nxt = TemporaryServer(tmp_path / "home")
            try:
                nxt._spawn()
            finally:
                nxt.stop()
            assert not stale.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for c in children:
            if c.is_running():
                c.kill()
