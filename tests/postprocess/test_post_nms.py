"""Pose-NMS: known answers, the graspnetAPI algorithm as a plain reference, and the per-set wrapper."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvsgrasp.config import PostprocessConfig
from nvsgrasp.grasps import SETS, GraspSet
from nvsgrasp.postprocess import (
    BRANCHES,
    close_pairs,
    greedy_leaders,
    leader_labels,
    nms_indices,
    pose_nms,
    pose_nms30,
    postprocess,
    split_sets,
)
from tasks.keys import post_key


def rot_about(axis, deg, base=None):
    base = np.eye(3) if base is None else base
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float) / np.linalg.norm(axis)).as_matrix() @ base


def reference_nms(array17: np.ndarray, t_thresh: float, r_thresh: float) -> np.ndarray:
    """graspnms's nms_grasp as docs/evaluate.md §2.2 describes it, O(N²), on the 17-column array.

    Returns the kept rows' positions in the input, in descending score order.
    """
    order = np.argsort(-array17[:, 0], kind="stable")
    alive = list(order)
    kept = []
    while alive:
        cur = alive.pop(0)
        kept.append(cur)
        t0, R0 = array17[cur, 13:16], array17[cur, 4:13].reshape(3, 3)
        rest = []
        for j in alive:
            d = math.dist(t0, array17[j, 13:16])
            tr = np.trace(R0 @ array17[j, 4:13].reshape(3, 3).T)
            ang = math.acos(min(max((tr - 1) / 2, -1.0), 1.0))
            if not (d < t_thresh and ang < r_thresh):
                rest.append(j)
        alive = rest
    return np.asarray(kept, dtype=np.int64)


def random_set(rng, n, spread=0.05, rot_spread_deg=None, kind="real"):
    t = rng.uniform(-spread, spread, (n, 3))
    if rot_spread_deg is None:
        R = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    else:  # near a common rotation: many close pairs
        R = Rotation.from_rotvec(rng.normal(size=(n, 3)) * math.radians(rot_spread_deg)).as_matrix()
    return GraspSet.create(rotation=R, translation=t, score=rng.permutation(n) / n, view_kind=kind,
                           view_id=rng.integers(0, 5, n))


@pytest.mark.parametrize("seed,n,spread,rot,t_thr,r_deg", [
    (0, 300, 0.05, None, 0.03, 30.0),
    (1, 300, 0.05, 20.0, 0.03, 15.0),
    (2, 400, 0.10, 10.0, 0.03, 30.0),
    (3, 200, 0.02, 40.0, 0.01, 15.0),
    (4, 250, 0.20, None, 0.10, 170.0),
])
def test_nms_equals_reference_algorithm(seed, n, spread, rot, t_thr, r_deg):
    rng = np.random.default_rng(seed)
    g = random_set(rng, n, spread, rot)
    want = reference_nms(g.to_graspnet_array(), t_thr, math.radians(r_deg))
    got = nms_indices(g.translation, g.rotation, g.score, t_thr, math.radians(r_deg))
    assert 0 < len(want) < n or r_deg > 100  # the case exercises suppression
    np.testing.assert_array_equal(got, want)


def test_tree_batches_equal_all_pairs_greedy():
    rng = np.random.default_rng(7)
    g = random_set(rng, 3000, 0.08, 25.0)
    order = np.argsort(-g.score, kind="stable")
    t, R = g.translation[order], g.rotation[order]
    i, j = close_pairs(t, R, 0.03, math.radians(15))
    assert len(i) > 1000
    np.testing.assert_array_equal(leader_labels(t, R, 0.03, math.radians(15)), greedy_leaders(len(t), i, j))


def test_close_pairs_match_brute_force():
    rng = np.random.default_rng(3)
    g = random_set(rng, 400, 0.04, 30.0)
    i, j = close_pairs(g.translation, g.rotation, 0.02, math.radians(20))
    d = np.linalg.norm(g.translation[:, None] - g.translation[None], axis=2)
    tr = np.einsum("aij,bij->ab", g.rotation, g.rotation)
    ang = np.arccos(np.clip((tr - 1) / 2, -1, 1))
    bi, bj = np.nonzero(np.triu((d < 0.02) & (ang < math.radians(20)), 1))
    np.testing.assert_array_equal(np.stack([i, j]), np.stack([bi, bj]))


def test_near_duplicates_collapse_and_40_degree_rotation_is_kept():
    R0 = np.eye(3)
    rots = [R0, rot_about([1, 0, 0], 10, R0), rot_about([1, 0, 0], 40, R0)]
    t = [[0, 0, 0], [0.02, 0, 0], [0.0, 0.01, 0]]
    g = GraspSet.create(rotation=rots, translation=t, score=[0.9, 0.8, 0.7])
    kept = pose_nms(g, PostprocessConfig())  # 0.03 m / 15°
    np.testing.assert_allclose(kept.score, [0.9, 0.7])


def test_thresholds_are_strict_and_rotation_threshold_is_one_setting():
    g = GraspSet.create(rotation=[np.eye(3), np.eye(3)], translation=[[0, 0, 0], [0.25, 0, 0]], score=[1.0, 0.5])
    # distance exactly t is not "< t": both survive
    assert len(pose_nms(g, PostprocessConfig(nms_translation_m=0.25))) == 2
    assert len(pose_nms(g, PostprocessConfig(nms_translation_m=0.2501))) == 1
    h = GraspSet.create(rotation=[np.eye(3), rot_about([0, 0, 1], 20)], translation=[[0, 0, 0], [0.01, 0, 0]],
                        score=[1.0, 0.5])
    assert len(pose_nms(h, PostprocessConfig())) == 2  # paper: 15°
    assert len(pose_nms(h, PostprocessConfig(nms_rotation_deg=30))) == 1  # graspnetAPI: 30°


def test_nms30_branch_is_pose_nms_at_graspnetapis_30_degrees():
    h = GraspSet.create(rotation=[np.eye(3), rot_about([0, 0, 1], 20)], translation=[[0, 0, 0], [0.01, 0, 0]],
                        score=[1.0, 0.5])
    assert len(pose_nms(h, PostprocessConfig())) == 2 and len(pose_nms30(h, PostprocessConfig())) == 1
    rng = np.random.default_rng(3)
    n = 400
    g = GraspSet.create(rotation=Rotation.random(n, random_state=4).as_matrix(),
                        translation=rng.uniform(-0.05, 0.05, (n, 3)), score=rng.uniform(0, 1, n))
    cfg = PostprocessConfig()
    at30 = pose_nms30(g, cfg)
    np.testing.assert_array_equal(at30.score, pose_nms(g, PostprocessConfig(nms_rotation_deg=30)).score)
    assert len(at30) < len(pose_nms(g, cfg))  # a wider angle suppresses more
    assert "nms30" in BRANCHES


def test_each_branch_keys_only_the_settings_it_uses():
    base = PostprocessConfig()
    assert post_key(base, "raw") == {}
    assert post_key(base, "nms30") == {"nms_translation_m": 0.03, "nms30_rotation_deg": 30.0}
    tuned = PostprocessConfig(cluster_translation_m=0.08, nms30_rotation_deg=45)
    assert post_key(tuned, "nms") == post_key(base, "nms")  # tuning others keeps nms's cached results
    assert post_key(tuned, "cluster") != post_key(base, "cluster")
    assert post_key(tuned, "nms30") != post_key(base, "nms30")
    assert set(BRANCHES) == {"raw", "nms", "nms30", "cluster"}
    for b in BRANCHES:
        post_key(base, b)
    with pytest.raises(ValueError, match="no post-processing settings declared"):
        post_key(base, "bogus")


def test_no_jaw_symmetry_folding():
    flipped = rot_about([1, 0, 0], 180)  # same jaws, swapped: a different grasp for graspnetAPI
    g = GraspSet.create(rotation=[np.eye(3), flipped], translation=np.zeros((2, 3)), score=[1.0, 0.5])
    assert len(pose_nms(g, PostprocessConfig(nms_rotation_deg=30))) == 2


def test_output_is_descending_and_keeps_columns():
    rng = np.random.default_rng(5)
    g = random_set(rng, 100, 0.05, 20.0).with_extra(tag=np.arange(100))
    out = pose_nms(g, PostprocessConfig())
    assert np.all(np.diff(out.score) <= 0)
    np.testing.assert_array_equal(out.translation, g.translation[out.extra["tag"]])
    assert set(out.extra) == {"tag"}


def test_nms_rejects_bad_input():
    g = GraspSet.create(rotation=[np.eye(3) * 2], translation=[[0, 0, 0]])
    with pytest.raises(ValueError, match="not rotations"):
        pose_nms(g, PostprocessConfig())
    nan = GraspSet.create(rotation=[np.eye(3)], translation=[[np.nan, 0, 0]])
    with pytest.raises(ValueError, match="grasps.translation: contains non-finite"):
        pose_nms(nan, PostprocessConfig())
    with pytest.raises(ValueError, match="thresholds must be > 0"):
        nms_indices(np.zeros((1, 3)), np.eye(3)[None], np.ones(1), 0.0, 0.1)


def test_empty_and_single():
    assert len(pose_nms(GraspSet.empty(), PostprocessConfig())) == 0
    one = GraspSet.create(rotation=[np.eye(3)], translation=[[0, 0, 0]])
    assert len(pose_nms(one, PostprocessConfig())) == 1


# ------------------------------------------------------------------------------ sets and branches


def mixed_case() -> GraspSet:
    # A real grasp and a slightly better novel-view near-duplicate of it, plus a lone real grasp.
    return GraspSet.create(
        rotation=[np.eye(3), rot_about([0, 0, 1], 5), np.eye(3)],
        translation=[[0, 0, 0], [0.01, 0, 0], [0.2, 0, 0]],
        score=[0.5, 0.9, 0.4], view_kind=np.array(["real", "novel", "real"], object), view_id=[0, 7, 1],
    )


def test_split_sets():
    s = split_sets(mixed_case())
    assert list(s) == list(SETS)
    np.testing.assert_allclose(s["real"].score, [0.5, 0.4])
    np.testing.assert_allclose(s["nvs"].score, [0.9])
    assert len(s["real+nvs"]) == 3
    bad = GraspSet.create(rotation=[np.eye(3)], translation=[[0, 0, 0]], view_kind="")
    with pytest.raises(ValueError, match="view_kind"):
        split_sets(bad)


def test_nms_of_union_differs_from_union_of_nms():
    g = mixed_case()
    cfg = PostprocessConfig()
    out = postprocess(g, "nms", cfg)
    sets = out.extra["set"]
    joint = out.subset(sets == "real+nvs")
    union = np.sort(np.concatenate([out.subset(sets == "real").score, out.subset(sets == "nvs").score]))
    np.testing.assert_allclose(np.sort(joint.score), [0.4, 0.9])  # the novel grasp suppressed the real one
    np.testing.assert_allclose(union, [0.4, 0.5, 0.9])
    assert not np.array_equal(np.sort(joint.score), union)


def test_postprocess_concatenates_sets_in_order_with_set_column():
    g = mixed_case()
    for name in BRANCHES:
        out = postprocess(g, name, PostprocessConfig())
        sets = list(out.extra["set"])
        assert sets == sorted(sets, key=SETS.index)
    raw = postprocess(g, "raw", PostprocessConfig())
    assert list(raw.extra["set"]) == ["real", "real", "nvs"] + ["real+nvs"] * 3
    np.testing.assert_array_equal(raw.view_id, [0, 1, 7, 0, 7, 1])


def test_postprocess_errors():
    g = mixed_case()
    with pytest.raises(ValueError, match="unknown post-processing branch 'median'"):
        postprocess(g, "median", PostprocessConfig())
    with pytest.raises(ValueError, match="already has a 'set' column"):
        postprocess(postprocess(g, "raw", PostprocessConfig()), "raw", PostprocessConfig())


# ------------------------------------------------------------------------------ the oracle sets


def oracle_case() -> GraspSet:
    # mixed_case plus, in between, a dataset-image grasp at novel view 7 that nearly duplicates the
    # first real grasp with a better score, and a lone one.
    return GraspSet.create(
        rotation=[np.eye(3), rot_about([0, 0, 1], 5), rot_about([0, 0, 1], 3), np.eye(3), np.eye(3)],
        translation=[[0, 0, 0], [0.01, 0, 0], [0.005, 0, 0], [0.2, 0, 0], [0.5, 0, 0]],
        score=[0.5, 0.9, 0.8, 0.4, 0.3],
        view_kind=np.array(["real", "novel", "oracle", "real", "oracle"], object), view_id=[0, 7, 7, 1, 8],
    )


def test_split_sets_with_and_without_oracle():
    from nvsgrasp.grasps import sets_for

    g = oracle_case()
    s = split_sets(g)
    assert tuple(s) == SETS  # oracle grasps are accepted without oracle, and used in no set
    np.testing.assert_allclose(s["real+nvs"].score, [0.5, 0.9, 0.4])  # real ∪ novel, not every grasp
    assert set(np.concatenate([v.view_kind for v in s.values()]).tolist()) == {"real", "novel"}
    o = split_sets(g, oracle=True)
    assert tuple(o) == sets_for(True)
    for name in SETS:
        np.testing.assert_array_equal(o[name].score, s[name].score)
    np.testing.assert_allclose(o["oracle"].score, [0.8, 0.3])
    np.testing.assert_allclose(o["real+oracle"].score, [0.5, 0.8, 0.4, 0.3])  # input order
    assert o["real+oracle"].view_kind.tolist() == ["real", "oracle", "real", "oracle"]
    none = split_sets(mixed_case(), oracle=True)  # no oracle view has grasps: the sets exist, empty
    assert len(none["oracle"]) == 0 and len(none["real+oracle"]) == 2
    with pytest.raises(ValueError, match=r"expected one of \['real', 'novel', 'oracle'\], found \['gt'\]"):
        split_sets(GraspSet.create(rotation=[np.eye(3)], translation=[[0, 0, 0]], view_kind="gt"), oracle=True)


@pytest.mark.parametrize("branch", sorted(BRANCHES))
def test_postprocess_without_oracle_ignores_oracle_grasps(branch):
    g = oracle_case()
    without = g.subset(g.view_kind != "oracle")
    a, b = postprocess(g, branch, PostprocessConfig()), postprocess(without, branch, PostprocessConfig())
    assert list(a.extra["set"]) == list(b.extra["set"])
    np.testing.assert_array_equal(a.score, b.score)
    assert "oracle" not in set(a.view_kind.tolist())


@pytest.mark.parametrize("branch", sorted(BRANCHES))
def test_postprocess_with_oracle_orders_sets_and_allows_empty_ones(branch):
    from nvsgrasp.grasps import sets_for

    out = postprocess(oracle_case(), branch, PostprocessConfig(), oracle=True)
    sets = list(out.extra["set"])
    order = sets_for(True)
    assert sets == sorted(sets, key=order.index) and set(sets) == set(order)
    assert set(out.subset(out.extra["set"] == "real+oracle").view_kind.tolist()) <= {"real", "oracle"}
    empty = postprocess(mixed_case(), branch, PostprocessConfig(), oracle=True)  # G_oracle empty
    assert "oracle" not in set(empty.extra["set"].tolist())
    np.testing.assert_array_equal(empty.subset(empty.extra["set"] == "real+oracle").score,
                                  empty.subset(empty.extra["set"] == "real").score)


def test_nms_of_real_plus_oracle_lets_an_oracle_grasp_suppress_a_real_one():
    out = postprocess(oracle_case(), "nms", PostprocessConfig(), oracle=True)
    sets = out.extra["set"]
    np.testing.assert_allclose(out.subset(sets == "real+oracle").score, [0.8, 0.4, 0.3])  # 0.5 suppressed by 0.8
    np.testing.assert_allclose(out.subset(sets == "real").score, [0.5, 0.4])
    np.testing.assert_allclose(out.subset(sets == "real+nvs").score, [0.9, 0.4])  # the oracle grasp is not in it
