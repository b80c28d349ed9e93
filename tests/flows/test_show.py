"""The report's pictures and ``nvsgrasp show`` on a real smoke run (one scene, in-process flow).

The module runs the nvs-grasp flow once (smoke profile, scene 0 of the session's smoke dataset)
against the session's Prefect test server, then checks what a person looks at: the per-branch
grasp pictures, the report's opening answer, the Prefect markdown artifact, and the .glb scene.
"""

import base64
import io
import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import trimesh
from PIL import Image

from nvsgrasp import report as rp
from nvsgrasp.config import build_config
from nvsgrasp.gripper import CATEGORY_COLORS, grasp_colors
from nvsgrasp.postprocess import BRANCHES as POST_BRANCHES
from storage import ArtifactStore, codecs

# A flow run end to end on a real Prefect server: in `make test`, not in `make check`.
pytestmark = pytest.mark.e2e

BRANCHES = tuple(POST_BRANCHES)  # every declared branch: raw, nms, nms30, cluster
PICTURE_LINK = re.compile(r"\]\(([^()\s]+\.png)\)")


@pytest.fixture(scope="module")
def run(prefect_api, smoke_dataset, tmp_path_factory):
    from flows.nvs_grasp import run_pipeline

    root = tmp_path_factory.mktemp("show") / "artifacts"
    result = run_pipeline(dataset=str(smoke_dataset), num_scenes=1, profile="smoke", artifacts=str(root),
                          config={"run": {"readings": True}})  # and the scene under the other readings
    doc = json.loads(Path(result["run_json"]).read_text())
    return {"root": root, "result": result, "doc": doc, "report": Path(result["report_dir"])}


def _refs(run, scene="0000"):
    store = ArtifactStore(run["root"])
    arts = run["doc"]["scenes"][scene]["artifacts"]
    return store, {st: store.ref(st, scene, a["key"]) for st, a in arts.items()}


def test_grasp_picture_per_branch_for_every_finished_scene(run):
    finished = [s for s, e in run["doc"]["scenes"].items() if e["status"] == "completed"]
    assert finished == ["0000"]
    md = (run["report"] / "report.md").read_text()
    for sid in finished:
        for b in BRANCHES:
            name = f"scenes/{sid}/grasps_{b}.png"
            img = np.asarray(Image.open(run["report"] / name).convert("RGB"))
            assert img.shape[0] > 200 and img.shape[1] > 2 * img.shape[0]  # three panels side by side
            assert len(np.unique(img.reshape(-1, 3), axis=0)) > 500  # an image behind, not a blank canvas
            for cat in ("fc_free", "fc_colliding", "not_fc"):  # the legend, in its exact colours
                assert (img == CATEGORY_COLORS[cat][:3]).all(axis=2).sum() > 20, (b, cat)
            assert f"]({name})" in md


def test_the_report_has_a_3d_scene_for_every_finished_scene(run):
    from tasks.reduce import VISUAL_GLB_POINTS

    md = (run["report"] / "report.md").read_text()
    for sid, entry in run["doc"]["scenes"].items():
        if entry["status"] != "completed":
            continue
        name = f"scenes/{sid}/scene_nms.glb"
        assert f"]({name})" in md
        scene = trimesh.load(run["report"] / name)
        store, refs = _refs(run, sid)
        _, objects = codecs.read_scene(store, refs["load"])
        grasps = codecs.read_grasps(store, refs["post-nms"])
        n_all = int((np.asarray(grasps.extra["set"]).astype(str) == "real+nvs").sum())
        assert len([n for n in scene.geometry if n.startswith("object_")]) == len(objects)
        assert len([n for n in scene.geometry if n.startswith("grasp_")]) == n_all > 0
        assert 100 < len(scene.geometry["cloud"].vertices) <= VISUAL_GLB_POINTS
    ui = rp.inline_pictures(md, {})
    assert ".glb)" not in ui and "`scenes/0000/scene_nms.glb` (in the run's report folder)" in ui


def test_report_opens_with_the_answer_from_the_counts(run):
    md = (run["report"] / "report.md").read_text()
    counts = pd.read_parquet(run["report"] / "counts.parquet")
    first, head = [line for line in md.splitlines() if line.strip()][1:3]
    assert first.startswith("**Over 1 scene, the paper's conclusion") and md.index(first) < md.index("|")
    assert "is inconclusive** under the base reading (nms branch)" in first  # 1 scene cannot reach 5 %
    assert head.startswith("| branch | FC grasps added / scene [95 %] | objects added / scene [95 %] |")
    lines = md.splitlines()
    start = lines.index(head) + 2
    table = lines[start:start + next(i for i, line in enumerate(lines[start:]) if not line.startswith("|"))]
    rows = {line.split("|")[1].strip(): line for line in table}
    assert set(rows) == set(BRANCHES)
    wide = counts.pivot_table(index=["scene", "branch"], columns="set", values=["n_fc", "n_covered"])
    for b in BRANCHES:
        w = wide.xs(b, level="branch")
        fc_gain = float((w[("n_fc", "real+nvs")] - w[("n_fc", "real")]).mean())
        cov_gain = float((w[("n_covered", "real+nvs")] - w[("n_covered", "real")]).mean())
        grew = int((w[("n_covered", "real+nvs")] > w[("n_covered", "real")]).sum())
        assert f"| {fc_gain:+.1f} [{fc_gain:+.1f}, {fc_gain:+.1f}] | {cov_gain:+.2f} " in rows[b], rows[b]
        assert f"| {grew} of 1 scene |" in rows[b]
        if b == "nms":
            assert f"real+nvs has {fc_gain:+.1f} force-closure grasps per scene more than real" in first


def test_markdown_artifact_embeds_every_picture(run):
    md = (run["report"] / "report.md").read_text()
    linked = set(PICTURE_LINK.findall(md))
    assert {f"scenes/0000/grasps_{b}.png" for b in BRANCHES} | {"scenes/0000/render_vs_dataset.png"} <= linked
    pictures = {n: (run["report"] / n).read_bytes() for n in linked}
    ui = rp.inline_pictures(md, pictures)
    assert not PICTURE_LINK.findall(ui)  # every picture link became a data URI
    uris = re.findall(r"\(data:image/png;base64,([A-Za-z0-9+/=]+)\)", ui)
    assert len(uris) == sum(md.count(f"]({n})") for n in linked)
    assert all(Image.open(io.BytesIO(base64.b64decode(u))).width <= 800 for u in uris)
    # and that is what the flow published in the Prefect UI
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as client:
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["nvs-grasp-report"])))
    mine = [a for a in arts if a.description == f"report.md of run {run['doc']['run_key']}"]
    assert mine and mine[-1].data == ui
    assert mine[-1].flow_run_id is not None and mine[-1].task_run_id is None  # the flow run's, not the reduce's
    # first in the flow run's Artifacts tab: the UI asks without a sort, so it gets the API's default,
    # descending id (this client sends an explicit null instead, which leaves them unordered: ask for it)
    from prefect.client.schemas.filters import ArtifactFilterFlowRunId
    from prefect.client.schemas.sorting import ArtifactSort

    with get_client(sync_client=True) as client:
        listed = client.read_artifacts(artifact_filter=ArtifactFilter(
            flow_run_id=ArtifactFilterFlowRunId(any_=[mine[-1].flow_run_id])), sort=ArtifactSort.ID_DESC)
    assert listed[0].key == "nvs-grasp-report" and len(listed) == 3, [a.key for a in listed]
    assert {a.key for a in listed} == {"nvs-grasp-report", "nvs-grasp-scenes", "nvs-grasp-progress"}


def test_show_writes_a_glb_of_the_scene(run, tmp_path, capsys):
    from flows.cli import main

    store, refs = _refs(run)
    _, objects = codecs.read_scene(store, refs["load"])
    grasps = codecs.read_grasps(store, refs["post-raw"])
    table, _ = codecs.read_eval(store, refs["eval-raw"])
    keep = np.asarray(grasps.extra["set"]).astype(str) == "real"
    assert keep.any()
    out = tmp_path / "deep" / "scene.glb"
    rc = main(["show", "--scene", "0", "--branch", "raw", "--set", "real", "--artifacts", str(run["root"]),
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert f"{int(keep.sum())} grippers (raw, real)" in capsys.readouterr().out
    scene = trimesh.load(out)
    names = sorted(scene.geometry)
    assert len([n for n in names if n.startswith("object_")]) == len(objects)
    assert {f"object_{i}" for i in objects["object_id"]} <= set(names)
    assert isinstance(scene.geometry["cloud"], trimesh.PointCloud) and len(scene.geometry["cloud"].vertices) > 100
    grippers = [n for n in names if n.startswith("grasp_")]
    assert len(grippers) == int(keep.sum())
    want = grasp_colors(table["fc"].to_numpy(bool)[keep], table["collision"].to_numpy(object)[keep])
    for i, c in enumerate(want):
        assert (scene.geometry[f"grasp_{i}"].visual.vertex_colors == c).all(), i
    # the object meshes sit at their poses (node transforms)
    poses = codecs.column_to_poses(objects["pose"])
    node_T = {scene.graph[n][1]: scene.graph[n][0] for n in scene.graph.nodes_geometry}
    for oid, T in zip(objects["object_id"], poses):
        np.testing.assert_allclose(node_T[f"object_{oid}"], T, atol=1e-6)


def test_show_default_is_nms_real_plus_nvs(run, tmp_path, capsys):
    from flows.cli import main

    store, refs = _refs(run)
    grasps = codecs.read_grasps(store, refs["post-nms"])
    n = int((np.asarray(grasps.extra["set"]).astype(str) == "real+nvs").sum())
    out = tmp_path / "s.glb"
    assert main(["show", "--scene", "0000", "--artifacts", str(run["root"]), "--out", str(out)]) == 0
    assert len([g for g in trimesh.load(out).geometry if g.startswith("grasp_")]) == n


@pytest.mark.parametrize(("extra", "message"), [
    (["--scene", "9"], "--scene 9: not in run"),
    (["--scene", "0", "--branch", "best"], "--branch best: not in run"),
    (["--scene", "0", "--set", "novel"], "--set novel: expected one of real, nvs, real+nvs"),
    (["--scene", "0", "--run", "0123456789abcdef"], "--run 0123456789abcdef:"),
    (["--scene", "0", "--out-of-place"], None),
])
def test_show_errors_name_the_parameter(run, tmp_path, capsys, extra, message):
    from flows.cli import main

    argv = ["show", "--artifacts", str(run["root"]), "--out", str(tmp_path / "x.glb"), *extra]
    if message is None:  # an unknown option: argparse's own usage error
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        return
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"nvsgrasp: error: {message}") and "\n" not in err
    assert not (tmp_path / "x.glb").exists()


def test_show_out_that_cannot_be_written(run, tmp_path, capsys):
    from flows.cli import main

    folder = tmp_path / "taken.glb"
    folder.mkdir()
    assert main(["show", "--scene", "0", "--artifacts", str(run["root"]), "--out", str(folder)]) == 2
    assert capsys.readouterr().err.startswith(f"nvsgrasp: error: --out {folder}: cannot write")


def test_the_report_reads_no_dataset_image(run, tmp_path):
    """The render stage reads every dataset image once and stores those the report shows: with the
    scene's rgb/ and depth/ folders gone, a rebuilt report has the same pictures and 3-D scene."""
    import shutil

    from flows.nvs_grasp import rebuild_report
    from nvsgrasp.data.graspnet import DatasetError

    store, refs = _refs(run)
    sc = codecs.read_loaded_scene(store, refs["load"])
    r = codecs.read_render(store, refs["render"])
    check, real = rp.shown_views(codecs.read_views(store, refs["views"]))
    views = build_config("smoke").views  # check views: the first CHECK_VIEWS novel views with a dataset image
    assert len(check) == min(rp.CHECK_VIEWS, views.num_novel) and len(real) == views.num_real
    assert sorted(r["gt_view_ids"].tolist()) == sorted(set(check + real))
    for k, v in enumerate(r["gt_view_ids"]):  # the stored images are the dataset's, exactly
        np.testing.assert_array_equal(r["gt_rgb"][k], sc.rgb(int(v)))
        np.testing.assert_array_equal(r["gt_depth"][k], sc.depth(int(v)))

    root = tmp_path / "artifacts"
    shutil.copytree(run["root"], root)
    pictures = ["render_vs_dataset.png", *(f"grasps_{b}.png" for b in BRANCHES), "scene_nms.glb"]
    before = {n: (run["report"] / "scenes" / "0000" / n).read_bytes() for n in pictures}
    cam = sc.root / "scenes" / "scene_0000" / sc.camera
    hidden = [(cam / d, tmp_path / f"hidden_{d}") for d in ("rgb", "depth")]
    for src, dst in hidden:
        src.rename(dst)
    try:
        with pytest.raises(DatasetError):  # the dataset's images are really gone
            sc.rgb(real[0])
        report = Path(rebuild_report(str(root))).parent
    finally:
        for src, dst in hidden:
            dst.rename(src)
    for n in pictures:
        assert (report / "scenes" / "0000" / n).read_bytes() == before[n], n


def test_readings_share_the_cache_and_fill_the_sensitivity_table(run):
    from nvsgrasp.readings import SENSITIVITY_COLUMNS, verdict_counts

    doc = run["doc"]
    base = doc["scenes"]["0000"]["artifacts"]
    got = {(r["fc_mode"], r["widths"], r["real_source"]): r["scenes"]["0000"]["artifacts"] for r in doc["readings"]}
    assert set(got) == {(m, w, "render") for m in ("strict", "graspnetapi", "paper") for w in ("reestimated", "network")
                        } - {("strict", "reestimated", "render")} | {("strict", "reestimated", "dataset")}

    def keys(arts, prefix):
        return {st: a["key"] for st, a in arts.items() if st.startswith(prefix)}

    for (mode, widths, source), arts in got.items():
        same = [st for st in arts if arts[st]["key"] == base[st]["key"]]
        assert {"load", "views", "splat", "render"} <= set(same)  # fitted and rendered once for all readings
        detects_again = widths != "reestimated" or source != "render"
        assert (keys(arts, "detect") != keys(base, "detect")) == detects_again
        assert (keys(arts, "post-") != keys(base, "post-")) == detects_again
        assert not set(keys(arts, "eval-").items()) & set(keys(base, "eval-").items())
    # the graspnetapi and paper readings' FC counts are those modes', computed on the same grasps
    store = ArtifactStore(run["root"])

    def summary(arts):
        return codecs.read_eval(store, store.ref("eval-nms", "0000", arts["eval-nms"]["key"]))[1]

    s_api, s_paper, s_str = (summary(a) for a in (got[("graspnetapi", "reestimated", "render")],
                                                  got[("paper", "reestimated", "render")], base))
    assert (s_api["n_grasps"] == s_str["n_grasps"]).all() and not s_api["n_fc"].equals(s_str["n_fc"])
    assert (s_paper["n_fc"] <= s_api["n_fc"]).all()  # the paper's μ list stops at 1.0, graspnetAPI's at 1.2
    # G_real from the camera: the real views detected again on the dataset's images, every novel view's
    # detection shared with the base reading
    cam = got[("strict", "reestimated", "dataset")]
    m_cam = store.manifest(store.ref("detect", "0000", cam["detect"]["key"]))
    m_base = store.manifest(store.ref("detect", "0000", base["detect"]["key"]))
    kinds = [store.manifest(store.ref("detect-view", "0000", k))["config"]["kind"] for k in m_base["summary"]["view_keys"]]
    pairs = list(zip(kinds, m_base["summary"]["view_keys"], m_cam["summary"]["view_keys"]))
    assert all((a == b) == (kind != "real") for kind, a, b in pairs) and "real" in kinds
    assert m_cam["summary"]["views_reused"] == sum(kind != "real" for kind in kinds)
    # one network pass per distinct image: the base reading's (every view and oracle image), the dataset
    # images of the real views, none for the network-widths readings, which differ only after it
    m_net = store.manifest(store.ref("detect", "0000", got[("strict", "network", "render")]["detect"]["key"]))
    assert m_base["summary"]["network_passes"] == len(kinds) and m_cam["summary"]["network_passes"] == kinds.count("real")
    assert m_net["summary"]["network_passes"] == 0 and m_net["summary"]["views_detected"] > 0
    assert set(m_net["summary"]["pass_keys"]) <= set(m_base["summary"]["pass_keys"])
    passes = list(store.iter_artifacts(stage="detect-net"))
    assert len(passes) == len(kinds) + kinds.count("real")
    views = [store.manifest(store.ref("detect-view", "0000", k)) for _, _, k in store.iter_artifacts(stage="detect-view")]
    assert len(views) > len(passes) and {v["summary"]["network_pass"] for v in views} == {k for _, _, k in passes}

    sens = pd.read_parquet(run["report"] / "sensitivity.parquet")
    assert list(sens.columns) == SENSITIVITY_COLUMNS
    assert len(sens) == 7 * len(BRANCHES) * 6  # reading x branch x (collisions, contribution)
    nms = sens[(sens.fc_mode == "strict") & (sens.widths == "reestimated") & (sens.real_source == "render")
               & (sens.branch == "nms") & ~sens.collisions & (sens.contribution == "difference")].iloc[0]
    contrib = pd.read_parquet(run["report"] / "contributions.parquet").set_index("branch")
    assert nms.fc_added_mean == contrib.loc["nms", "fc_gain"] and nms.n_scenes == 1
    assert set(sens.loc[sens.testable, "verdict"]) == {"inconclusive"}  # one scene cannot decide anything
    c = verdict_counts(sens)
    md = (run["report"] / "report.md").read_text()
    assert (f"Over all {c['testable']} testable readings (the section on the paper's open choices) the conclusion "
            f"holds under 0, does not hold under 0 and is inconclusive under {c['testable']};") in md
    assert (run["report"] / "upper_bound_camera.parquet").is_file() and "With G_real from the camera's images" in md
    yields = pd.read_parquet(run["report"] / "per_view_yield.parquet")
    assert set(yields["branch"]) == set(BRANCHES) and (yields["n_real_views"] == 3).all()
    # rebuilt from run.json alone, the table is the same
    import shutil

    from flows.nvs_grasp import rebuild_report
    root = run["root"].parent / "rebuilt"
    shutil.copytree(run["root"], root)
    again = Path(rebuild_report(str(root))).parent
    pd.testing.assert_frame_equal(pd.read_parquet(again / "sensitivity.parquet"), sens)
