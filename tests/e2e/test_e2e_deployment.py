"""End to end with the real thing (docs/flow.md, Tests): Prefect server on a free loopback port,
a process work pool, `prefect deploy` from deployment.yaml, a worker, `prefect deployment run
'nvs-grasp/run'` on a tiny synthetic dataset; then run.json, every artifact's manifest and
payload, the report and the Prefect artifacts (through the REST API) are checked, and every
process the test started is stopped by its PID (why: docs/flow.md, Tests).
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pandas as pd
import pytest

from nvsgrasp.postprocess import BRANCHES as POST_BRANCHES
from storage import ArtifactStore

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parents[2]
PREFECT = [sys.executable, "-m", "prefect"]
BRANCHES = tuple(POST_BRANCHES)  # every declared branch: raw, nms, nms30, cluster


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read() or b"null")


def _post(url: str, body: dict):
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _wait_healthy(api: str, proc: subprocess.Popen, log: Path, timeout: float = 600.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"prefect server exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            _get(f"{api}/health", timeout=2)
            return
        except OSError:
            time.sleep(0.5)
    raise AssertionError(f"prefect server not healthy after {timeout} s:\n{log.read_text()[-3000:]}")


def _stop(proc: subprocess.Popen, timeout: float = 20.0) -> None:
    """SIGTERM our process, then SIGKILL its own process group if it does not stop."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


@pytest.fixture
def prefect_stack(tmp_path):
    port = _free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect-home"), "PREFECT_API_URL": api,
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1", "PREFECT_SERVER_UI_ENABLED": "false",
           "PREFECT_WORKER_QUERY_SECONDS": "1", "PREFECT_CLI_COLORS": "false", "PREFECT_CLI_WRAP_LINES": "false",
           "PROJECT_ROOT": str(ROOT), "PYTHONUNBUFFERED": "1", "PREFECT_LOGGING_LEVEL": "WARNING"}
    env.pop("PREFECT_PROFILE", None)
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}

    def spawn(name: str, *args: str) -> subprocess.Popen:
        logs[name] = tmp_path / f"{name}.log"
        procs[name] = subprocess.Popen([*PREFECT, *args], cwd=ROOT, env=env, stdout=logs[name].open("w"),
                                       stderr=subprocess.STDOUT, start_new_session=True)
        return procs[name]

    def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run([*PREFECT, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout, check=False)

    server = spawn("server", "server", "start", "--host", "127.0.0.1", "--port", str(port))
    try:
        _wait_healthy(api, server, logs["server"])
        yield {"api": api, "env": env, "spawn": spawn, "cli": cli, "logs": logs, "tmp": tmp_path}
    finally:
        for name in [n for n in procs if n != "server"] + ["server"]:  # workers first, then the server
            _stop(procs[name])
        assert all(p.poll() is not None for p in procs.values()), "a process outlived the teardown"


def test_deployment_run_completes(prefect_stack):
    st = prefect_stack
    cli, api = st["cli"], st["api"]
    r = cli("work-pool", "create", "local", "--type", "process")
    assert r.returncode == 0, r.stdout + r.stderr
    r = cli("deploy", "--prefect-file", "deployment.yaml", "--all")
    assert r.returncode == 0 and "nvs-grasp/run" in r.stdout, r.stdout + r.stderr
    dep = _get(f"{api}/deployments/name/nvs-grasp/run")
    assert dep["parameters"] == {"dataset": "synthetic", "profile": "demo", "num_scenes": 3, "artifacts": "./artifacts"}
    assert str(ROOT) in json.dumps(dep["pull_steps"])  # PROJECT_ROOT was substituted
    st["spawn"]("worker", "worker", "start", "--pool", "local")

    artifacts = st["tmp"] / "artifacts"
    r = cli("deployment", "run", "nvs-grasp/run", "--watch", "--watch-timeout", "400",
            "-p", "profile=smoke", "-p", "num_scenes=1", "-p", f"artifacts={artifacts}", timeout=460)
    worker_log = st["logs"]["worker"].read_text()[-4000:]
    assert r.returncode == 0, r.stdout + r.stderr + worker_log
    run_id = next(line.split()[-1] for line in r.stdout.splitlines() if "UUID:" in line)
    fr = _get(f"{api}/flow_runs/{run_id}")
    assert fr["state"]["type"] == "COMPLETED" and fr["state"]["name"] == "Completed", fr["state"]

    # run.json and every artifact it names: manifest present, payload sha256 verified
    (run_json,) = artifacts.glob("runs/*/run.json")
    doc = json.loads(run_json.read_text())
    assert set(doc) == {"run_key", "created", "dataset", "profile", "config", "scenes", "readings", "report"}
    assert doc["profile"] == "smoke" and Path(doc["dataset"]).parent == artifacts / "datasets"
    assert list(doc["scenes"]) == ["0000"] and doc["scenes"]["0000"]["status"] == "completed"
    store = ArtifactStore(artifacts)
    arts = doc["scenes"]["0000"]["artifacts"]
    assert len(arts) == 6 + 2 * len(BRANCHES)
    for stage, a in arts.items():
        assert store.check(stage, "0000", a["key"]).state == "valid", stage
        manifest = json.loads((Path(a["path"]) / "manifest.json").read_text())
        assert manifest["stage"] == stage and manifest["key"] == a["key"] and manifest["files"]

    # the report: Parquet tables and PNGs
    rdir = Path(doc["report"]).parent
    counts = pd.read_parquet(rdir / "counts.parquet")
    assert set(counts["branch"]) == set(BRANCHES)
    assert set(counts["set"]) == {"real", "nvs", "real+nvs", "oracle", "real+oracle"}  # dataset views: G_oracle
    assert (counts["n_fc"] > 0).all() and (counts["n_covered"] > 0).all()  # the smoke profile finds real grasps
    assert len(pd.read_parquet(rdir / "contributions.parquet")) == len(BRANCHES)
    for fig in ("fig3_fc_gain.png", "fig4_covered_gain.png"):
        assert (rdir / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # Prefect artifacts of this flow run, through the REST API, in the order the UI gets them (the API's
    # default sort, descending id): the report first, then the scenes table and the progress bar, all of
    # the flow run itself (no task run's), and no image artifact repeating a picture of the report
    found = _post(f"{api}/artifacts/filter", {"artifacts": {"flow_run_id": {"any_": [run_id]},
                                                            "type": {"not_any_": ["result"]}}})
    by_key = {a["key"]: a for a in found if a.get("key")}
    assert found[0]["key"] == "nvs-grasp-report" and len(found) == 3, [(a["key"], a["type"]) for a in found]
    assert set(by_key) == {"nvs-grasp-report", "nvs-grasp-scenes", "nvs-grasp-progress"}
    assert all(a["task_run_id"] is None for a in found)
    assert by_key["nvs-grasp-progress"]["type"] == "progress" and float(by_key["nvs-grasp-progress"]["data"]) == 100.0
    assert "data:image/png;base64," in by_key["nvs-grasp-report"]["data"]
    assert len(by_key["nvs-grasp-report"]["data"].encode()) < 5_000_000
    rows = by_key["nvs-grasp-scenes"]["data"]
    rows = json.loads(rows) if isinstance(rows, str) else rows
    assert rows[0]["scene"] == "0000" and rows[0]["status"] == "completed"

    # The sweep deployment on the same store: its M = 3 fit is the run's, so only N = 2 is new work.
    dep = _get(f"{api}/deployments/name/nvs-grasp-sweep/sweep")
    assert dep["parameters"]["grid"] == "demo" and dep["parameters"]["num_scenes"] == 2
    grid = json.dumps({"num_real": [3], "num_novel": [0, 2], "strategies": ["dataset", "random"]})
    r = cli("deployment", "run", "nvs-grasp-sweep/sweep", "--watch", "--watch-timeout", "400",
            "-p", "profile=smoke", "-p", "num_scenes=1", "-p", f"grid={grid}", "-p", f"artifacts={artifacts}",
            timeout=460)
    assert r.returncode == 0, r.stdout + r.stderr + st["logs"]["worker"].read_text()[-4000:]
    sweep_id = next(line.split()[-1] for line in r.stdout.splitlines() if "UUID:" in line)
    assert _get(f"{api}/flow_runs/{sweep_id}")["state"]["name"] == "Completed"
    (sweep_json,) = artifacts.glob("sweeps/*/sweep.json")
    sweep = json.loads(sweep_json.read_text())
    assert sweep["plan"]["fits"] == {"needed": 1, "cached": 1}  # the deployment run's splat
    assert [p["label"] for p in sweep["points"]] == ["M3-N0", "M3-N2-dataset", "M3-N2-random"]
    assert all(e["status"] == "completed" for p in sweep["points"] for e in p["scenes"].values())
    sdir = Path(sweep["report"]).parent
    assert (sdir / "fc_added_vs_n.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(pd.read_parquet(sdir / "upper_bound.parquet"))
    found = _post(f"{api}/artifacts/filter", {"artifacts": {"flow_run_id": {"any_": [sweep_id]},
                                                            "type": {"not_any_": ["result"]}}})
    report = found[0]  # the newest of the sweep's flow run: its report, of the flow run itself; no image artifact
    assert report["key"] == "nvs-grasp-sweep-report" and report["task_run_id"] is None, [a["key"] for a in found]
    assert "data:image/png;base64," in report["data"] and not any(a["type"] == "image" for a in found)
