"""evaluate_grasps end to end on hand-made scenes: table layout, owners, per-set coverage, errors."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import trimesh
from eval_helpers import box, frame, grasps

from nvsgrasp.config import EvaluateConfig
from nvsgrasp.evaluate import SUMMARY_COLUMNS, TABLE_COLUMNS, SceneMesh, evaluate_grasps, scene_meshes
from nvsgrasp.geometry import make_pose
from nvsgrasp.grasps import concat

DOWN = (0, 0, -1)
TOP = frame(DOWN, (0, 1, 0))


def two_boxes():
    return [box(object_id=10, center=(0, 0, 0.02)), box(object_id=20, center=(0.2, 0, 0.02))]


def scene_grasps():
    on_a = grasps(TOP, [0, 0, 0.05], set_name="real")  # FC on object 10, free
    miss_near_b = grasps(TOP, [0.2, 0.1, 0.05], set_name="real")  # misses, nearest object 20
    on_b_in_table = grasps(frame((1, 0, 0), (0, 1, 0)), [0.18, 0, 0.005], depth=0.02, set_name="nvs")  # FC, hits table
    both = concat([g.with_extra(set=np.full(1, "real+nvs", object)) for g in (on_a, miss_near_b, on_b_in_table)])
    g = concat([on_a, miss_near_b, on_b_in_table, both])
    kinds = np.array(["real", "real", "novel", "real", "real", "novel"], object)  # the nvs grasp is from a novel view
    return type(g)(**{**g._fields(), "view_kind": kinds})


def test_table_rows_follow_input_order_with_owner_and_flags():
    res = evaluate_grasps(scene_grasps(), two_boxes(), EvaluateConfig())
    tab = res.table
    assert list(tab.columns) == TABLE_COLUMNS and len(tab) == 6
    assert list(tab.set) == ["real", "real", "nvs", "real+nvs", "real+nvs", "real+nvs"]
    assert list(tab.owner_object_id) == [10, 20, 20, 10, 20, 20]
    assert list(tab.fc) == [True, False, True, True, False, True]
    assert list(tab.collision) == [False, False, True, False, False, True]
    assert list(tab.fc_collision_free) == [True, False, False, True, False, False]
    np.testing.assert_allclose(tab.min_mu, [0.2, np.nan, 0.2, 0.2, np.nan, 0.2])


def test_summary_counts_and_coverage_per_set():
    s = evaluate_grasps(scene_grasps(), two_boxes(), EvaluateConfig()).summary
    assert list(s.columns) == SUMMARY_COLUMNS
    s = s.set_index("set")
    assert list(s.index) == ["real", "nvs", "real+nvs"]
    # n_grasps, n_fc, n_fc_collision_free, n_objects, n_covered, coverage, n_covered_collision_free,
    # coverage_collision_free, then by provenance: n_fc_novel, n_covered_novel_only and their collision-free twins
    assert s.loc["real"].tolist() == [2, 1, 1, 2, 1, 0.5, 1, 0.5, 0, 0, 0, 0]
    assert s.loc["nvs"].tolist() == [1, 1, 0, 2, 1, 0.5, 0, 0.0, 1, 1, 0, 0]
    # real+nvs: object 20 is covered only by the novel-view grasp (which collides with the table)
    assert s.loc["real+nvs"].tolist() == [3, 2, 1, 2, 2, 1.0, 1, 0.5, 1, 1, 0, 0]


def test_provenance_counts_objects_only_novel_views_cover():
    from nvsgrasp.evaluate.coverage import summarize

    table = pd.DataFrame({"set": ["real+nvs"] * 5, "owner_object_id": [1, 1, 2, 3, 3],
                          "fc": [True, True, True, False, True], "fc_collision_free": [True, False, True, False, False]})
    kind = np.array(["real", "novel", "novel", "novel", "novel"])
    row = summarize(table, [1, 2, 3, 4], ["real+nvs"], view_kind=kind).iloc[0]
    assert (row.n_fc_novel, row.n_covered_novel_only) == (3, 2)  # objects 2 and 3; object 1 has a real FC grasp
    assert (row.n_fc_collision_free_novel, row.n_covered_collision_free_novel_only) == (1, 1)  # object 2
    without = summarize(table, [1, 2, 3, 4], ["real+nvs"]).iloc[0]
    assert pd.isna(without.n_fc_novel) and without.n_fc == 4
    with pytest.raises(ValueError, match="view_kind: 2 entries for 5 table rows"):
        summarize(table, [1, 2], ["real+nvs"], view_kind=kind[:2])


def test_empty_sets_get_zero_rows():
    g = grasps(TOP, [0, 0, 0.05], set_name="nvs")
    s = evaluate_grasps(g, two_boxes(), EvaluateConfig()).summary.set_index("set")
    assert s.loc["real", "n_grasps"] == 0 and s.loc["real", "coverage"] == 0.0
    assert s.loc["nvs", "n_covered"] == 1
    empty = evaluate_grasps(g.subset(np.zeros(0, int)), two_boxes(), EvaluateConfig())
    assert len(empty.table) == 0 and empty.summary.n_grasps.sum() == 0


def test_owner_when_jaws_touch_different_objects_is_nearest():
    a = box(object_id=3, extents=(0.04, 0.02, 0.04), center=(0, -0.015, 0.02))
    b = box(object_id=4, extents=(0.04, 0.02, 0.04), center=(0, 0.015, 0.02))
    g = grasps(TOP, [0, 0.004, 0.05], width=0.09)  # centre 4 mm towards b's side of the gap
    row = evaluate_grasps(g, [a, b], EvaluateConfig()).table.iloc[0]
    assert not row.contacts_same_object and row.owner_object_id == 4


def test_errors_name_the_problem():
    g = grasps(TOP, [0, 0, 0.05])
    plain = g.subset([0])
    plain = type(plain)(**{**plain._fields(), "extra": {}})
    with pytest.raises(ValueError, match="missing the 'set' column"):
        evaluate_grasps(plain, two_boxes(), EvaluateConfig())
    with pytest.raises(ValueError, match="at least one SceneMesh"):
        evaluate_grasps(g, [], EvaluateConfig())
    with pytest.raises(ValueError, match=r"duplicate object ids \[10\]"):
        evaluate_grasps(g, [box(10), box(10)], EvaluateConfig())
    bad = grasps(TOP * 1.5, [0, 0, 0.05])
    with pytest.raises(ValueError, match="not rotations"):
        evaluate_grasps(bad, two_boxes(), EvaluateConfig())
    nan = grasps(TOP, [np.nan, 0, 0.05])
    with pytest.raises(ValueError, match="grasps.translation: contains non-finite"):
        evaluate_grasps(nan, two_boxes(), EvaluateConfig())


def test_scene_mesh_validation():
    m = trimesh.creation.box()
    with pytest.raises(ValueError, match=r"SceneMesh\(object_id=1\).faces: vertex index out of range"):
        SceneMesh(1, m.vertices, m.faces + 100, np.eye(4))
    with pytest.raises(ValueError, match=r"vertices: expected shape \(V, 3\)"):
        SceneMesh(1, m.vertices[:, :2], m.faces, np.eye(4))
    with pytest.raises(ValueError, match=r"SceneMesh\(object_id=1\).pose: last row"):
        SceneMesh(1, m.vertices, m.faces, np.ones((4, 4)))


def test_scene_meshes_reads_files(tmp_path: Path):
    path = tmp_path / "textured.obj"
    trimesh.creation.box(extents=(0.04, 0.04, 0.04)).export(path)
    rec = SimpleNamespace(object_id=7, mesh_path=path, pose=make_pose(np.eye(3), [0, 0, 0.02]))
    (mesh,) = scene_meshes([rec])
    assert mesh.object_id == 7 and len(mesh.faces) == 12
    row = evaluate_grasps(grasps(TOP, [0, 0, 0.05]), [mesh], EvaluateConfig()).table.iloc[0]
    assert row.fc and row.owner_object_id == 7
    bad = tmp_path / "broken.obj"
    bad.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="broken.obj"):
        scene_meshes([SimpleNamespace(object_id=1, mesh_path=bad, pose=np.eye(4))])


def test_table_round_trips_through_parquet(tmp_path: Path):
    res = evaluate_grasps(scene_grasps(), two_boxes(), EvaluateConfig(check_collision=False))
    res.table.to_parquet(tmp_path / "eval.parquet")
    res.summary.to_parquet(tmp_path / "summary.parquet")
    back = pd.read_parquet(tmp_path / "eval.parquet")
    pd.testing.assert_frame_equal(back, res.table)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "summary.parquet"), res.summary)


def test_every_branch_output_evaluates_row_for_row():
    from nvsgrasp.config import PostprocessConfig
    from nvsgrasp.grasps import GraspSet
    from nvsgrasp.postprocess import BRANCHES, postprocess

    rng = np.random.default_rng(2)
    n = 60
    R = np.stack([frame(DOWN, (np.cos(a), np.sin(a), 0)) for a in rng.uniform(np.pi / 2 - 0.3, np.pi / 2 + 0.3, n)])
    t = np.array([0, 0, 0.05]) + rng.normal(scale=0.004, size=(n, 3))
    det = GraspSet.create(rotation=R, translation=t, width=0.08, score=rng.random(n), view_id=rng.integers(0, 4, n),
                          view_kind=np.where(rng.random(n) < 0.5, "real", "novel").astype(object))
    for branch in BRANCHES:
        post = postprocess(det, branch, PostprocessConfig())
        res = evaluate_grasps(post, two_boxes(), EvaluateConfig())
        assert list(res.table.set) == list(post.extra["set"])
        counts = res.table.groupby("set").size()
        assert res.summary.set_index("set").n_grasps.to_dict() == {s: int(counts.get(s, 0)) for s in res.summary.set}
        assert res.table.fc.all()  # every closing line crosses the cube between its ±y faces, < 18° off


# ------------------------------------------------------------------------------ the oracle sets


def oracle_detections():
    """Detector output: a real grasp on object 10, a novel-view one on object 20 (hits the table), and
    a dataset-image (oracle) grasp on object 20 at the same novel view, FC and collision-free."""
    from nvsgrasp.grasps import GraspSet

    side = frame((0, 0, -1), (1, 0, 0))
    return GraspSet.create(
        rotation=np.stack([TOP, frame((1, 0, 0), (0, 1, 0)), side]),
        translation=[[0, 0, 0.05], [0.18, 0, 0.005], [0.2, 0, 0.05]], width=0.08, depth=0.02,
        score=[0.9, 0.8, 0.7], view_id=[0, 5, 5], view_kind=np.array(["real", "novel", "oracle"], object),
    )


def test_summary_has_every_requested_set_and_oracle_grasps_are_never_novel():
    from nvsgrasp.config import PostprocessConfig
    from nvsgrasp.grasps import SETS, sets_for
    from nvsgrasp.postprocess import postprocess

    post = postprocess(oracle_detections(), "raw", PostprocessConfig(), oracle=True)
    res = evaluate_grasps(post, two_boxes(), EvaluateConfig(), sets=sets_for(True))
    s = res.summary.set_index("set")
    assert list(s.index) == list(sets_for(True))
    assert s.loc["oracle", ["n_grasps", "n_fc", "n_fc_collision_free", "n_covered"]].tolist() == [1, 1, 1, 1]
    ro = s.loc["real+oracle"]
    assert (ro.n_grasps, ro.n_fc, ro.n_covered, ro.n_covered_collision_free) == (2, 2, 2, 2)
    # provenance: only view_kind 'novel' is novel; object 20 is covered only by the oracle grasp there
    for name in ("oracle", "real+oracle"):
        row = s.loc[name]
        assert (row.n_fc_novel, row.n_covered_novel_only, row.n_fc_collision_free_novel,
                row.n_covered_collision_free_novel_only) == (0, 0, 0, 0)
    rn = s.loc["real+nvs"]
    assert (rn.n_grasps, rn.n_fc_novel, rn.n_covered_novel_only) == (2, 1, 1)  # the oracle grasp is not in real+nvs
    # the same grasps with the oracle one relabelled novel would count: the check above can fail
    relabelled = type(post)(**{**post._fields(), "view_kind": np.where(post.view_kind == "oracle", "novel",
                                                                         post.view_kind).astype(object)})
    t = evaluate_grasps(relabelled, two_boxes(), EvaluateConfig(), sets=sets_for(True)).summary.set_index("set")
    assert t.loc["real+oracle", "n_fc_novel"] == 1 and t.loc["real+oracle", "n_covered_novel_only"] == 1
    # sets=None: the paper's three as before, the oracle rows (present in the grasps) after them
    default = evaluate_grasps(post, two_boxes(), EvaluateConfig()).summary
    assert list(default.set)[:3] == list(SETS)
    plain = postprocess(oracle_detections(), "raw", PostprocessConfig())
    assert list(evaluate_grasps(plain, two_boxes(), EvaluateConfig()).summary.set) == list(SETS)


def test_empty_oracle_set_still_gets_its_zero_row():
    from nvsgrasp.config import PostprocessConfig
    from nvsgrasp.grasps import sets_for
    from nvsgrasp.postprocess import postprocess

    det = oracle_detections()
    post = postprocess(det.subset(det.view_kind != "oracle"), "nms", PostprocessConfig(), oracle=True)
    assert "oracle" not in set(post.extra["set"].tolist())
    s = evaluate_grasps(post, two_boxes(), EvaluateConfig(), sets=sets_for(True)).summary.set_index("set")
    assert list(s.index) == list(sets_for(True))
    assert s.loc["oracle", ["n_grasps", "n_fc", "n_covered", "n_fc_novel"]].tolist() == [0, 0, 0, 0]
    assert s.loc["oracle", "coverage"] == 0.0 and s.loc["oracle", "n_objects"] == 2
    assert s.loc["real+oracle"].tolist() == s.loc["real"].tolist()
    with pytest.raises(ValueError, match=r"sets: expected distinct names"):
        evaluate_grasps(post, two_boxes(), EvaluateConfig(), sets=["real", "gt"])
    with pytest.raises(ValueError, match=r"sets: expected distinct names"):
        evaluate_grasps(post, two_boxes(), EvaluateConfig(), sets=["real", "real"])


def test_newly_covered_compares_the_post_processed_sets():
    """Object 1 is covered by a real-view grasp in real, but in real+nvs NMS kept a novel grasp on it
    instead: by provenance it counts as covered only by novel views, newly covered it does not. Object 2
    is covered only in real+nvs: newly covered. Object 3 has only a non-FC grasp."""
    import pandas as pd

    from nvsgrasp.evaluate.coverage import newly_covered, summarize

    table = pd.DataFrame({
        "set": ["real", "real", "real+nvs", "real+nvs", "real+nvs"],
        "owner_object_id": [1, 3, 1, 2, 3],
        "fc": [True, False, True, True, False],
        "fc_collision_free": [True, False, False, True, False],
    })
    kind = ["real", "real", "novel", "novel", "novel"]
    s = summarize(table, [1, 2, 3], ["real", "real+nvs"], view_kind=kind).set_index("set")
    assert s.loc["real+nvs", "n_covered_novel_only"] == 2  # objects 1 and 2
    assert newly_covered(table) == (1, 1)  # object 2 only, with or without counting collisions
    unchecked = table.assign(fc_collision_free=pd.NA)
    n, n_free = newly_covered(unchecked)
    assert n == 1 and n_free is pd.NA
