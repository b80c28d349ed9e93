"""The flow on a real Dask cluster (``run.task_runner = "dask"``; docs/flow.md, Task runners).

A ``distributed.LocalCluster`` of two worker processes (one thread each) runs the smoke dataset's
two scenes through :func:`flows.nvs_grasp.run_pipeline`; one worker is killed with SIGKILL while it
runs a splat, render or detect task. Checked: every scene completes, each stage ran in a worker
process (the manifests' ``computed_by``) with the torch-thread rule, Prefect records the rerun task
as Completed, and a threads run on the same root finds every artifact under the same key. A
scheduler without workers, and a cluster that loses every worker, fail in bounded time with one
line naming ``run.dask_address``; a task whose worker dies every time fails its scene alone.
"""

import json
import os
import signal
import threading
import time

import distributed  # the dask extra, which scripts/setup.sh installs
import pytest
from flow_helpers import manifests

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(600)]

TORCH_STAGES = ("splat", "render", "detect")


def _cluster(n_workers: int):
    return distributed.LocalCluster(processes=True, n_workers=n_workers, threads_per_worker=1,
                                    dashboard_address=None, host="127.0.0.1")


def _dask(address: str, **run) -> dict:
    return {"run": {"task_runner": "dask", "dask_address": address, **run}}


def _run(dataset, root, config, **kw):
    from flows.nvs_grasp import run_pipeline

    return run_pipeline(dataset=str(dataset), num_scenes=2, profile="smoke", config=config, artifacts=str(root), **kw)


def _kill_a_worker_mid_stage(client, stop: threading.Event, killed: dict) -> None:
    """Once a worker runs a splat, render or detect task, SIGKILL that worker's process (once)."""
    pids = {}
    while not stop.is_set() and not killed:
        try:
            busy = {w: keys for w, keys in client.processing().items() if keys}
            pids = pids or client.run(os.getpid)
        except (OSError, TimeoutError):
            return
        for w, keys in busy.items():
            stage = next((k.split("_task-")[0] for k in keys if k.split("_task-")[0] in TORCH_STAGES), None)
            if stage and w in pids:
                os.kill(pids[w], signal.SIGKILL)
                killed.update(pid=pids[w], worker=w, stage=stage, at=time.time())
                return
        time.sleep(0.05)


def _last_flow_run_task_states(flow_name: str = "nvs-grasp") -> list[tuple[str, list[str]]]:
    """(task run name, its state types in order) for each task run of the newest flow run of ``flow_name``."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName, FlowRunFilter, FlowRunFilterId
    from prefect.client.schemas.sorting import FlowRunSort

    with get_client(sync_client=True) as c:
        (fr,) = c.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=[flow_name])),
                                 sort=FlowRunSort.START_TIME_DESC, limit=1)
        runs = c.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[fr.id])), limit=200)
        return [(tr.name, [s.type.value for s in sorted(c.read_task_run_states(tr.id), key=lambda s: s.timestamp)])
                for tr in runs]


def test_the_flow_runs_on_a_dask_cluster_and_survives_a_killed_worker(prefect_api, smoke_dataset, tmp_path):
    from flows.scheduler import all_branches
    from tasks.common import torch_threads_for
    from tasks.graph import artifact_names
    from tasks.stages import DETECT_NET, DETECT_VIEW

    root = tmp_path / "artifacts"
    with _cluster(2) as cluster, distributed.Client(cluster, set_as_default=False) as client:
        workers_before = set(client.run(os.getpid).values())
        # the torch-thread rule inside a worker: run.torch_threads capped at usable cores // worker threads
        cores = len(os.sched_getaffinity(0))
        assert client.submit(torch_threads_for, 64, pure=False).result() == min(64, cores)
        assert client.submit(torch_threads_for, 1, pure=False).result() == 1
        assert torch_threads_for(64) == 64  # outside a worker: run.torch_threads as given
        stop, killed = threading.Event(), {}
        killer = threading.Thread(target=_kill_a_worker_mid_stage, args=(client, stop, killed), daemon=True)
        killer.start()
        try:
            result = _run(smoke_dataset, root, _dask(cluster.scheduler_address))
        finally:
            stop.set()
            killer.join(timeout=30)
        workers_after = set(client.run(os.getpid).values())

    assert killed, "no splat/render/detect task was seen running on a worker"
    assert {s: e["status"] for s, e in result["scenes"].items()} == {"0000": "completed", "0001": "completed"}, result
    assert killed["pid"] not in workers_after  # the nanny replaced the killed process

    # every stage ran in a worker process, never in this one; torch stages with torch_threads_for(1) threads
    docs = [json.loads(p.read_text()) for p in root.glob("scenes/*/*/*/manifest.json")]
    per_view = [d for d in docs if d["stage"] in (DETECT_VIEW, DETECT_NET)]  # written by the detect task, in its worker
    docs = [d for d in docs if d["stage"] not in (DETECT_VIEW, DETECT_NET)]
    assert len(docs) == 2 * len(artifact_names(all_branches())) and per_view
    assert all(d["computed_by"]["pid"] != os.getpid() for d in per_view)
    for d in docs:
        by = d["computed_by"]
        assert by["pid"] != os.getpid() and by["pid"] in workers_before | workers_after, (d["stage"], by)
        assert by["dask_worker"].startswith("tcp://127.0.0.1:")
        if d["stage"] in TORCH_STAGES:
            assert by["torch_threads"] == 1, by
    assert len({d["computed_by"]["pid"] for d in docs}) >= 2  # both workers took work

    # Prefect: one task run per stage and scene (the rerun on another worker reuses the killed one's
    # task run id), each ending Completed; the killed attempt's Pending/Running show in its history
    # only if its events left the process before the kill.
    states = _last_flow_run_task_states()
    names = [name for name, _ in states]
    assert sorted(names) == sorted(["dataset", "reduce-" + result["run_key"],
                                    *(f"{st}-{s}" for s in ("0000", "0001") for st in artifact_names(all_branches()))]), names
    assert all(s[-1] == "COMPLETED" for _, s in states), states

    # the same artifacts a threads run uses: a threads run on this root recomputes nothing
    before = manifests(root)
    again = _run(smoke_dataset, root, {"run": {"task_runner": "threads"}})
    assert manifests(root) == before
    assert ({s: e["artifacts"] for s, e in again["scenes"].items()}
            == {s: e["artifacts"] for s, e in result["scenes"].items()})


def _one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text, text
    return text


@pytest.mark.timeout(240)  # the bound: a hang (the old behaviour) fails here
def test_a_scheduler_without_workers_fails_in_bounded_time(prefect_api, smoke_dataset, tmp_path):
    from flows.nvs_grasp import nvs_grasp
    from flows.runners import ClusterError

    with _cluster(0) as cluster:
        addr = cluster.scheduler_address
        with pytest.raises(ClusterError) as err:  # before Prefect starts (run_pipeline's check)
            _run(smoke_dataset, tmp_path / "a", _dask(addr, dask_worker_timeout_s=2))
        line = _one_line(err.value)
        assert f"run.dask_address {addr}: no Dask worker joined the scheduler within 2 s" in line, line
        assert "run.dask_worker_timeout_s" in line and f"dask worker {addr}" in line, line
        # the same check inside the flow (a deployment's run has no run_pipeline around it)
        state = nvs_grasp(dataset=str(smoke_dataset), num_scenes=1, profile="smoke",
                          config=_dask(addr, dask_worker_timeout_s=2), artifacts=str(tmp_path / "b"),
                          return_state=True)
        assert state.is_failed() and f"run.dask_address {addr}: no Dask worker" in state.message, state


@pytest.mark.timeout(240)
def test_a_cluster_that_loses_every_worker_fails_in_bounded_time(prefect_api, smoke_dataset, tmp_path):
    from flows.runners import ClusterError

    with _cluster(1) as cluster, distributed.Client(cluster, set_as_default=False) as client:
        addr = cluster.scheduler_address

        def retire_when_busy():
            for _ in range(600):
                if any(client.processing().values()):
                    cluster.scale(0)
                    return
                time.sleep(0.05)

        threading.Thread(target=retire_when_busy, daemon=True).start()
        with pytest.raises(ClusterError) as err:  # without the liveness check: waits until the timeout marker
            _run(smoke_dataset, tmp_path / "a", _dask(addr, dask_worker_timeout_s=3))
    line = _one_line(err.value)
    assert f"run.dask_address {addr}: the Dask cluster has had no workers for 3 s" in line, line


@pytest.mark.timeout(240)
def test_a_task_whose_worker_dies_each_time_fails_its_scene_alone(prefect_api, tmp_path):
    """Dask gives up on a task after its workers died ``allowed-failures`` + 1 times and its future
    raises ``KilledWorker`` from ``result(raise_on_failure=False)`` (it is not a Prefect state): the
    flow's scheduler records it as that scene's failure instead of crashing the whole run."""
    import dask
    from prefect import task

    from flows.runners import DaskRunner
    from flows.scheduler import Scheduler, StageGraph
    from nvsgrasp.config import build_config

    die = task(lambda: os.kill(os.getpid(), signal.SIGKILL), name="die")  # a lambda travels by value
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}), _cluster(1) as cluster, \
            DaskRunner(cluster.scheduler_address, worker_timeout_s=30) as runner:
        stages = StageGraph(runner, str(tmp_path), {}, [])
        sched = Scheduler(stages, 1, stages.check())
        sched.add("0000", "0000", build_config("smoke"))
        sched.inflight["0000"] = 1
        runner.submit(die, parameters={}).add_done_callback(lambda f: sched.events.put(("0000", "splat", f)))
        assert sched.next_event() == "0000"
    assert sched.failed["0000"].startswith("splat: KilledWorker: Attempted to run task"), sched.failed
