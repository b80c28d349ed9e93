"""Cluster branch: top fraction, greedy leader clustering, best per viewpoint, best per cluster."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvsgrasp.config import PostprocessConfig
from nvsgrasp.grasps import GraspSet
from nvsgrasp.postprocess import cluster_filter, cluster_grasps, postprocess


def rz(deg):
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def reference_cluster(g: GraspSet, frac, t_thr, r_deg):
    """Plain transcription of the definition in docs/evaluate.md (O(N²))."""
    n_top = math.ceil(frac * len(g))
    order = list(np.argsort(-g.score, kind="stable")[:n_top])
    label = {}
    for k in order:
        if k in label:
            continue
        label[k] = k
        for j in order:
            if j in label:
                continue
            d = np.linalg.norm(g.translation[k] - g.translation[j])
            tr = np.trace(g.rotation[k] @ g.rotation[j].T)
            if d < t_thr and math.acos(np.clip((tr - 1) / 2, -1, 1)) < math.radians(r_deg):
                label[j] = k
    best_view = {}
    for k in order:  # descending score: first seen is best
        best_view.setdefault((label[k], g.view_id[k]), k)
    best_cluster = {}
    for k in sorted(best_view.values(), key=order.index):
        best_cluster.setdefault(label[k], k)
    return order, label, sorted(best_view.values(), key=order.index), sorted(best_cluster.values(), key=order.index)


def constructed() -> GraspSet:
    # Cluster A near the origin: view 1 (0.95, 0.90), view 2 (0.85, 0.80); cluster B at x = 0.2:
    # view 3 (0.75), view 1 (0.70); and low-scoring grasps that the top 50 % drops.
    t = [[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.01, 0.01, 0], [0.2, 0, 0], [0.21, 0, 0],
         [0.5, 0, 0], [0.6, 0, 0], [0.7, 0, 0], [0.8, 0, 0], [0.9, 0, 0], [1.0, 0, 0]]
    rot = [rz(0), rz(3), rz(-3), rz(5), rz(90), rz(85)] + [rz(0)] * 6
    score = [0.95, 0.90, 0.85, 0.80, 0.75, 0.70, 0.3, 0.25, 0.2, 0.15, 0.1, 0.05]
    view = [1, 1, 2, 2, 3, 1, 0, 0, 0, 0, 0, 0]
    return GraspSet.create(rotation=rot, translation=t, score=score, view_id=view, view_kind="real")


def test_cluster_steps_on_constructed_case():
    g = constructed()
    res = cluster_grasps(g, PostprocessConfig())
    np.testing.assert_array_equal(res.top, np.arange(6))  # ceil(0.5 * 12) = 6 best
    np.testing.assert_array_equal(res.labels, [0, 0, 0, 0, 4, 4])
    np.testing.assert_array_equal(res.view_best, [0, 2, 4, 5])  # best of each (cluster, view)
    np.testing.assert_array_equal(res.kept, [0, 4])  # one grasp per cluster, its best
    out = cluster_filter(g, PostprocessConfig())
    np.testing.assert_allclose(out.score, [0.95, 0.75])


def test_leader_clustering_is_not_single_linkage():
    # B is within 0.05 m of A, C within 0.05 m of B but 0.08 m from A: C opens its own cluster.
    g = GraspSet.create(rotation=[np.eye(3)] * 3, translation=[[0, 0, 0], [0.04, 0, 0], [0.08, 0, 0]],
                        score=[0.9, 0.8, 0.7], view_id=[0, 1, 2], view_kind="real")
    res = cluster_grasps(g, PostprocessConfig(cluster_top_fraction=1.0))
    np.testing.assert_array_equal(res.labels, [0, 0, 2])
    np.testing.assert_array_equal(res.kept, [0, 2])


def test_rotation_radius_splits_clusters():
    g = GraspSet.create(rotation=[rz(0), rz(12)], translation=[[0, 0, 0], [0.001, 0, 0]], score=[0.9, 0.8],
                        view_kind="real")
    assert len(cluster_filter(g, PostprocessConfig(cluster_top_fraction=1.0))) == 2  # 12° > 10°
    assert len(cluster_filter(g, PostprocessConfig(cluster_top_fraction=1.0, cluster_rotation_deg=15))) == 1


@pytest.mark.parametrize("n,frac,want", [(1, 0.5, 1), (5, 0.5, 3), (10, 0.5, 5), (10, 0.01, 1), (7, 1.0, 7)])
def test_top_fraction_rounds_up(n, frac, want):
    g = GraspSet.create(rotation=np.tile(np.eye(3), (n, 1, 1)), translation=np.arange(n)[:, None] * [1.0, 0, 0],
                        score=np.linspace(1, 0, n), view_kind="real")
    res = cluster_grasps(g, PostprocessConfig(cluster_top_fraction=frac))
    assert len(res.top) == want == len(res.kept)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cluster_equals_reference_definition(seed):
    rng = np.random.default_rng(seed)
    n = 200
    g = GraspSet.create(
        rotation=Rotation.from_rotvec(rng.normal(size=(n, 3)) * 0.15).as_matrix(),
        translation=rng.uniform(-0.08, 0.08, (n, 3)), score=rng.permutation(n) / n,
        view_id=rng.integers(0, 4, n), view_kind="real",
    )
    res = cluster_grasps(g, PostprocessConfig())
    order, label, view_best, kept = reference_cluster(g, 0.5, 0.05, 10.0)
    np.testing.assert_array_equal(res.top, order)
    np.testing.assert_array_equal(res.labels, [label[k] for k in order])
    np.testing.assert_array_equal(res.view_best, view_best)
    np.testing.assert_array_equal(res.kept, kept)
    assert len(kept) < len(view_best) < len(order)  # the case exercises every step


def test_cluster_branch_per_set():
    g = constructed()
    kinds = np.array(["real"] * 6 + ["novel"] * 6, dtype=object)
    g = GraspSet(**{**g._fields(), "view_kind": kinds})
    out = postprocess(g, "cluster", PostprocessConfig())
    sets = out.extra["set"]
    np.testing.assert_allclose(out.subset(sets == "real").score, [0.95])  # top 3 of 6: all in cluster A
    np.testing.assert_allclose(out.subset(sets == "real+nvs").score, [0.95, 0.75])  # top 6 of 12
    assert len(out.subset(sets == "nvs")) == 3  # top 3 of the six spread-out novel grasps
