"""Parity with the documented behaviour of the checkpoint on the package's bundled samples.

Metric (nvsgrasp.detect._parity): a predicted grasp (score > 0.5) is close to the ground truth if
the symmetric mean distance of 5 open-gripper points to the nearest ground-truth grasp is < 2 cm.
A random-rotation baseline (same hand positions) must fail that threshold.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nvsgrasp.config import DetectConfig
from nvsgrasp.detect._parity import match_fraction, random_rotations, table_height
from nvsgrasp.detect.contact_graspnet import ContactGraspNetDetector, assemble_panda_poses

MATCH_THRESHOLD = 0.6


@pytest.mark.parametrize("name", ["002330", "004086", "005274"])
def test_bundled_sample_parity(cgn, samples, name):
    _, fast = cgn
    s = samples[name]
    pts = s["points"][0]
    raw = fast(torch.from_numpy(pts), rng=np.random.default_rng(0))
    keep = (torch.sigmoid(raw.score_logit) > 0.5).numpy()
    P = assemble_panda_poses(raw.contact.numpy()[keep], raw.z1.numpy()[keep], raw.z2.numpy()[keep],
                             raw.width_raw.numpy()[keep])
    G = s["grasp_poses"][0]
    R_gt, t_gt = G[:, :3, :3], G[:, :3, 3] - s["mean"]
    n = int(keep.sum())
    on_table = int((P["contact"][:, 2] < table_height(pts) + 0.01).sum())
    match = match_fraction(P["R"], P["t"], R_gt, t_gt)
    baseline = match_fraction(random_rotations(n, np.random.default_rng(1)), P["t"], R_gt, t_gt)
    print(f"{name}: {n} grasps > 0.5, {on_table} on the table, match {match:.2f}, random rotations {baseline:.2f}")
    assert 100 <= n <= 200
    assert on_table <= 0.05 * n
    assert match >= MATCH_THRESHOLD
    assert baseline < 0.1 < MATCH_THRESHOLD


def test_detector_on_a_sample_in_its_scene_frame(cgn, samples):
    # The whole detector (conversion, re-estimation, table filter) on a sample lifted so that its
    # table is the plane z = 0 of a scene frame.
    s = samples["004086"]
    pts = s["points"][0]
    pts = pts - np.array([0, 0, table_height(pts)], np.float32)
    cfg = DetectConfig(device="cpu")
    gs = ContactGraspNetDetector().detect(pts, None, cfg)
    gs.validate()
    assert 80 <= len(gs) <= 200
    assert np.all(gs.width >= 2 * cfg.width_margin_m - 1e-12) and np.all(gs.width <= cfg.max_width_m)
    assert np.all(np.diff(gs.score) <= 0)
    # Closing lines sit on the objects: within the jaws' reach of an observed point above the table.
    from scipy.spatial import cKDTree

    above = pts[pts[:, 2] > cfg.workspace_min_height_m]
    d, _ = cKDTree(above).query(gs.tip_centers)
    assert np.median(d) < 0.01
    assert np.all(gs.tip_centers[:, 2] > 0)
