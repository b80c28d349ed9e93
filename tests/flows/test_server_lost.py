"""A Prefect server that dies mid-run (issue: the run hung for minutes, no run.json, tracebacks).

A real server process, started here in a Prefect home of its own, is killed with SIGKILL while
``nvsgrasp run`` (a real subprocess pointed at it with PREFECT_API_URL) fits the scene's splat.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from flows.prefect_server import LOST_REFUSED_S, _free_port, server_env

REPO = Path(__file__).resolve().parents[2]


def _wait_for(what: str, cond, timeout: float, proc: subprocess.Popen | None = None) -> None:
    t0 = time.monotonic()
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"{what}: the process exited ({proc.returncode}) first")
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{what}: not within {timeout:.0f} s")
        time.sleep(0.2)


def _answers(url: str) -> bool:
    try:
        return httpx.get(f"{url}/health", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.mark.e2e
@pytest.mark.timeout(400)
def test_a_run_whose_server_dies_records_what_finished_and_exits_with_one_line(tmp_path, smoke_dataset):
    home = tmp_path / "prefect-home"
    home.mkdir()
    port = _free_port()
    url = f"http://127.0.0.1:{port}/api"
    env = {**server_env(), "PREFECT_HOME": str(home)}
    server = subprocess.Popen([sys.executable, "-m", "flows.prefect_server", "--port", str(port),
                               "--parent", str(os.getpid())], cwd=REPO, env=env, start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    root = tmp_path / "root"
    run = None
    try:
        _wait_for("the test's Prefect server answers", lambda: _answers(url), 240, server)
        run_env = {**os.environ, "PREFECT_API_URL": url, "PREFECT_HOME": str(home), "PYTHONPATH": str(REPO)}
        run = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", "--dataset", str(smoke_dataset),
                                "--scenes", "0", "--profile", "smoke", "--quiet", "--artifacts", str(root)],
                               cwd=REPO, env=run_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # Kill the server once the scene's first artifact is there (the splat fit has begun).
        _wait_for("the run writes its load artifact", lambda: any(root.glob("scenes/*/load/*/manifest.json")), 180, run)
        os.killpg(server.pid, signal.SIGKILL)
        killed = time.monotonic()
        server.wait(timeout=10)
        try:
            _out, err = run.communicate(timeout=90)
        except subprocess.TimeoutExpired:
            run.kill()
            _out, err = run.communicate()
            raise AssertionError(f"the run was still going 90 s after its server died:\n{err[-3000:]}") from None
        took = time.monotonic() - killed
    finally:
        if server.poll() is None:
            os.killpg(server.pid, signal.SIGKILL)
        if run is not None and run.poll() is None:
            run.kill()

    assert run.returncode == 2, err
    assert LOST_REFUSED_S <= took <= 60, took
    assert "Traceback" not in err, err
    errors = [ln for ln in err.splitlines() if ln.startswith("nvsgrasp: error:")]
    assert len(errors) == 1, err
    assert all(len(ln) <= 300 for ln in err.splitlines() if ln not in errors), err  # no event dumps
    line = errors[0]
    assert f"the Prefect server at {url} stopped answering (connection refused for" in line, line
    assert "make serve" in line and "what finished is reused" in line, line
    runs = list(root.glob("runs/*/run.json"))
    assert len(runs) == 1 and f"run.json (what finished): {runs[0]}" in line, (line, runs)
    doc = json.loads(runs[0].read_text())
    assert doc["report"] is None
    # The stage tasks run on (their results are files; only their state reports fail), so the scene
    # may have finished before the server was declared gone; if not, it says why it did not.
    scene = doc["scenes"]["0000"]
    assert (scene["status"] == "completed" and scene["error"] is None) or (
        scene["status"] == "failed" and scene["error"] == f"not finished: the Prefect server at {url} stopped answering"
    ), scene
    print(f"run exited {took:.1f} s after the server was killed; scene 0000 {scene['status']}")
    print(err)
    # Nothing half-written: every artifact the run left is valid (writes are atomic; a killed write
    # leaves at most a .tmp- folder, which is never read).
    from storage import list_artifacts

    arts = list_artifacts(str(root))
    assert arts and all(a["status"] == "valid" for a in arts), [(a["stage"], a["status"]) for a in arts]
