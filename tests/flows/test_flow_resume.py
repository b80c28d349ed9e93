"""The nvs-grasp flow in-process on a smoke dataset: outputs, resume (a)-(d) of docs/flow.md (Tests),
isolation of a bad scene.

Every test runs the real stages (smoke profile: the pretrained detector, 160x90 images, 20 splat
iterations) against a Prefect test server; the module runs the uninterrupted base run once and
each test works on a copy of its artifact root.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from flow_helpers import manifests

from nvsgrasp.config import build_config
from nvsgrasp.postprocess import BRANCHES as POST_BRANCHES
from storage import ArtifactStore, codecs
from tasks.graph import artifact_names

# A flow run end to end on a real Prefect server: in `make test`, not in `make check`.
pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parents[2]
BRANCHES = tuple(POST_BRANCHES)  # every declared branch: raw, nms, nms30, cluster
STAGES = tuple(artifact_names(BRANCHES))  # load, real, splat, views, render, detect, post-<b>..., eval-<b>...
TABLES = ("counts", "contributions", "reconstruction", "reconstruction_per_scene")


def _run(dataset, root, **kw):
    from flows.nvs_grasp import run_pipeline

    return run_pipeline(dataset=str(dataset), num_scenes=kw.pop("num_scenes", 2), profile="smoke",
                        artifacts=str(root), **kw)


def _report(result) -> dict:
    rdir = Path(result["report_dir"])
    out = {t: pd.read_parquet(rdir / f"{t}.parquet") for t in TABLES}
    out["report.md"] = (rdir / "report.md").read_text()
    return out


def _same_report(a: dict, b: dict) -> None:
    for t in TABLES:
        pd.testing.assert_frame_equal(a[t], b[t])
    assert a["report.md"] == b["report.md"]


@pytest.fixture(scope="module")
def base(prefect_api, smoke_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("base") / "artifacts"
    result = _run(smoke_dataset, root)
    return {"root": root, "result": result, "manifests": manifests(root), "report": _report(result)}


def _copy(base, tmp_path) -> Path:
    dst = tmp_path / "artifacts"
    shutil.copytree(base["root"], dst)
    return dst


def test_base_run_outputs(base, smoke_dataset):
    result, root = base["result"], base["root"]
    doc = json.loads(Path(result["run_json"]).read_text())
    assert set(doc) == {"run_key", "created", "dataset", "profile", "config", "scenes", "readings", "report"}
    assert doc["readings"] == []  # the smoke profile runs the base reading only (run.readings false)
    assert doc["dataset"] == str(smoke_dataset) and doc["profile"] == "smoke"
    assert doc["config"]["detect"]["detector"] == "contact_graspnet"
    assert sorted(doc["scenes"]) == ["0000", "0001"]
    store = ArtifactStore(root)
    for sid, entry in doc["scenes"].items():
        assert entry["status"] == "completed" and entry["error"] is None
        assert sorted(entry["artifacts"]) == sorted(STAGES)
        for stage, art in entry["artifacts"].items():
            assert store.check(stage, sid, art["key"]).state == "valid"
            assert art["path"] == str(root / "scenes" / sid / stage / art["key"])
        refs = {st: store.ref(st, sid, a["key"]) for st, a in entry["artifacts"].items()}
        views = codecs.read_views(store, refs["views"])
        smoke = build_config("smoke")
        vc, ds = smoke.views, smoke.dataset
        assert (views["kind"] == "real").sum() == vc.num_real and (views["kind"] == "novel").sum() == vc.num_novel
        r = codecs.read_render(store, refs["render"])
        n_views = vc.num_real + vc.num_novel
        assert r["rgb"].shape == (n_views, ds.synthetic_height, ds.synthetic_width, 3) and r["rgb"].dtype == np.uint8
        np.testing.assert_array_equal(r["view_ids"], views["view_id"].to_numpy())
        grasps = codecs.read_grasps(store, refs["detect"])
        # dataset-nearest novel views have dataset images: detected on renders (novel) and on the images (oracle)
        assert set(grasps.view_kind) == {"real", "novel", "oracle"}
        assert set(grasps.view_id[grasps.view_kind == "oracle"]) <= set(views.loc[views["kind"] == "novel", "view_id"])
        assert set(grasps.view_id) <= set(views["view_id"])  # provenance: every grasp names its view
        for b in BRANCHES:
            post = codecs.read_grasps(store, refs[f"post-{b}"])
            table, summary = codecs.read_eval(store, refs[f"eval-{b}"])
            assert len(table) == len(post)
            assert list(summary["set"][:3]) == ["real", "nvs", "real+nvs"]
    rep = base["report"]
    assert set(rep["counts"]["branch"]) == set(BRANCHES)
    # The smoke profile exercises every stage on real grasps: FC grasps and covered objects in every
    # scene, branch and set (it once found none at all, and every histogram was one bar at 0).
    for r in rep["counts"].itertuples():
        assert r.n_fc > 0 and r.n_covered > 0, (r.scene, r.branch, r.set)
    assert len(rep["contributions"]) == 2 * len(BRANCHES)
    assert {"all", "real", "novel"} <= set(rep["reconstruction"]["kind"])
    rdir = Path(result["report_dir"])
    for fig in ("fig3_fc_gain.png", "fig4_covered_gain.png"):  # one figure each, a panel per branch
        assert (rdir / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert fig in rep["report.md"]
    for sid in ("0000", "0001"):
        assert (rdir / "scenes" / sid / "render_vs_dataset.png").read_bytes()[:4] == b"\x89PNG"
        assert (rdir / "scenes" / sid / "grasps_nms.png").read_bytes()[:4] == b"\x89PNG"


def test_a_rerun_recomputes_nothing(base, tmp_path):
    root = _copy(base, tmp_path)
    before = manifests(root)
    result = _run(base["result"]["dataset"], root)
    assert manifests(root) == before  # same artifacts, same created times: nothing recomputed
    _same_report(_report(result), base["report"])
    # `nvsgrasp report` rebuilds the same report from run.json alone
    from flows.nvs_grasp import rebuild_report

    (Path(result["report_dir"]) / "report.md").unlink()
    assert rebuild_report(str(root)) == result["report"]
    _same_report(_report(result), base["report"])


def test_b_killed_run_resumes(base, prefect_api, smoke_dataset, tmp_path):
    """SIGKILL once a splat artifact exists, rerun: finished artifacts reused, same report."""
    root = tmp_path / "artifacts"
    code = ("import sys; from flows.nvs_grasp import run_pipeline; "
            f"run_pipeline(dataset={str(smoke_dataset)!r}, num_scenes=2, profile='smoke', artifacts={str(root)!r})")
    env = {**os.environ, "PREFECT_API_URL": prefect_api, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 180
        # a finished splat artifact (the store's listing skips a writer's .tmp-<key>-... folder)
        while not any(True for _ in ArtifactStore(root).iter_artifacts(stage="splat")):
            assert proc.poll() is None, "the flow process ended before any splat artifact appeared"
            assert time.monotonic() < deadline, "no splat artifact within 180 s"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    before = manifests(root)
    assert any(stage == "splat" for _, stage, _ in before)
    assert not list(root.glob("runs/*/run.json"))  # the killed run never got to write run.json
    result = _run(smoke_dataset, root)
    after = manifests(root)
    for k, created in before.items():
        assert after[k] == created, f"{k} was recomputed"
    assert set(after) == set(base["manifests"])  # same keys as the uninterrupted run
    assert all(e["status"] == "completed" for e in result["scenes"].values())
    _same_report(_report(result), base["report"])


def test_c_truncated_payload_is_recomputed(base, tmp_path):
    root = _copy(base, tmp_path)
    before = manifests(root)
    key = base["result"]["scenes"]["0001"]["artifacts"]["detect"]["key"]
    payload = root / "scenes" / "0001" / "detect" / key / "grasps.parquet"
    payload.write_bytes(payload.read_bytes()[:100])
    result = _run(base["result"]["dataset"], root)
    after = manifests(root)
    assert after[("0001", "detect", key)] != before[("0001", "detect", key)]  # recomputed, same key
    changed = {k for k in before if after[k] != before[k]}
    assert changed == {("0001", "detect", key)}  # downstream keys did not change, so they were reused
    assert ArtifactStore(root).check("detect", "0001", key).state == "valid"
    _same_report(_report(result), base["report"])


def test_d_detector_change_reuses_splat_and_render(base, tmp_path):
    root = _copy(base, tmp_path)
    before = manifests(root)
    result = _run(base["result"]["dataset"], root, num_scenes=1, config={"detect": {"max_grasps_per_view": 50}})
    after = manifests(root)
    assert list(result["scenes"]) == ["0000"]  # one scene shows it (the stages' keys are per scene)
    for sid, entry in result["scenes"].items():
        old = base["result"]["scenes"][sid]["artifacts"]
        for stage in ("load", "real", "splat", "views", "render"):
            assert entry["artifacts"][stage]["key"] == old[stage]["key"]
            k = (sid, stage, old[stage]["key"])
            assert after[k] == before[k]
        for stage in STAGES[STAGES.index("detect"):]:
            assert entry["artifacts"][stage]["key"] != old[stage]["key"]
            assert (sid, stage, entry["artifacts"][stage]["key"]) not in before


def test_corrupt_input_fails_only_its_scene(base, smoke_dataset, tmp_path):
    from flows.nvs_grasp import nvs_grasp

    data = tmp_path / "dataset"
    shutil.copytree(smoke_dataset, data)
    bad = data / "scenes" / "scene_0001" / "realsense" / "rgb" / "0128.png"
    bad.write_bytes(b"this is not a png")
    root = _copy(base, tmp_path)
    state = nvs_grasp(dataset=str(data), num_scenes=2, profile="smoke", artifacts=str(root), return_state=True)
    assert state.is_completed() and state.name == "Partially failed"
    assert "0001" in state.message and "1 of 2" in state.message
    result = state.result()
    assert result["scenes"]["0000"]["status"] == "completed"
    s1 = result["scenes"]["0001"]
    assert s1["status"] == "failed" and str(bad) in s1["error"] and "cannot read PNG" in s1["error"]
    assert "splat" not in s1["artifacts"] and "load" in s1["artifacts"]
    md = Path(result["report"]).read_text()
    assert "Failed scenes" in md and "`0001`" in md
    assert json.loads(Path(result["run_json"]).read_text())["scenes"]["0001"]["status"] == "failed"


def test_bad_parameters_fail_the_flow_with_their_names(prefect_api, tmp_path):
    from nvsgrasp.config import ConfigError

    with pytest.raises(ConfigError, match=r"detect\.bogus: unknown field"):
        _run("synthetic", tmp_path / "a", config={"detect": {"bogus": 1}})
    with pytest.raises(FileNotFoundError, match=r"dataset '/no/such/dir': no such folder"):
        _run("/no/such/dir", tmp_path / "a")
    assert not (tmp_path / "a" / "scenes").exists()


def test_cli_inspects_the_artifacts(base, tmp_path):
    """`nvsgrasp artifacts ls|show|path|gc` and `nvsgrasp report` on a finished run's artifact root."""
    import subprocess
    import sys

    root = _copy(base, tmp_path)

    def cli(*args):
        r = subprocess.run([sys.executable, "-m", "flows.cli", *args, "--artifacts", str(root)],
                           capture_output=True, text=True, check=False)
        assert r.returncode == 0, r.stderr
        return r.stdout

    listing = cli("artifacts", "ls", "--scene", "0000")
    lines = [ln.split() for ln in listing.splitlines() if ln.strip()]
    assert {ln[1] for ln in lines} >= set(STAGES) and all(ln[0] == "0000" for ln in lines)
    shown = json.loads(cli("artifacts", "show", "--stage", "detect", "--scene", "0000"))
    assert shown["stage"] == "detect" and ("0000", "detect", shown["key"]) in base["manifests"]
    path = Path(cli("artifacts", "path", "--stage", "detect", "--scene", "0000").strip())
    assert (path / "grasps.parquet").is_file() and (path / "manifest.json").is_file()
    assert cli("artifacts", "gc", "--dry-run").strip() == ""  # everything belongs to the only run
    report = Path(cli("report").strip())
    assert report.name == "report.md" and report.is_file()
    r = subprocess.run([sys.executable, "-m", "flows.cli", "artifacts", "show", "--artifacts", str(root)],
                       capture_output=True, text=True, check=False)
    assert r.returncode == 2 and "--stage and --scene required" in r.stderr
    r = subprocess.run([sys.executable, "-m", "flows.cli", "artifacts", "show", "--stage", "detect", "--scene", "0099",
                        "--artifacts", str(root)], capture_output=True, text=True, check=False)
    assert r.returncode == 2 and r.stderr.startswith("nvsgrasp: error:") and len(r.stderr.strip().splitlines()) == 1
