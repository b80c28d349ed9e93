"""Force closure: the two-contact test itself, and known answers through ray casting on meshes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from eval_helpers import box, cylinder, frame, grasps

from nvsgrasp.config import EvaluateConfig
from nvsgrasp.evaluate import evaluate_grasps, force_closure

PAPER_MU = EvaluateConfig().friction_coefficients
API_MU = (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)
DOWN = (0, 0, -1)  # approach from above


def test_force_closure_antipodal_pair_and_normal_orientation():
    p1, p2 = np.array([[0, -0.02, 0.0]]), np.array([[0, 0.02, 0.0]])
    out = np.array([[0, -1.0, 0]])
    for n1 in (out, -out):  # |n · v|: the normal's sign does not matter (Dex-Net's use_abs_value)
        r = force_closure(p1, n1, p2, -out * 3.0, PAPER_MU)
        assert r.fc[0] and r.min_mu[0] == 0.2
        np.testing.assert_allclose(r.angles, 0.0, atol=1e-7)


@pytest.mark.parametrize("theta_deg", [5.0, 15.0, 25.0, 33.0, 40.0, 44.0, 48.0, 52.0])
def test_force_closure_min_mu_is_first_list_value_at_least_tan(theta_deg):
    th = math.radians(theta_deg)
    p1, p2 = np.array([[0.0, 0, 0]]), np.array([[math.sin(th), math.cos(th), 0]]) * 0.05
    n = np.array([[0.0, 1, 0]])
    for mu_list in (PAPER_MU, API_MU):
        r = force_closure(p1, n, p2, n, mu_list)
        ok = [m for m in mu_list if m >= math.tan(th)]
        if ok:
            assert r.fc[0] and r.min_mu[0] == pytest.approx(min(ok))
            np.testing.assert_array_equal(r.fc_at[0], [m >= math.tan(th) for m in sorted(mu_list)])
        else:
            assert not r.fc[0] and np.isnan(r.min_mu[0])


def test_force_closure_invalid_pairs():
    p = np.array([[0.0, 0, 0]])
    n = np.array([[0.0, 1, 0]])
    r = force_closure(p, n, p, n, PAPER_MU)  # coincident contacts
    assert not r.fc[0] and not r.valid[0]
    r = force_closure(p, n, p + [[0, 0.04, 0]], n, PAPER_MU, valid=np.array([False]))
    assert not r.fc[0]
    r = force_closure(p, np.full((1, 3), np.nan), p + [[0, 0.04, 0]], n, PAPER_MU)
    assert not r.fc[0]
    with pytest.raises(ValueError, match="friction_coefficients"):
        force_closure(p, n, p, n, [0.0, 0.5])
    with pytest.raises(ValueError, match="valid: expected shape"):
        force_closure(p, n, p, n, [0.5], valid=np.ones(2, bool))


# --------------------------------------------------------------------------- through ray casting


def test_box_parallel_faces_fc_at_lowest_mu():
    obj = box(object_id=5)
    g = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.05], width=0.08, depth=0.02)  # closing line at z = 0.03
    row = evaluate_grasps(g, [obj], EvaluateConfig()).table.iloc[0]
    assert row.fc and row.min_mu == 0.2 and row.contacts_found and row.owner_object_id == 5
    assert (row.contact1_y, row.contact2_y) == pytest.approx((-0.02, 0.02), abs=1e-6)
    assert row.contact1_z == pytest.approx(0.03, abs=1e-6)
    assert (row.normal1_y, row.normal2_y) == pytest.approx((-1.0, 1.0), abs=1e-6)  # outward, against travel


@pytest.mark.parametrize("theta_deg", [5.0, 16.0, 27.0, 36.0, 47.0])
def test_tilted_jaw_axis_min_mu_is_first_list_value_at_least_tan(theta_deg):
    th = math.radians(theta_deg)
    obj = box(object_id=1, extents=(0.3, 0.04, 0.04))  # ±y faces 0.02 from the centre, wide in x
    closing = (math.sin(th), math.cos(th), 0.0)  # θ off the face normal (y), in the x-y plane
    g = grasps(frame(DOWN, closing), [0, 0, 0.05], width=0.09, depth=0.02)
    for mu_list in (PAPER_MU, API_MU):
        row = evaluate_grasps(g, [obj], EvaluateConfig(friction_coefficients=mu_list)).table.iloc[0]
        assert row.contacts_found and row.angle1_deg == pytest.approx(theta_deg, abs=1e-3)
        ok = [m for m in mu_list if m >= math.tan(th)]
        if ok:
            assert row.fc and row.min_mu == pytest.approx(min(ok))
        else:
            assert not row.fc and np.isnan(row.min_mu)


def test_grasp_that_misses_is_not_fc():
    obj = box()
    g = grasps(frame(DOWN, (0, 1, 0)), [0.2, 0.0, 0.05], width=0.08)  # 20 cm beside the box
    row = evaluate_grasps(g, [obj], EvaluateConfig()).table.iloc[0]
    assert not row.fc and not row.contacts_found and np.isnan(row.min_mu)
    assert row.contact1_object_id == -1 and np.isnan(row.contact1_x)
    assert row.owner_object_id == 0  # nearest object still owns it


def test_too_narrow_opening_finds_no_contact_from_outside():
    g = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.05], width=0.02)  # jaws start inside the 4 cm box
    row = evaluate_grasps(g, [box()], EvaluateConfig()).table.iloc[0]
    assert not row.contacts_found and not row.fc


def test_cylinder_across_diameter_fc_and_48_degree_chord_not():
    cyl = cylinder(object_id=2, radius=0.03)
    diam = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.08], width=0.08)  # closing line through the axis
    row = evaluate_grasps(diam, [cyl], EvaluateConfig()).table.iloc[0]
    assert row.fc and row.min_mu == 0.2
    off = 0.03 * math.sin(math.radians(48))  # chord whose normals are 48° off the contact line
    chord = grasps(frame(DOWN, (0, 1, 0)), [off, 0, 0.08], width=0.08)
    row = evaluate_grasps(chord, [cyl], EvaluateConfig()).table.iloc[0]
    assert row.contacts_found and row.angle1_deg == pytest.approx(48, abs=1.0)
    assert not row.fc  # tan 48° = 1.11 > 1.0, the paper's largest μ
    row = evaluate_grasps(chord, [cyl], EvaluateConfig(friction_coefficients=API_MU)).table.iloc[0]
    assert row.fc and row.min_mu == 1.2  # graspnetAPI's list has 1.2


def test_contacts_on_two_objects_are_not_fc():
    a = box(object_id=3, extents=(0.04, 0.02, 0.04), center=(0, -0.015, 0.02))
    b = box(object_id=4, extents=(0.04, 0.02, 0.04), center=(0, 0.015, 0.02))
    g = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.05], width=0.09)
    row = evaluate_grasps(g, [a, b], EvaluateConfig()).table.iloc[0]
    assert row.contacts_found and not row.contacts_same_object and not row.fc
    assert (row.contact1_object_id, row.contact2_object_id) == (3, 4)


def test_width_is_clipped_to_max_width():
    g = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.05], width=0.5)
    big = box(extents=(0.04, 0.15, 0.04))  # ±y faces 7.5 cm out: reachable only with a 15 cm opening
    assert not evaluate_grasps(g, [big], EvaluateConfig()).table.iloc[0].fc
    assert evaluate_grasps(g, [big], EvaluateConfig(max_width_m=0.2)).table.iloc[0].fc
