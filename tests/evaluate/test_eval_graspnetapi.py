"""evaluate.mode = graspnetapi: known answers on real trimesh meshes, and the strict mode beside it."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from eval_helpers import box, cylinder, frame, grasps
from scipy.spatial.transform import Rotation

from nvsgrasp.config import ConfigError, EvaluateConfig, build_config
from nvsgrasp.evaluate import TABLE_COLUMNS, MeshIndex, evaluate_grasps
from nvsgrasp.evaluate import graspnetapi as gapi
from nvsgrasp.grasps import concat

API = EvaluateConfig(mode="graspnetapi")
STRICT = EvaluateConfig()
DOWN = (0, 0, -1)
TOP = frame(DOWN, (0, 1, 0))  # approach -z, closing y, height axis x


def tall_box(object_id=1):
    return box(object_id=object_id, extents=(0.04, 0.04, 0.08), center=(0, 0, 0.04))  # top at z = 0.08


def row(g, objects, cfg=API):
    return evaluate_grasps(g, objects, cfg).table.iloc[0]


def n_inner(g, objects, cfg=API):
    index = MeshIndex(objects)
    scene = gapi.scene_points(index.meshes, cfg)
    owner = gapi.assign_nearest(g.translation, scene)
    return gapi.point_collision(g.rotation, g.translation, np.clip(g.width, 0, cfg.max_width_m), g.depth, owner,
                                scene, cfg).n_inner


# --------------------------------------------------------------------------- building blocks


def test_table_points_follow_create_table_points():
    pts = gapi.table_points(0.5, 0.05, 0.008)
    assert pts.shape == (125 * 125 * 6, 3)  # int(1.0 / 0.008) = 125, int(0.05 / 0.008) = 6
    np.testing.assert_allclose(pts.min(axis=0), [-0.5, -0.5, -0.05])
    np.testing.assert_allclose(pts.max(axis=0), [0.5, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.unique(pts[:, 2]), np.linspace(-0.05, 0.0, 6), atol=1e-12)


def test_model_points_are_voxel_sampled_surface_points():
    obj = tall_box()
    pts = gapi.model_points(obj, 0.008, seed=0)
    # On the surface of the 4 x 4 x 8 cm box (centroids of 8 mm voxels lie within a voxel of it) ...
    assert np.all(np.abs(pts[:, :2]) <= 0.02 + 1e-9) and np.all((pts[:, 2] >= -1e-9) & (pts[:, 2] <= 0.08 + 1e-9))
    # ... about one per 8 mm voxel of the 0.0160 m² surface, far fewer than the samples drawn.
    assert 150 < len(pts) < 600
    np.testing.assert_array_equal(pts, gapi.model_points(obj, 0.008, seed=0))  # deterministic


# --------------------------------------------------------------------------- (a) a clean grasp


def test_box_across_two_faces_is_fc_at_the_smallest_mu_not_colliding_not_empty():
    g = grasps(TOP, [0, 0, 0.10], width=0.08, depth=0.04)  # closing line at z = 0.06, jaws at |y| = 0.04
    r = row(g, [tall_box()])
    assert r.fc and r.min_mu == 0.2 and r.fc_collision_free
    assert not r.collision and not r.collision_table and not r.collision_object
    assert r.contacts_found and r.contacts_same_object and r.owner_object_id == 1
    assert (r.contact1_y, r.contact2_y) == pytest.approx((-0.02, 0.02), abs=1e-6)
    assert r.contact1_z == pytest.approx(0.06, abs=1e-6)  # Dex-Net centre = translation + depth * approach
    assert (r.normal1_y, r.normal2_y) == pytest.approx((-1.0, 1.0), abs=1e-6)
    assert n_inner(g, [tall_box()])[0] >= 10
    assert not gapi.empty_grasps(g, [tall_box()], API)[0]
    assert list(evaluate_grasps(g, [tall_box()], API).table.columns) == TABLE_COLUMNS


@pytest.mark.parametrize(("chord_deg", "api_mu", "strict_fc"), [(30.0, 0.6, True), (48.0, 1.2, False),
                                                                 (52.0, None, False)])
def test_score_is_smallest_mu_of_graspnetapi_list_or_minus_one(chord_deg, api_mu, strict_fc):
    cyl = cylinder(object_id=2, radius=0.03, height=0.1, center=(0, 0, 0.05))
    off = 0.03 * math.sin(math.radians(chord_deg))  # normals chord_deg off the contact line
    g = grasps(TOP, [off, 0, 0.11], width=0.08, depth=0.04)  # closing line at z = 0.07
    assert n_inner(g, [cyl])[0] >= 10
    r = row(g, [cyl])
    assert r.contacts_found and r.angle1_deg == pytest.approx(chord_deg, abs=1.0) and not r.collision
    if api_mu is None:  # tan 52° = 1.28 > 1.2: graspnetAPI's score -1
        assert not r.fc and np.isnan(r.min_mu)
    else:
        assert r.fc and r.min_mu == pytest.approx(api_mu)
    assert row(g, [cyl], STRICT).fc == strict_fc  # the paper's list stops at 1.0


# --------------------------------------------------------------------------- (b) the owner


def test_grasp_is_evaluated_on_the_object_nearest_its_translation():
    target = tall_box(object_id=1)  # the jaws' closing line crosses this box ...
    near = box(object_id=2, extents=(0.01, 0.01, 0.01), center=(0.02, 0, 0.10))  # ... this one is nearest t
    g = grasps(TOP, [0, 0, 0.10], width=0.08, depth=0.04)
    index = MeshIndex([target, near])
    assert gapi.assign_nearest(g.translation, gapi.scene_points(index.meshes, API))[0] == 1  # position of `near`
    r = row(g, [target, near])
    assert r.owner_object_id == 2
    assert not r.contacts_found and r.contact1_object_id == -1  # the jaws close on `near` only and miss it
    assert not r.fc and np.isnan(r.min_mu) and not r.collision  # `near` lies outside the |x| < 1 cm slab
    s = row(g, [target, near], STRICT)  # strict: the jaws meet `target` first, both contacts on it
    assert s.fc and s.min_mu == 0.2 and s.owner_object_id == 1 and s.contact1_object_id == 1


def test_owner_contacts_ignore_a_neighbour_in_the_way():
    a = box(object_id=3, extents=(0.04, 0.02, 0.04), center=(0, -0.015, 0.02))
    b = box(object_id=4, extents=(0.04, 0.02, 0.04), center=(0, 0.015, 0.02))
    index = MeshIndex([a, b])
    c = np.array([[0.0, -0.015, 0.02]])  # a's centre; jaws start at y = -0.06 and y = 0.03
    jc = gapi.owner_contacts(c, np.array([[0.0, 1.0, 0.0]]), np.array([0.09]), np.array([0]), index)
    # Owner a: jaw 1 meets a's -y face, jaw 2 passes through b and meets a's +y face at y = -0.005.
    assert jc.found.all() and list(jc.object_id[0]) == [3, 3]
    assert (jc.point[0, 0, 1], jc.point[0, 1, 1]) == pytest.approx((-0.025, -0.005), abs=1e-6)


# --------------------------------------------------------------------------- (c) empty grasps


def test_fingers_around_air_next_to_an_object_are_empty():
    g = grasps(TOP, [0.06, 0, 0.10], width=0.08, depth=0.04)  # 6 cm beside the box: nothing in between
    obj = tall_box()
    assert n_inner(g, [obj])[0] < 10 and gapi.empty_grasps(g, [obj], API)[0]
    r = row(g, [obj])
    assert not r.fc and np.isnan(r.min_mu) and not r.collision and not r.fc_collision_free
    assert r.owner_object_id == 1
    assert r.empty_grasp  # the table says why: empty, not colliding
    assert pd.isna(row(g, [obj], STRICT).empty_grasp)  # strict mode has no empty test


def test_thin_rod_between_the_fingers_is_empty_despite_antipodal_contacts():
    rod = box(object_id=5, extents=(0.1, 0.004, 0.004), center=(0, 0, 0.1))  # 4 mm thick, along x
    g = grasps(TOP, [0, 0, 0.13], width=0.03, depth=0.03)  # closing line through the rod's axis
    assert n_inner(g, [rod])[0] < 10  # a few 8 mm voxels of the rod in the |x| < 1 cm slab
    r = row(g, [rod])
    assert r.contacts_found and r.angle1_deg == pytest.approx(0, abs=1e-3)  # antipodal ...
    assert not r.fc and np.isnan(r.min_mu) and not r.collision and r.empty_grasp  # ... but empty: score -1
    assert gapi.empty_grasps(g, [rod], API)[0]
    assert row(g, [rod], STRICT).fc  # strict has no empty test
    # With the threshold lowered below the inner count, the same grasp scores 0.2.
    assert row(g, [rod], EvaluateConfig(mode="graspnetapi", empty_threshold_points=1)).min_mu == 0.2


# --------------------------------------------------------------------------- (d) collisions


def test_palm_in_the_object_collides_and_is_not_fc():
    g = grasps(TOP, [0, 0, 0.055], width=0.08, depth=0.04)  # palm z in (0.075, 0.085) holds the top face
    r = row(g, [tall_box()])
    assert r.collision and r.collision_object and not r.collision_table
    assert r.contacts_found and r.angle1_deg == pytest.approx(0, abs=1e-3)  # contacts are antipodal ...
    assert not r.fc and np.isnan(r.min_mu) and not r.fc_collision_free  # ... but the score is -1
    s = row(g, [tall_box()], STRICT)
    assert s.fc and s.collision and not s.fc_collision_free  # strict counts FC regardless of collision


def test_finger_in_the_table_collides_and_is_not_fc():
    low = box(object_id=6, extents=(0.04, 0.04, 0.02), center=(0, 0, 0.01))
    side = frame((1, 0, 0), (0, 0, 1))  # approach +x, closing z: the lower finger at z in (-0.025, -0.015)
    g = grasps(side, [-0.04, 0, 0.01], width=0.05, depth=0.04)
    r = row(g, [low])
    assert r.collision and r.collision_table and not r.collision_object
    assert r.contacts_found and not r.fc and np.isnan(r.min_mu)
    assert (r.contact1_z, r.contact2_z) == pytest.approx((0.0, 0.02), abs=1e-6)  # bottom and top faces
    s = row(g, [low], STRICT)
    assert s.fc and s.collision_table


def test_finger_inside_the_object_collides():
    g = grasps(TOP, [0, 0, 0.10], width=0.03, depth=0.04)  # fingers at |y| in (0.015, 0.025) cut the faces
    r = row(g, [tall_box()])
    assert r.collision and r.collision_object and not r.fc


# --------------------------------------------------------------------------- normals, dedupe, config


def test_sdf_normal_offset_rounds_an_edge_contact():
    diamond = box(object_id=7, extents=(0.04, 0.04, 0.04), center=(0, 0, 0.02),
                  R=Rotation.from_euler("z", 45, degrees=True).as_matrix())  # vertical edges at y = ±0.0283
    g = grasps(TOP, [0.0002, 0, 0.06], width=0.09, depth=0.04)  # closing line 0.2 mm beside the edges
    face = row(g, [diamond])
    assert face.contacts_found and face.angle1_deg == pytest.approx(45, abs=0.1)  # the face normal
    rounded = row(g, [diamond], EvaluateConfig(mode="graspnetapi", sdf_normal_offset_m=0.002))
    assert rounded.angle1_deg < 11.0 and rounded.fc and rounded.min_mu == 0.2  # the edge's distance gradient


def test_repeated_grasps_across_sets_get_identical_rows_and_summary():
    ok = grasps(TOP, [0, 0, 0.10], width=0.08, depth=0.04, set_name="real")
    air = grasps(TOP, [0.06, 0, 0.10], width=0.08, depth=0.04, set_name="nvs")
    both = concat([g.with_extra(set=np.full(1, "real+nvs", object)) for g in (ok, air)])
    res = evaluate_grasps(concat([ok, air, both]), [tall_box()], API)
    tab = res.table
    assert list(tab.fc) == [True, False, True, False]
    num = tab.drop(columns="set").astype(float).to_numpy()
    np.testing.assert_array_equal(num[:2], num[2:])
    s = res.summary.set_index("set")
    assert s.loc["real", "n_fc"] == 1 and s.loc["nvs", "n_fc"] == 0 and s.loc["real+nvs", "coverage"] == 1.0
    assert s.loc["real+nvs", "n_fc_collision_free"] == 1


def test_strict_is_the_default_and_ignores_graspnetapi_settings():
    g = grasps(TOP, [0, 0, 0.055], width=0.08, depth=0.04)  # the palm-collision grasp
    objs = [tall_box()]
    base = evaluate_grasps(g, objs, EvaluateConfig()).table
    other = evaluate_grasps(g, objs, EvaluateConfig(mode="strict", empty_threshold_points=1000,
                                                     graspnetapi_friction_coefficients=(5.0,))).table
    assert EvaluateConfig().mode == "strict"
    assert base.equals(other)


def test_mode_is_validated_by_build_config():
    with pytest.raises(ConfigError, match=r"evaluate\.mode"):
        build_config(sets=["evaluate.mode=bogus"])
    assert build_config(sets=["evaluate.mode=graspnetapi"]).evaluate.mode == "graspnetapi"
    with pytest.raises(ConfigError, match=r"evaluate\.graspnetapi_friction_coefficients: .*must be > 0"):
        build_config(sets=["evaluate.graspnetapi_friction_coefficients=[0, 1.2]"])
    c = build_config(sets=["evaluate.graspnetapi_friction_coefficients=[1.2, 0.2]"])
    assert c.evaluate.graspnetapi_friction_coefficients == (0.2, 1.2)


def test_the_paper_reading_is_graspnetapi_rules_with_the_paper_mu_list():
    """A grasp force-closed only at μ = 1.2 passes graspnetAPI's own list and fails the paper's (μ ≤ 1.0)."""
    from nvsgrasp.readings import PAPER_FRICTION_COEFFICIENTS

    paper = EvaluateConfig(mode="graspnetapi", graspnetapi_friction_coefficients=PAPER_FRICTION_COEFFICIENTS)
    cyl = cylinder(object_id=2, radius=0.03, height=0.1, center=(0, 0, 0.05))
    for chord_deg, api_fc, paper_fc in ((48.0, True, False), (30.0, True, True)):
        off = 0.03 * math.sin(math.radians(chord_deg))
        g = grasps(TOP, [off, 0, 0.11], width=0.08, depth=0.04)
        assert row(g, [cyl]).fc == api_fc
        r = row(g, [cyl], paper)
        assert r.fc == paper_fc and (r.min_mu == pytest.approx(0.6) if paper_fc else np.isnan(r.min_mu))
