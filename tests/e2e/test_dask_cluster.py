"""`nvsgrasp run` on a Dask cluster of real processes (docs/flow.md, Task runners).

``dask scheduler`` and two ``dask worker --nthreads 1`` on loopback, the workers started in a
folder holding ``storage/``, ``tasks/``, ``flows/`` and ``nvsgrasp/`` (first on their PYTHONPATH; a
worker's spill space is also called ``storage``), then ``nvsgrasp run --set run.task_runner=dask
--set run.dask_address=...`` on two smoke scenes. While a splat or detect task runs, that worker's
process is killed with SIGKILL: the run must still complete with every scene, every artifact
finished before the kill must be untouched, and the killed task must have been computed again by
another process. Every process is stopped by its PID (tests/e2e/e2e_helpers.py).
"""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from e2e_helpers import ROOT, Processes, dask_cluster

from storage import ArtifactStore
from tasks.graph import artifact_names

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(900)]

NVSGRASP = [sys.executable, "-m", "flows.cli"]
KILL_STAGES = ("splat", "detect")


# a lambda: cloudpickle sends it by value (a function of a test module would be imported by name
# on the worker, which has no tests/ on its path)
_module_file = lambda name: str(__import__(name).__spec__.origin or list(__import__(name).__path__))


def _manifests(root) -> dict[tuple[str, str], dict]:
    return {(m.parts[-4], m.parts[-3]): json.loads(m.read_text()) for m in root.glob("scenes/*/*/*/manifest.json")}


def _kill_when_busy(client, stop: threading.Event, root, out: dict) -> None:
    """SIGKILL the worker process running a splat or detect task (once); note what was finished then."""
    while not stop.is_set():
        try:
            busy = {w: [k.split("_task-")[0] for k in keys] for w, keys in client.processing().items()}
            target = next(((w, st) for w, sts in busy.items() for st in sts if st in KILL_STAGES), None)
            if target:
                pid = client.run(os.getpid, workers=[target[0]])[target[0]]
                finished = _manifests(root)
                os.kill(pid, signal.SIGKILL)
                out.update(worker=target[0], stage=target[1], pid=pid, finished=finished)
                return
        except (OSError, TimeoutError, KeyError):
            pass
        time.sleep(0.05)


def test_a_cli_run_on_a_dask_cluster_survives_a_killed_worker(tmp_path):
    procs = Processes(tmp_path / "logs")
    try:
        with dask_cluster(procs, tmp_path, n_workers=2) as cl:
            client, address = cl["client"], cl["address"]
            # the worker's folders named storage/, tasks/, flows/ do not shadow the project's packages
            for name in ("storage", "tasks", "flows", "nvsgrasp"):
                where = client.run(_module_file, name)
                assert all(str(ROOT) in f and str(cl["cwd"]) not in f for f in where.values()), (name, where)
            pids_before = set(client.run(os.getpid).values())
            root = tmp_path / "artifacts"
            env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
            env.update(PREFECT_HOME=str(tmp_path / "prefect-home"), PYTHONUNBUFFERED="1",
                       PREFECT_SERVER_ANALYTICS_ENABLED="false")
            stop, killed = threading.Event(), {}
            killer = threading.Thread(target=_kill_when_busy, args=(client, stop, root, killed), daemon=True)
            killer.start()
            try:
                r = subprocess.run([*NVSGRASP, "run", "--profile", "smoke", "--num-scenes", "2", "--artifacts",
                                    str(root), "--set", "run.task_runner=dask", "--set", f"run.dask_address={address}"],
                                   cwd=ROOT, env=env, capture_output=True, text=True, timeout=800, check=False)
            finally:
                stop.set()
                killer.join(timeout=30)
            pids_after = set(client.run(os.getpid).values())
        out = r.stdout + r.stderr
        assert r.returncode == 0, out[-6000:]
        assert killed, "no splat/detect task was seen running on a worker:\n" + out[-3000:]
        assert killed["pid"] not in pids_after and len(pids_after) == 2  # the nanny started a new process

        (run_json,) = root.glob("runs/*/run.json")
        doc = json.loads(run_json.read_text())
        assert {s: e["status"] for s, e in doc["scenes"].items()} == {"0000": "completed", "0001": "completed"}, doc
        store = ArtifactStore(root)
        branches = [st.split("-", 1)[1] for st in doc["scenes"]["0000"]["artifacts"] if st.startswith("post-")]
        for scene, entry in doc["scenes"].items():
            assert set(entry["artifacts"]) == set(artifact_names(branches))
            for stage, a in entry["artifacts"].items():
                assert store.check(stage, scene, a["key"]).state == "valid", (scene, stage)

        after = _manifests(root)
        # finished before the kill: untouched (same key, same creation time: not recomputed)
        for where, m in killed["finished"].items():
            assert (after[where]["key"], after[where]["created"]) == (m["key"], m["created"]), where
        # every stage ran in a worker process; the killed task was computed again by another one
        assert all(m["computed_by"]["pid"] in pids_before | pids_after for m in after.values())
        redone = [m for (scene, stage), m in after.items() if stage == killed["stage"] and (scene, stage)
                  not in killed["finished"]]
        assert redone and all(m["computed_by"]["pid"] != killed["pid"] for m in redone), (killed, redone)
    finally:
        procs.stop_all()
