"""The deployment on the pieces of a real installation (docs/flow.md, "On real machines"): a PostgreSQL
server (initdb in a temporary folder, pg_ctl on a free loopback port), a Prefect server on it, a
Dask cluster (``dask scheduler`` + two ``dask worker``), a process work pool, ``prefect deploy`` of
deployment.yaml, a worker, and ``prefect deployment run 'nvs-grasp/run'`` of two smoke scenes
with ``run.task_runner = "dask"``. Checked: the flow run is Completed (in the API and in Postgres's
own ``flow_run`` table), run.json lists two completed scenes, and the stages ran on the Dask
workers. PostgreSQL's binaries are required, not optional: without them the test fails and says
that scripts/setup.sh installs them.
"""

import json
import os
import pwd
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest
from e2e_helpers import ROOT, Processes, dask_cluster, free_port, postgres_bindir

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


def test_deployment_on_postgres_and_dask(postgres, tmp_path):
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
            deadline = time.monotonic() + 600
            while True:
                assert server.poll() is None, f"prefect server exited:\n{procs.log('server')}"
                try:
                    _get(f"{api}/health", timeout=2)
                    break
                except OSError:
                    assert time.monotonic() < deadline, f"prefect server not healthy:\n{procs.log('server')}"
                    time.sleep(0.5)
            assert postgres["psql"]("select count(*) from alembic_version") == "1"  # Prefect's schema is in Postgres

            r = cli("work-pool", "create", "local", "--type", "process")
            assert r.returncode == 0, r.stdout + r.stderr
            r = cli("deploy", "--prefect-file", "deployment.yaml", "--all")
            assert r.returncode == 0 and "nvs-grasp/run" in r.stdout, r.stdout + r.stderr
            procs.spawn("worker", [*PREFECT, "worker", "start", "--pool", "local"], env=env)

            artifacts = tmp_path / "artifacts"
            config = {"run": {"task_runner": "dask", "dask_address": cl["address"]}}
            r = cli("deployment", "run", "nvs-grasp/run", "--watch", "--watch-timeout", "600",
                    "-p", "profile=smoke", "-p", "num_scenes=2", "-p", f"artifacts={artifacts}",
                    "-p", f"config={json.dumps(config)}", timeout=660)
            assert r.returncode == 0, r.stdout + r.stderr + procs.log("worker", 6000)
            worker_pids = set(cl["client"].run(os.getpid).values())

        run_id = next(line.split()[-1] for line in r.stdout.splitlines() if "UUID:" in line)
        fr = _get(f"{api}/flow_runs/{run_id}")
        assert fr["state"]["type"] == "COMPLETED" and fr["state"]["name"] == "Completed", fr["state"]
        assert fr["parameters"]["config"] == config
        assert postgres["psql"](f"select state_type from flow_run where id = '{run_id}'") == "COMPLETED"

        (run_json,) = artifacts.glob("runs/*/run.json")
        doc = json.loads(run_json.read_text())
        assert {s: e["status"] for s, e in doc["scenes"].items()} == dict.fromkeys(("0000", "0001"), "completed"), doc["scenes"]
        assert doc["config"]["run"]["task_runner"] == "dask"
        pids = {json.loads(m.read_text())["computed_by"]["pid"] for m in artifacts.glob("scenes/*/*/*/manifest.json")}
        assert pids and pids <= worker_pids, (pids, worker_pids)  # every stage on a Dask worker
    finally:
        procs.stop_all()
