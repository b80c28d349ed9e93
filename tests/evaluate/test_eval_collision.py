"""Gripper collision: the box model against graspnetAPI's inequalities, known answers, fcl reference."""

from __future__ import annotations

import numpy as np
from eval_helpers import box, cylinder, frame, grasps
from scipy.spatial.transform import Rotation

from nvsgrasp.config import EvaluateConfig
from nvsgrasp.evaluate import MeshIndex, evaluate_grasps, gripper_boxes, gripper_collision, obb_overlaps_aabb

CFG = EvaluateConfig()
DOWN = (0, 0, -1)


def in_api_regions(p_local: np.ndarray, w: float, d: float) -> np.ndarray:
    """graspnetAPI (docs/evaluate.md §3): left ∪ right ∪ bottom, strict inequalities, gripper coordinates."""
    x, y, z = p_local.T
    slab = (-0.01 < z) & (z < 0.01)
    left = slab & (-0.02 < x) & (x < d) & (-(w / 2 + 0.01) < y) & (y < -w / 2)
    right = slab & (-0.02 < x) & (x < d) & (w / 2 < y) & (y < w / 2 + 0.01)
    bottom = slab & (-0.03 < x) & (x < -0.02) & (-(w / 2 + 0.01) < y) & (y < w / 2 + 0.01)
    return left | right | bottom


def test_boxes_cover_exactly_graspnetapi_regions():
    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=1).as_matrix()
    t = np.array([0.1, -0.2, 0.3])
    w, d = 0.06, 0.03
    centers, sizes = gripper_boxes(R[None], t[None], np.array([w]), np.array([d]), CFG)
    p_local = rng.uniform([-0.05, -0.06, -0.02], [0.05, 0.06, 0.02], (200000, 3))
    p_world = p_local @ R.T + t
    inside_boxes = np.zeros(len(p_local), bool)
    for b in range(3):
        q = (p_world - centers[0, b]) @ R  # box axes are the grasp axes
        inside_boxes |= np.all(np.abs(q) < sizes[0, b] / 2, axis=1)
    np.testing.assert_array_equal(inside_boxes, in_api_regions(p_local, w, d))
    assert inside_boxes.sum() > 1000


def collide(g, objects, cfg=CFG):
    return gripper_collision(g.rotation, g.translation, g.width, g.depth, MeshIndex(objects), cfg)


def test_free_grasp_around_a_box():
    g = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.05], width=0.08, depth=0.02)  # fingers reach z = 0.03
    r = collide(g, [box()])
    assert not r.collision[0]


def test_finger_penetrating_an_object_collides():
    g = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.05], width=0.03, depth=0.02)  # fingers at |y| 1.5-2.5 cm
    r = collide(g, [box()])
    assert r.collision[0] and r.with_object[0] and not r.with_table[0]


def test_palm_hitting_the_top_collides():
    g = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.015], width=0.08, depth=0.01)  # palm z in [0.035, 0.045]
    r = collide(g, [box()])
    assert r.collision[0] and r.with_object[0]


def test_fingers_buried_in_an_object_collide_by_the_inside_test():
    big = box(extents=(0.3, 0.3, 0.3), center=(0, 0, 0.15))
    g = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.15], width=0.04, depth=0.02)  # whole gripper inside
    assert collide(g, [big]).collision[0]
    # fcl alone sees triangle surfaces only: with the inside test off, a buried gripper meets none
    assert not collide(g, [big], EvaluateConfig(collision_inside_test=False)).collision[0]


def test_fingers_in_the_table_collide():
    thin = box(extents=(0.04, 0.04, 0.01), center=(0, 0, 0.005))
    low = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.012], width=0.08, depth=0.02)  # tips at z = -0.008
    r = collide(low, [thin])
    assert r.collision[0] and r.with_table[0] and not r.with_object[0]
    high = grasps(frame(DOWN, (0, 1, 0)), [0, 0, 0.025], width=0.08, depth=0.02)  # tips at z = 0.005
    assert not collide(high, [thin]).collision[0]
    off_table = grasps(frame(DOWN, (0, 1, 0)), [0.7, 0, 0.012], width=0.08, depth=0.02)  # beyond x = 0.5
    assert not collide(off_table, [thin]).with_table[0]


def brute_force_fcl(g, objects, cfg):
    """Reference: every box of every grasp against every object BVH and the table, no broad phase."""
    import fcl

    centers, sizes = gripper_boxes(g.rotation, g.translation, g.width, g.depth, cfg)
    targets = []
    for m in objects:
        v = m.world_vertices
        bvh = fcl.BVHModel()
        bvh.beginModel(len(v), len(m.faces))
        bvh.addSubModel(v, m.faces)
        bvh.endModel()
        targets.append(fcl.CollisionObject(bvh, fcl.Transform()))
    targets.append(fcl.CollisionObject(fcl.Box(1.0, 1.0, 0.05), fcl.Transform(np.eye(3), np.array([0, 0, -0.025]))))
    hit = np.zeros(len(g), bool)
    for i in range(len(g)):
        for b in range(3):
            o = fcl.CollisionObject(fcl.Box(*sizes[i, b]), fcl.Transform(g.rotation[i], centers[i, b]))
            for tgt in targets:
                hit[i] |= bool(fcl.collide(o, tgt, fcl.CollisionRequest(), fcl.CollisionResult()))
    return hit


def test_broad_phase_equals_brute_force_fcl():
    rng = np.random.default_rng(4)
    objects = [box(0, (0.05, 0.03, 0.08), (0.0, 0.0, 0.04)), cylinder(1, 0.025, 0.06, (0.08, 0.02, 0.03), 64),
               box(2, (0.1, 0.1, 0.02), (-0.08, 0.05, 0.01), Rotation.from_euler("z", 30, degrees=True).as_matrix())]
    n = 400
    t = rng.uniform([-0.15, -0.1, 0.0], [0.15, 0.15, 0.12], (n, 3))
    R = Rotation.random(n, random_state=5).as_matrix()
    g = grasps(R, t, width=rng.uniform(0.0, 0.1, n), depth=rng.uniform(0.005, 0.04, n))
    cfg = EvaluateConfig(collision_inside_test=False)
    got = collide(g, objects, cfg).collision
    want = brute_force_fcl(g, objects, cfg)
    np.testing.assert_array_equal(got, want)
    assert 0.1 < want.mean() < 0.9


def test_evaluate_reports_fc_and_collision_side_by_side():
    cube = box()
    # Side grasps (approach +x, height axis z): fingers span z ± 0.01 around the closing line.
    side = frame((1, 0, 0), (0, 1, 0))
    g = grasps(np.stack([side] * 2), [[-0.02, 0, 0.005], [-0.02, 0, 0.02]], width=0.08, depth=0.02)
    tab = evaluate_grasps(g, [cube], CFG).table
    assert list(tab.fc) == [True, True]
    assert list(tab.collision) == [True, False]
    assert list(tab.fc_collision_free) == [False, True]
    assert list(tab.collision_table) == [True, False]
    off = evaluate_grasps(g, [cube], EvaluateConfig(check_collision=False))
    assert off.table.collision.isna().all() and off.table.fc_collision_free.isna().all()
    assert off.summary.n_fc_collision_free.isna().all() and (off.summary.n_fc.iloc[0] == 2)


def test_separating_axis_table_test_equals_fcl():
    import fcl

    rng = np.random.default_rng(9)
    n = 3000
    R = Rotation.random(n, random_state=10).as_matrix()
    # Boxes of gripper size scattered around the slab's faces, edges and corners.
    centers = rng.uniform([-0.6, -0.6, -0.1], [0.6, 0.6, 0.05], (n, 1, 3))
    centers[: n // 3, 0, :2] = rng.choice([-0.5, 0.5], (n // 3, 2)) + rng.normal(scale=0.02, size=(n // 3, 2))
    half = rng.uniform(0.002, 0.04, (n, 1, 3))
    lo, hi = np.array([-0.5, -0.5, -0.05]), np.array([0.5, 0.5, 0.0])
    got = obb_overlaps_aabb(centers, R, half, lo, hi)[:, 0]
    table = fcl.CollisionObject(fcl.Box(1.0, 1.0, 0.05), fcl.Transform(np.eye(3), np.array([0.0, 0.0, -0.025])))
    want = np.array([
        bool(fcl.collide(fcl.CollisionObject(fcl.Box(*(2 * half[i, 0])), fcl.Transform(R[i], centers[i, 0])), table,
                         fcl.CollisionRequest(), fcl.CollisionResult()))
        for i in range(n)
    ])
    np.testing.assert_array_equal(got, want)
    assert 0.2 < want.mean() < 0.8
