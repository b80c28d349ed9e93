"""Panda → GraspNet conversion (hand-made grasp) and the width/centre re-estimation rule."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from nvsgrasp.detect._parity import random_rotations
from nvsgrasp.detect.contact_graspnet import GRIPPER_DEPTH_M, panda_to_graspnet, reestimate_width_centre
from nvsgrasp.geometry import is_rotation
from nvsgrasp.grasps import GraspSet


def _panda_top_grasp():
    """A 4 cm box face at x = -0.02; contact (-0.02, 0, 0.05), closing +x, approach straight down."""
    c = np.array([-0.02, 0.0, 0.05])
    b = np.array([1.0, 0.0, 0.0])
    a = np.array([0.0, 0.0, -1.0])
    w = 0.04
    R = np.stack([b, np.cross(a, b), a], axis=1)
    t = c - GRIPPER_DEPTH_M * a + (w / 2) * b  # docs/detect.md: contact at (-w/2, 0, 0.1034)
    return R, t, w, c, c + w * b


def test_hand_made_grasp_closes_on_the_same_points():
    R, t, w, c1, c2 = _panda_top_grasp()
    R_gn, t_gn = panda_to_graspnet(R[None], t[None], np.array([w]), graspnet_depth_m=0.02)
    gs = GraspSet.create(rotation=R_gn, translation=t_gn, width=w, depth=0.02)
    assert is_rotation(R_gn[0])
    np.testing.assert_allclose(gs.approach[0], [0, 0, -1], atol=1e-12)  # GraspNet x = Panda z
    np.testing.assert_allclose(gs.closing[0], [1, 0, 0], atol=1e-12)  # GraspNet y = Panda x
    np.testing.assert_allclose(t_gn[0], [0.0, 0.0, 0.07], atol=1e-12)  # 0.02 behind the closing line
    # The GraspNet jaws close along y through translation + depth·x, from -w/2 to +w/2.
    tips = gs.tip_centers[0]
    jaws = {tuple(np.round(tips + s * (w / 2) * gs.closing[0], 12)) for s in (-1, 1)}
    assert jaws == {tuple(np.round(c1, 12)), tuple(np.round(c2, 12))}


def test_conversion_commutes_with_rigid_motion():
    R, t, w, c1, c2 = _panda_top_grasp()
    rng = np.random.default_rng(5)
    Q = random_rotations(1, rng)[0]
    s = rng.normal(size=3)
    R_gn, t_gn = panda_to_graspnet((Q @ R)[None], (Q @ t + s)[None], np.array([w]))
    gs = GraspSet.create(rotation=R_gn, translation=t_gn, width=w, depth=0.02)
    tips = gs.tip_centers[0]
    got = sorted(map(tuple, np.round([tips - w / 2 * gs.closing[0], tips + w / 2 * gs.closing[0]], 9)))
    want = sorted(map(tuple, np.round([Q @ c1 + s, Q @ c2 + s], 9)))
    np.testing.assert_allclose(got, want, atol=1e-9)


def _box_cloud(extents, centre, n=6000, seed=0):
    m = trimesh.creation.box(extents=extents)
    m.apply_translation(centre)
    pts, _ = trimesh.sample.sample_surface(m, n, seed=seed)
    return pts


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_reestimation_measures_the_box_thickness_along_either_sign(sign):
    box = _box_cloud((0.04, 0.1, 0.1), (0, 0, 0.05))
    other = _box_cloud((0.03, 0.1, 0.1), (0.05, 0, 0.05), seed=1)  # 1.5 cm gap, beyond the box
    cloud = np.concatenate([box, other])
    # Contact: the box surface point nearest (-0.02, 0, 0.05).
    c = box[np.argmin(np.linalg.norm(box - [-0.02, 0, 0.05], axis=1))]
    width, centre, ok = reestimate_width_centre(
        c[None], np.array([[0, 0, -1.0]]), np.array([[sign, 0, 0]]), cloud, margin_m=0.01
    )
    assert ok[0]
    assert width[0] == pytest.approx(0.04 + 0.02, abs=0.004)
    assert centre[0, 0] == pytest.approx(0.0, abs=0.003)
    assert centre[0, 1:] == pytest.approx(c[1:], abs=1e-9)


def test_reestimation_flags_objects_wider_than_the_gripper():
    wide = _box_cloud((0.12, 0.1, 0.1), (0, 0, 0.05))
    # Contact at the top edge of a 12 cm box, top-down: the top face fills the jaws' sweep.
    c = wide[np.argmin(np.linalg.norm(wide - [-0.06, 0, 0.1], axis=1))]
    width, _, ok = reestimate_width_centre(c[None], np.array([[0, 0, -1.0]]), np.array([[1.0, 0, 0]]), wide,
                                           max_width_m=0.1)
    assert not ok[0] and width[0] > 0.1
