"""Flow-side policies that need no Prefect server: retries, runner choice, dataset naming, UI helpers."""

import sys

import pytest

from nvsgrasp.config import build_config
from tasks.common import STAGE_TASK_OPTIONS, is_transient
from tasks.dataset import synthetic_dataset_name
from tasks.reduce import data_uri, inline_figures


def test_only_transient_failures_are_retried():
    from nvsgrasp.data.graspnet import DatasetError

    assert is_transient(TimeoutError("read timed out"))
    assert is_transient(ConnectionError("reset by peer"))
    assert is_transient(RuntimeError("CUDA out of memory. Tried to allocate 2 GiB"))
    assert not is_transient(DatasetError("/x/rgb/0128.png: cannot read PNG"))
    assert not is_transient(ValueError("shape mismatch"))
    assert not is_transient(RuntimeError("out of memory"))  # a CPU allocation failure is not transient


def test_stage_tasks_do_not_use_prefect_caching():
    from prefect.cache_policies import NO_CACHE

    from tasks import stages
    from tasks.reduce import reduce_task

    assert STAGE_TASK_OPTIONS["cache_policy"] is NO_CACHE and STAGE_TASK_OPTIONS["persist_result"] is False
    for t in (stages.load_task, stages.views_task, stages.splat_task, stages.render_task, stages.detect_task,
              stages.post_task, stages.eval_task, reduce_task):
        assert t.cache_policy is NO_CACHE and t.persist_result is False, t.name


def test_runner_choice(monkeypatch):
    from prefect.task_runners import ThreadPoolTaskRunner

    from flows.runners import make_task_runner

    r = make_task_runner(build_config("smoke", {"run": {"max_scenes_in_flight": 3}}).run)
    assert isinstance(r, ThreadPoolTaskRunner) and r._max_workers == 3
    monkeypatch.setitem(sys.modules, "prefect_dask", None)  # as when the optional extra is not installed
    cfg = build_config("smoke", {"run": {"task_runner": "dask", "dask_address": "tcp://127.0.0.1:8786"}})
    with pytest.raises(RuntimeError, match=r"needs prefect-dask.*nvsgrasp\[dask\]"):
        make_task_runner(cfg.run)


def test_synthetic_dataset_name_ignores_scene_count():
    a = build_config("smoke").dataset
    b = build_config("smoke", {"dataset": {"synthetic_scenes": 7}}).dataset
    c = build_config("smoke", {"dataset": {"synthetic_width": 128}}).dataset
    assert synthetic_dataset_name(a) == synthetic_dataset_name(b) != synthetic_dataset_name(c)
    assert synthetic_dataset_name(a).startswith("synthetic-")


def test_a_noisy_dataset_is_named_by_its_noise_model(monkeypatch):
    """Another depth-noise model gives another folder, so an old noisy dataset is never reused as the
    new one; exact datasets do not depend on the noise model (their names stay what they were)."""
    from nvsgrasp.data.depth_noise import DepthNoiseModel

    exact = build_config("demo").dataset
    noisy = build_config("laptop").dataset
    assert noisy.synthetic_depth_noise and not exact.synthetic_depth_noise
    before = synthetic_dataset_name(exact), synthetic_dataset_name(noisy)
    signature = DepthNoiseModel.signature
    monkeypatch.setattr(DepthNoiseModel, "signature", lambda self: {**signature(self), "version": -1})
    assert synthetic_dataset_name(exact) == before[0]
    assert synthetic_dataset_name(noisy) != before[1]


def test_inline_figures():
    png = b"\x89PNGdata"
    md = "![a](fig3_x.png) ![b](missing.png)"
    out = inline_figures(md, {"fig3_x.png": png})
    assert out.startswith("![a](data:image/png;base64,") and "![b](missing.png)" in out
    assert data_uri(png) == "data:image/png;base64,iVBOR2RhdGE="


def test_flow_parameters_are_typed():
    from typing import get_args

    from flows.nvs_grasp import nvs_grasp
    from nvsgrasp.config import PROFILES, ProfileName

    schema = nvs_grasp.parameters.model_dump()
    props = schema["properties"]
    assert list(props) == ["dataset", "scenes", "num_scenes", "profile", "config", "artifacts"]
    assert props["dataset"]["default"] == "synthetic" and props["artifacts"]["default"] == "./artifacts"
    assert props["profile"]["enum"] == list(PROFILES) and props["profile"]["default"] == "demo"
    assert list(get_args(ProfileName)) == list(PROFILES)
    # the run form's help names every profile its dropdown offers
    assert all(f"``{name}``" in props["profile"]["description"] for name in PROFILES), props["profile"]
    assert {"type": "integer"} == props["scenes"]["anyOf"][0]["items"]
    assert props["config"]["anyOf"][0]["type"] == "object" and props["num_scenes"]["default"] is None


def test_scene_selection_errors(smoke_dataset):
    from flows.inputs import select_scenes as _select_scenes

    assert _select_scenes(str(smoke_dataset), None, None) == [0, 1]
    assert _select_scenes(str(smoke_dataset), None, 1) == [0]
    assert _select_scenes(str(smoke_dataset), [1, 1], None) == [1]
    with pytest.raises(ValueError, match=r"scenes \[7\]: not in dataset .* \(has \[0, 1\]\)"):
        _select_scenes(str(smoke_dataset), [0, 7], None)
    with pytest.raises(ValueError, match="num_scenes must be >= 1"):
        _select_scenes(str(smoke_dataset), None, 0)


def test_a_file_path_entrypoint_gives_the_package_flow():
    """Prefect loads `flows/nvs_grasp.py:nvs_grasp` as a module named `nvs_grasp`; a flow from it would
    travel to Dask workers (in every task's context) under a name they cannot import."""
    from prefect.utilities.importtools import import_object

    import flows.nvs_grasp

    assert import_object("flows/nvs_grasp.py:nvs_grasp") is flows.nvs_grasp.nvs_grasp
    assert import_object("flows.nvs_grasp:nvs_grasp") is flows.nvs_grasp.nvs_grasp


def test_the_splat_and_render_keys_name_the_rasterizer_auto_resolves_to():
    """``auto`` on a CPU is the compiled rasterizer: its fits are keyed as such, apart from the torch one's."""
    from nvsgrasp.config import build_config
    from tasks.keys import rasterizer_key

    def key(backend):
        return rasterizer_key(build_config("smoke", sets=[f"splat.backend={backend}", "splat.device=cpu"]).splat)

    assert key("auto") == key("numba") == {"rasterizer": "numba"}
    assert key("torch") == {"rasterizer": "torch"}


def test_an_artifact_deletion_answered_503_is_tried_again_without_prefects_back_off(caplog):
    """Prefect's SQLite server answers 503 to a deletion when SQLite refused its write (measured:
    8 times in 6 one-scene smoke runs, and Prefect's client then slept about 2 s each time). A loopback HTTP
    server plays that answer (twice 503, then 204) to the client :func:`artifact_client` gives: the
    deletion is sent three times and Prefect's client never logs its back-off ("Another attempt
    will be made in ...")."""
    import http.server
    import logging
    import threading
    import uuid

    from prefect.settings import PREFECT_API_URL, temporary_settings

    from tasks.reduce import artifact_client

    answers, seen = [503, 503, 204], []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_DELETE(self):
            seen.append(self.path)
            code = answers.pop(0)
            body = b'{"exception_message":"Service Unavailable"}' if code == 503 else b""
            self.send_response(code)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):  # the client asks for a CSRF token first: answered as Prefect's server without CSRF
            body = b'{"detail":"CSRF protection is disabled."}'
            self.send_response(422)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    art = uuid.uuid4()
    try:
        with caplog.at_level(logging.DEBUG, logger="prefect.client"), \
                temporary_settings(updates={PREFECT_API_URL: f"http://127.0.0.1:{httpd.server_port}/api"}), \
                artifact_client() as client:
            client.delete_artifact(art)
    finally:
        httpd.shutdown()
    assert seen == [f"/api/artifacts/{art}"] * 3 and not answers
    assert not [r for r in caplog.records if "Another attempt will be made" in r.getMessage()]
