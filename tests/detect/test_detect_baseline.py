"""graspnet-baseline: documented state-dict layout, decode on hand-made head outputs, and the
one-line error without a checkpoint. (Real weights were not available; see docs/detect.md.)"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nvsgrasp.config import DetectConfig, GraspNetBaselineConfig
from nvsgrasp.detect import get_detector
from nvsgrasp.detect.graspnet_baseline import (
    GraspNetBaseline,
    decode,
    expected_state_dict_shapes,
    grasp_views,
    load_checkpoint,
    viewpoint_to_matrix,
)
from nvsgrasp.geometry import is_rotation


def test_state_dict_has_exactly_the_documented_keys_and_shapes():
    sd = GraspNetBaseline().state_dict()
    want = expected_state_dict_shapes()
    assert set(sd) == set(want), (sorted(set(sd) - set(want))[:5], sorted(set(want) - set(sd))[:5])
    assert {k: tuple(v.shape) for k, v in sd.items()} == want
    # Spot checks against graspnet-baseline's layer sizes (docs/detect.md, graspnet_baseline) by name.
    assert want["view_estimator.backbone.sa1.mlp_module.layer0.conv.weight"] == (64, 3, 1, 1)
    assert want["view_estimator.backbone.sa2.mlp_module.layer0.conv.weight"] == (128, 131, 1, 1)
    assert want["view_estimator.backbone.fp2.mlp.layer1.bn.bn.running_var"] == (256,)
    assert want["view_estimator.vpmodule.conv3.weight"] == (302, 302, 1)
    assert want["grasp_generator.crop.mlps.layer2.conv.weight"] == (256, 128, 1, 1)
    assert want["grasp_generator.operation.conv3.weight"] == (36, 128, 1)
    assert want["grasp_generator.tolerance.conv3.weight"] == (12, 128, 1)


def test_viewpoint_matrix_convention():
    R = viewpoint_to_matrix(np.array([[0.0, 0, -1], [1.0, 0, 0]]), np.array([0.0, np.pi / 2]))
    assert np.all(is_rotation(R))
    np.testing.assert_allclose(R[0][:, 0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(R[0][:, 1], [0, 1, 0], atol=1e-12)  # y0 = [-x_y, x_x, 0] -> [0, 0, 0] -> [0, 1, 0]
    np.testing.assert_allclose(R[1][:, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R[1][:, 1], [0, 0, 1], atol=1e-12)  # y0 = [0, 1, 0] turned by 90° about x
    v = grasp_views(300)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)


def test_decode_picks_angle_then_depth_and_scales():
    S = 3
    score = np.zeros((12, S, 4))
    ang = np.zeros((12, S, 4))
    width = np.zeros((12, S, 4))
    tol = np.zeros((12, S, 4))
    # Seed 0: angle class 3 wins at every depth; its score is best at depth class 2.
    ang[3, 0, :] = 5.0
    score[3, 0, :] = [0.1, 0.2, 0.9, 0.3]
    score[5, 0, :] = 2.0  # a higher score in a class that is not the argmax angle: must be ignored
    width[3, 0, 2] = 0.05
    tol[3, 0, 2] = 0.025
    # Seed 1: width overflow clamps to 0.1; seed 2: objectness says "no object".
    ang[7, 1, :] = 1.0
    score[7, 1, 0] = 0.4
    width[7, 1, 0] = 1.0
    tol[7, 1, 0] = 0.05
    heads = {
        "seed_xyz": np.array([[0.1, 0.2, 0.5], [0.0, 0.0, 0.6], [0.3, 0.3, 0.3]]),
        "objectness": np.array([[0.0, 1.0], [0.0, 2.0], [3.0, 0.0]]),
        "view_xyz": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
        "score": score, "angle_logits": ang, "width": width, "tolerance": tol,
    }
    gs = decode(heads)
    assert len(gs) == 2
    np.testing.assert_allclose(gs.score, [0.9 * 0.025 / 0.05, 0.4 * 0.05 / 0.05])
    np.testing.assert_allclose(gs.depth, [0.03, 0.01])
    np.testing.assert_allclose(gs.width, [1.2 * 0.05, 0.1])
    np.testing.assert_allclose(gs.translation, heads["seed_xyz"][:2])
    np.testing.assert_allclose(gs.approach, [[0, 0, -1], [-1, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(gs.rotation[0], viewpoint_to_matrix(np.array([[0, 0, -1.0]]), np.array([3 * np.pi / 12]))[0])
    assert np.all(gs.height == 0.02) and np.all(gs.object_id == -1)
    gs.validate()


def test_missing_checkpoint_is_a_one_line_error(tmp_path):
    det = get_detector("graspnet_baseline")
    pts = np.random.default_rng(0).random((3000, 3)).astype(np.float32)
    with pytest.raises(FileNotFoundError, match="no checkpoint configured; set detect.graspnet_baseline.checkpoint") as e1:
        det.detect(pts, None, DetectConfig(detector="graspnet_baseline"))
    missing = tmp_path / "checkpoint-rs.tar"
    with pytest.raises(FileNotFoundError, match=f"checkpoint file {missing} not found") as e2:
        det.detect(pts, None, DetectConfig(detector="graspnet_baseline", graspnet_baseline=GraspNetBaselineConfig(checkpoint=str(missing))))
    assert "\n" not in str(e1.value) + str(e2.value)


def test_checkpoint_roundtrip_and_forward_give_valid_grasps(tmp_path):
    # A randomly initialised network saved in the baseline's checkpoint layout loads by key name and
    # runs end to end (its grasps mean nothing, but they must be well-formed).
    torch.manual_seed(0)
    net = GraspNetBaseline()
    path = tmp_path / "checkpoint.tar"
    torch.save({"epoch": 1, "model_state_dict": net.state_dict()}, path)
    model = load_checkpoint(path)
    for k, v in net.state_dict().items():
        assert torch.equal(model.state_dict()[k], v)
    rng = np.random.default_rng(0)
    cloud = np.c_[rng.uniform(-0.1, 0.1, (2500, 2)), rng.uniform(0.4, 0.5, 2500)].astype(np.float32)
    gs = decode(model.forward_heads(torch.from_numpy(cloud)))
    gs.validate()
    assert np.all(is_rotation(gs.rotation))
    bad = tmp_path / "other.tar"
    torch.save({"model_state_dict": {"x": torch.zeros(1)}}, bad)
    with pytest.raises(ValueError, match="does not match the architecture"):
        load_checkpoint(bad)
