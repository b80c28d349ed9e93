"""The analytic antipodal detector on hand-made clouds."""

from __future__ import annotations

import numpy as np
import trimesh

from nvsgrasp.config import DetectConfig
from nvsgrasp.detect import get_detector
from nvsgrasp.geometry import is_rotation


def _box_surface(extents, centre, n=8000, seed=0):
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    pts, _ = trimesh.sample.sample_surface(m, n, seed=seed)
    return pts.astype(np.float32)


def test_grasps_close_across_the_box_between_opposite_faces():
    pts = _box_surface((0.04, 0.06, 0.10), (0.0, 0.0, 0.05))
    cfg = DetectConfig(detector="antipodal")
    gs = get_detector("antipodal").detect(pts, None, cfg)
    gs.validate()
    assert len(gs) >= 20
    assert np.all(is_rotation(gs.rotation))
    assert np.all((gs.width >= 0) & (gs.width <= 0.1))
    # Every closing axis is a face normal of the box (antipodal faces), the opening spans a box
    # dimension that fits the gripper (4 or 6 cm) plus the margins, and the centre is inside the box.
    ax = np.abs(gs.closing)
    assert np.all(ax.max(1) > np.cos(np.deg2rad(cfg.antipodal.cone_deg)))
    span = gs.width - 2 * cfg.width_margin_m
    dim = np.array([0.04, 0.06, 0.10])[ax.argmax(1)]
    assert np.all(np.abs(span - dim) < 0.006)
    tips = gs.tip_centers
    assert np.all(np.abs(tips) <= np.array([0.02, 0.03, 0.10]) + [0.003, 0.003, 0.053])


def test_deterministic_and_seeded():
    pts = _box_surface((0.05, 0.05, 0.08), (0.1, -0.05, 0.04), seed=2)
    det = get_detector("antipodal")
    a = det.detect(pts, None, DetectConfig(detector="antipodal", seed=3))
    b = det.detect(pts, None, DetectConfig(detector="antipodal", seed=3))
    assert len(a) > 0
    np.testing.assert_array_equal(a.to_graspnet_array(), b.to_graspnet_array())


def test_flat_patch_has_no_antipodal_grasps():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(-0.1, 0.1, (3000, 2)), np.zeros(3000)].astype(np.float32)
    assert len(get_detector("antipodal").detect(plane, None, DetectConfig(detector="antipodal"))) == 0


def test_no_grasp_spans_two_neighbouring_objects():
    # Two 3 cm boxes 1.5 cm apart: their outer faces (7.5 cm apart) have antipodal-looking normals,
    # but a grasp around both is not a grasp of either. Every grasp must stay on one box.
    a = _box_surface((0.03, 0.06, 0.06), (-0.0225, 0, 0.03))
    b = _box_surface((0.03, 0.06, 0.06), (0.0225, 0, 0.03), seed=1)
    cfg = DetectConfig(detector="antipodal")
    gs = get_detector("antipodal").detect(np.concatenate([a, b]), None, cfg)
    assert len(gs) > 10
    c = gs.tip_centers
    half = 0.5 * (gs.width - 2 * cfg.width_margin_m)[:, None] * gs.closing
    ends = np.concatenate([c - half, c + half])
    side = np.sign(ends[:, 0]).reshape(2, -1)
    assert np.all(side[0] == side[1]), "a grasp closes across the gap between the two boxes"
