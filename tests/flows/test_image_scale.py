"""A whole smoke run at splat.image_scale = 0.5: fit, renders, scores, detections and report at half size."""

import json
from pathlib import Path

import numpy as np
import pytest

from nvsgrasp.data.graspnet import load_scene
from nvsgrasp.splat.scale import ScaledCamera
from storage import ArtifactStore, codecs


@pytest.mark.e2e  # a flow run end to end on a real Prefect server (not in `make check`)
def test_a_half_scale_run_renders_scores_and_detects_at_half_size(prefect_api, smoke_dataset, tmp_path):
    from flows.nvs_grasp import run_pipeline

    root = tmp_path / "artifacts"
    result = run_pipeline(dataset=str(smoke_dataset), scenes=[0], profile="smoke", artifacts=str(root),
                          config={"splat": {"image_scale": 0.5}})
    doc = json.loads(Path(result["run_json"]).read_text())
    assert doc["scenes"]["0000"]["status"] == "completed", doc["scenes"]["0000"]["error"]
    store = ArtifactStore(root)
    refs = {st: store.ref(st, "0000", a["key"]) for st, a in doc["scenes"]["0000"]["artifacts"].items()}

    sc = load_scene(smoke_dataset, 0)
    cam = ScaledCamera.of(0.5, sc.K, sc.width, sc.height)
    assert (cam.width, cam.height) == (sc.width // 2, sc.height // 2)
    assert store.manifest(refs["splat"])["summary"]["image_size"] == [cam.width, cam.height]

    r = codecs.read_render(store, refs["render"])
    assert r["rgb"].shape[1:3] == (cam.height, cam.width)
    np.testing.assert_allclose(r["K"], cam.K)
    # The stored dataset images are the reduced ones the renders were scored against.
    v = int(r["gt_view_ids"][0])
    np.testing.assert_array_equal(r["gt_rgb"][0], cam.rgb(sc.rgb(v)))
    np.testing.assert_array_equal(r["gt_depth"][0], cam.depth(sc.depth(v)))
    metrics = codecs.read_metrics(store, refs["render"])
    real = metrics[metrics["kind"] == "real"]
    assert (real["psnr"] > 20).all(), real[["view_id", "psnr"]]

    # Detections come from the half-size renders with their own K: grasps sit on the scene's objects.
    grasps = codecs.read_grasps(store, refs["detect"])
    assert len(grasps) > 0
    centres = grasps.translation
    assert (centres[:, 2] > -0.01).all() and (np.abs(centres[:, :2]) < 0.5).all()
    summary = store.manifest(refs["eval-nms"])["summary"]
    assert summary["real"]["n_fc"] > 0
    assert (Path(result["report_dir"]) / "scenes" / "0000" / "grasps_nms.png").exists()
