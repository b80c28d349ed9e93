"""The deployment on the pieces of a real installation (docs/flow.md, "On real machines"): a PostgreSQL
server (initdb in a temporary folder, pg_ctl on a free loopback port), a Prefect server on it, a
Dask cluster (``dask scheduler`` + two ``dask worker --nthreads 1``, started in a folder holding
``storage/``, ``tasks/``, ``flows/`` and ``nvsgrasp/``, which must not shadow the project's packages),
a process work pool, ``prefect deploy`` of deployment.yaml, a worker, and ``prefect deployment run
'nvs-grasp/run'`` of two smoke scenes with ``run.task_runner = "dask"``. While a splat or detect task
runs, that Dask worker's process is killed with SIGKILL.

Checked: the flow run is Completed (in the API and in Postgres's own ``flow_run`` table) with one
Completed task run per stage and scene; run.json lists two completed scenes with every artifact
valid; every stage ran in a Dask worker process, torch stages with ``torch_threads_for``'s threads;
every artifact finished before the kill is untouched and the killed stage was computed again by
another process; the report's files and the flow run's Prefect artifacts (through the REST API, in the
order the UI gets them); a threads run of ``nvsgrasp run`` on the same root recomputes nothing; and the
sweep deployment on the same store reuses the run's fit. PostgreSQL's
binaries are required, not optional: without them the test fails and says that scripts/setup.sh
installs them.
"""

import json
import os
import pwd
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import pandas as pd
import pytest
from e2e_helpers import (
    ROOT,
    Processes,
    dask_cluster,
    free_port,
    kill_a_busy_worker,
    manifests,
    postgres_bindir,
)

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(900)]

PREFECT = [sys.executable, "-m", "prefect"]


@pytest.fixture
def postgres():
    """A PostgreSQL server of its own (as the ``postgres`` user when we are root); yields its URL."""
    bindir = postgres_bindir()
    if bindir is None:
        pytest.fail("PostgreSQL binaries (initdb, pg_ctl) not found on PATH or in /usr/lib/postgresql/*/bin: "
                    "scripts/setup.sh installs them (Debian package postgresql); run `make setup`")
    base = Path(tempfile.mkdtemp(prefix="nvsgrasp-pg-"))  # under /tmp, which the postgres user can reach
    as_user: list[str] = []
    if os.geteuid() == 0:  # initdb and postgres refuse to run as root
        pw = pwd.getpwnam("postgres")
        os.chown(base, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, log, port = base / "data", base / "postgres.log", free_port()

    def run(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
        r = subprocess.run([*as_user, *argv], cwd=base, capture_output=True, text=True, timeout=timeout, check=False)
        assert r.returncode == 0, f"{argv[0]} failed:\n{r.stdout}{r.stderr}{log.read_text() if log.exists() else ''}"
        return r

    run(str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync")
    started = False
    try:
        run(str(bindir / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t", "120", "-o",
            f"-p {port} -c listen_addresses=127.0.0.1 -k {base} -c fsync=off", "start")
        started = True
        run(str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "prefect")

        def psql(sql: str) -> str:
            return run(str(bindir / "psql"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "-d", "prefect",
                       "-tAc", sql).stdout.strip()

        yield {"url": f"postgresql+asyncpg://postgres@127.0.0.1:{port}/prefect", "psql": psql}
    finally:
        if started:  # by its data folder (pg_ctl reads the postmaster's PID there), never by name
            subprocess.run([*as_user, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"],
                           cwd=base, capture_output=True, timeout=60, check=False)
        shutil.rmtree(base, ignore_errors=True)


def _get(url: str, timeout: float = 5.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read() or b"null")


# a lambda: cloudpickle sends it by value (a function of a test module would be imported by name
# on the worker, which has no tests/ on its path)
_module_file = lambda name: str(__import__(name).__spec__.origin or list(__import__(name).__path__))


def _check_the_workers_see_the_project(cl) -> None:
    """The workers' folders named storage/, tasks/, ... do not shadow the project's packages, and a
    torch stage inside a worker gets ``torch_threads_for``'s threads (usable cores // nthreads)."""
    from tasks.common import torch_threads_for

    client = cl["client"]
    for name in ("storage", "tasks", "flows", "nvsgrasp"):
        where = client.run(_module_file, name)
        assert all(str(ROOT) in f and str(cl["cwd"]) not in f for f in where.values()), (name, where)
    cores = len(os.sched_getaffinity(0))
    assert client.submit(torch_threads_for, 64, pure=False).result() == min(64, cores)
    assert client.submit(torch_threads_for, 1, pure=False).result() == 1
    assert torch_threads_for(64) == 64  # outside a worker: run.torch_threads as given


def _check_the_kill(root: Path, killed: dict, pids_before: set, pids_after: set) -> None:
    """Every artifact finished before the kill is untouched, the killed stage was computed again by
    another process, and every stage ran in a Dask worker process (torch stages on 1 thread)."""
    from tasks.stages import DETECT_NET, DETECT_VIEW

    assert killed, "no splat/detect task was seen running on a worker"
    assert killed["pid"] not in pids_after and len(pids_after) == 2  # the nanny started a new process
    after = manifests(root)
    for where, m in killed["finished"].items():  # same key, same creation time: not recomputed
        assert after[where]["created"] == m["created"], where
    redone = [m for where, m in after.items() if where[1] == killed["stage"] and where not in killed["finished"]]
    assert redone and all(m["computed_by"]["pid"] != killed["pid"] for m in redone), (killed, redone)
    for (scene, stage, _), m in after.items():
        by = m["computed_by"]
        assert by["pid"] != os.getpid() and by["pid"] in pids_before | pids_after, (scene, stage, by)
        if stage not in (DETECT_VIEW, DETECT_NET):  # written by the detect task, in its worker
            assert by["dask_worker"].startswith("tcp://127.0.0.1:"), (scene, stage, by)
        if stage in ("splat", "render", "detect"):
            assert by["torch_threads"] == 1, (stage, by)
    assert len({m["computed_by"]["pid"] for m in after.values()}) >= 2  # both workers took work


def _check_the_task_runs(api: str, run_id: str, run_key: str, branches: list[str]) -> None:
    """One task run per stage and scene (the rerun on another worker reuses the killed one's task
    run id) and the dataset and reduce tasks, each Completed."""
    from tasks.graph import artifact_names

    deadline = time.monotonic() + 60  # task run states reach the API as events, after the flow run's end
    while True:
        runs = _post(f"{api}/task_runs/filter", {"flow_runs": {"id": {"any_": [run_id]}}, "limit": 200})
        other = [(tr["name"], tr["state"]["type"]) for tr in runs if tr["state"]["type"] != "COMPLETED"]
        if not other or time.monotonic() > deadline:
            break
        time.sleep(1)
    names = sorted(tr["name"] for tr in runs)
    assert names == sorted(["dataset", f"reduce-{run_key}",
                            *(f"{st}-{s}" for s in ("0000", "0001") for st in artifact_names(branches))]), names
    assert not other, other


def _check_the_report(api: str, run_id: str, rdir: Path, branches: list[str]) -> None:
    """The report's Parquet tables and PNGs, and the flow run's Prefect artifacts in the order the UI
    gets them (the API's default sort, descending id): the report first, then the scenes table and the
    progress bar, all of the flow run itself (none of a task run), no image artifact repeating a picture."""
    counts = pd.read_parquet(rdir / "counts.parquet")
    assert set(counts["branch"]) == set(branches)
    assert set(counts["set"]) == {"real", "nvs", "real+nvs", "oracle", "real+oracle"}  # dataset views: G_oracle
    assert (counts["n_fc"] > 0).all() and (counts["n_covered"] > 0).all()  # the smoke profile finds real grasps
    assert len(pd.read_parquet(rdir / "contributions.parquet")) == 2 * len(branches)  # per scene and branch
    for fig in ("fig3_fc_gain.png", "fig4_covered_gain.png"):
        assert (rdir / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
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
    assert [r["scene"] for r in rows] == ["0000", "0001"] and {r["status"] for r in rows} == {"completed"}


def _check_the_sweep_deployment(api: str, cli, artifacts: Path, procs) -> None:
    """The sweep deployment (threads runner) on the run's store: its M = 3 fit is the run's, so only
    N = 2 is new work; its report is the newest artifact of its flow run, and no image artifact."""
    dep = _get(f"{api}/deployments/name/nvs-grasp-sweep/sweep")
    assert dep["parameters"]["grid"] == "demo" and dep["parameters"]["num_scenes"] == 2
    grid = json.dumps({"num_real": [3], "num_novel": [0, 2], "strategies": ["random"]})
    r = cli("deployment", "run", "nvs-grasp-sweep/sweep", "--watch", "--watch-timeout", "400",
            "-p", "profile=smoke", "-p", "num_scenes=1", "-p", f"grid={grid}", "-p", f"artifacts={artifacts}",
            timeout=460)
    assert r.returncode == 0, r.stdout + r.stderr + procs.log("worker", 6000)
    sweep_id = next(line.split()[-1] for line in r.stdout.splitlines() if "UUID:" in line)
    assert _get(f"{api}/flow_runs/{sweep_id}")["state"]["name"] == "Completed"
    (sweep_json,) = artifacts.glob("sweeps/*/sweep.json")
    sweep = json.loads(sweep_json.read_text())
    assert sweep["plan"]["fits"] == {"needed": 1, "cached": 1}  # the deployment run's splat
    assert [p["label"] for p in sweep["points"]] == ["M3-N0", "M3-N2-random"]
    assert all(e["status"] == "completed" for p in sweep["points"] for e in p["scenes"].values())
    sdir = Path(sweep["report"]).parent
    assert (sdir / "fc_added_vs_n.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(pd.read_parquet(sdir / "upper_bound.parquet"))
    found = _post(f"{api}/artifacts/filter", {"artifacts": {"flow_run_id": {"any_": [sweep_id]},
                                                            "type": {"not_any_": ["result"]}}})
    report = found[0]
    assert report["key"] == "nvs-grasp-sweep-report" and report["task_run_id"] is None, [a["key"] for a in found]
    assert "data:image/png;base64," in report["data"] and not any(a["type"] == "image" for a in found)


def test_deployment_on_postgres_and_dask(postgres, tmp_path):
    from storage import ArtifactStore
    from tasks.graph import artifact_names

    procs = Processes(tmp_path / "logs")
    port = free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update({"PREFECT_HOME": str(tmp_path / "prefect-home"), "PREFECT_API_URL": api,
                "PREFECT_SERVER_DATABASE_CONNECTION_URL": postgres["url"],
                "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1", "PREFECT_SERVER_UI_ENABLED": "false",
                "PREFECT_WORKER_QUERY_SECONDS": "1", "PREFECT_CLI_COLORS": "false", "PREFECT_CLI_WRAP_LINES": "false",
                "PROJECT_ROOT": str(ROOT), "PYTHONUNBUFFERED": "1", "PREFECT_LOGGING_LEVEL": "WARNING"})

    def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run([*PREFECT, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout,
                              check=False)

    try:
        server = procs.spawn("server", [*PREFECT, "server", "start", "--host", "127.0.0.1", "--port", str(port)],
                             env=env)
        with dask_cluster(procs, tmp_path, n_workers=2) as cl:  # starts while the server migrates its database
            _check_the_workers_see_the_project(cl)
            _wait_healthy(api, server, procs)
            assert postgres["psql"]("select count(*) from alembic_version") == "1"  # Prefect's schema is in Postgres

            r = cli("work-pool", "create", "local", "--type", "process")
            assert r.returncode == 0, r.stdout + r.stderr
            r = cli("deploy", "--prefect-file", "deployment.yaml", "--all")
            assert r.returncode == 0 and "nvs-grasp/run" in r.stdout, r.stdout + r.stderr
            dep = _get(f"{api}/deployments/name/nvs-grasp/run")
            assert dep["parameters"] == {"dataset": "synthetic", "profile": "demo", "num_scenes": 3,
                                         "artifacts": "./artifacts"}
            assert str(ROOT) in json.dumps(dep["pull_steps"])  # PROJECT_ROOT was substituted
            procs.spawn("worker", [*PREFECT, "worker", "start", "--pool", "local"], env=env)

            artifacts = tmp_path / "artifacts"
            config = {"run": {"task_runner": "dask", "dask_address": cl["address"]}}
            pids_before = set(cl["client"].run(os.getpid).values())
            stop, killed = threading.Event(), {}
            killer = threading.Thread(target=kill_a_busy_worker, daemon=True,
                                      args=(cl["client"], stop, artifacts, ("splat", "detect"), killed))
            killer.start()
            try:
                r = cli("deployment", "run", "nvs-grasp/run", "--watch", "--watch-timeout", "600",
                        "-p", "profile=smoke", "-p", "num_scenes=2", "-p", f"artifacts={artifacts}",
                        "-p", f"config={json.dumps(config)}", timeout=660)
            finally:
                stop.set()
                killer.join(timeout=30)
            assert r.returncode == 0, r.stdout + r.stderr + procs.log("worker", 6000)
            pids_after = set(cl["client"].run(os.getpid).values())

        run_id = next(line.split()[-1] for line in r.stdout.splitlines() if "UUID:" in line)
        fr = _get(f"{api}/flow_runs/{run_id}")
        assert fr["state"]["type"] == "COMPLETED" and fr["state"]["name"] == "Completed", fr["state"]
        assert fr["parameters"]["config"] == config
        assert postgres["psql"](f"select state_type from flow_run where id = '{run_id}'") == "COMPLETED"

        (run_json,) = artifacts.glob("runs/*/run.json")
        doc = json.loads(run_json.read_text())
        assert {s: e["status"] for s, e in doc["scenes"].items()} == dict.fromkeys(("0000", "0001"), "completed"), doc["scenes"]
        assert doc["config"]["run"]["task_runner"] == "dask"
        store = ArtifactStore(artifacts)
        branches = [st.split("-", 1)[1] for st in doc["scenes"]["0000"]["artifacts"] if st.startswith("post-")]
        for scene, entry in doc["scenes"].items():
            assert set(entry["artifacts"]) == set(artifact_names(branches))
            for stage, a in entry["artifacts"].items():
                assert store.check(stage, scene, a["key"]).state == "valid", (scene, stage)
        _check_the_kill(artifacts, killed, pids_before, pids_after)
        _check_the_task_runs(api, run_id, doc["run_key"], branches)
        _check_the_report(api, run_id, Path(doc["report"]).parent, branches)

        # the same artifacts a threads run uses: `nvsgrasp run` on this root (and this server) recomputes nothing
        before = manifests(artifacts)
        r = subprocess.run([sys.executable, "-m", "flows.cli", "run", "--profile", "smoke", "--num-scenes", "2",
                            "--artifacts", str(artifacts)], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=300, check=False)
        assert r.returncode == 0, r.stdout + r.stderr
        assert manifests(artifacts) == before
        again = max((json.loads(p.read_text()) for p in artifacts.glob("runs/*/run.json")), key=lambda d: d["created"])
        assert again["config"]["run"]["task_runner"] == "threads"
        assert {s: e["artifacts"] for s, e in again["scenes"].items()} == {s: e["artifacts"] for s, e in doc["scenes"].items()}
        _check_the_sweep_deployment(api, cli, artifacts, procs)
    finally:
        procs.stop_all()


def _wait_healthy(api: str, server, procs, timeout: float = 600) -> None:
    deadline = time.monotonic() + timeout
    while True:
        assert server.poll() is None, f"prefect server exited:\n{procs.log('server')}"
        try:
            _get(f"{api}/health", timeout=2)
            return
        except OSError:
            assert time.monotonic() < deadline, f"prefect server not healthy:\n{procs.log('server')}"
            time.sleep(0.5)


def _post(url: str, body: dict, timeout: float = 10.0):
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.loads(r.read() or b"null")
