"""GraspSet: construction, columns by name, frames, concat with provenance, graspnetAPI dump export."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nvsgrasp.geometry import invert, look_at
from nvsgrasp.grasps import GRASPNET_COLUMNS, GraspSet, concat, to_graspnet_dumps


def sample(n=6, seed=0) -> GraspSet:
    rng = np.random.default_rng(seed)
    return GraspSet.create(
        rotation=Rotation.random(n, random_state=seed).as_matrix(), translation=rng.uniform(-0.2, 0.2, (n, 3)),
        width=rng.uniform(0, 0.1, n), score=rng.random(n), depth=0.03, object_id=-1,
        view_id=rng.integers(0, 3, n), view_kind=np.where(rng.random(n) < 0.5, "real", "novel").astype(object),
        detector="antipodal",
    )


def test_graspnet_array_round_trip_and_layout():
    g = sample()
    a = g.to_graspnet_array()
    assert a.shape == (6, 17)
    np.testing.assert_allclose(a[:, 4:13].reshape(-1, 3, 3), g.rotation)
    np.testing.assert_allclose(a[:, 13:16], g.translation)
    back = GraspSet.from_graspnet_array(a)
    np.testing.assert_allclose(back.rotation, g.rotation)
    with pytest.raises(ValueError, match=r"17 columns, got shape \(3, 16\)"):
        GraspSet.from_graspnet_array(np.zeros((3, 16)))


def test_frame_round_trip_keeps_provenance_and_extra():
    g = sample().with_extra(set="real")
    df = g.to_frame()
    assert list(df.columns[:17]) == GRASPNET_COLUMNS
    back = GraspSet.from_frame(df)
    np.testing.assert_array_equal(back.view_id, g.view_id)
    assert list(back.extra["set"]) == ["real"] * 6
    with pytest.raises(ValueError, match=r"grasps.parquet: missing column\(s\) \['view_id'\]"):
        GraspSet.from_frame(df.drop(columns="view_id"), source="grasps.parquet")


def test_concat_and_tip_centers():
    a, b = sample(3, 1), sample(4, 2)
    c = concat([a, b])
    assert len(c) == 7 and list(c.detector) == ["antipodal"] * 7
    np.testing.assert_allclose(c.tip_centers, c.translation + 0.03 * c.rotation[:, :, 0])
    with pytest.raises(ValueError, match="different extra columns"):
        concat([a.with_extra(set="real"), b])


def test_graspnet_dumps_are_per_view_in_camera_frame():
    g = sample(12, 3)
    poses = np.stack([look_at([0.3 * np.cos(k), 0.3 * np.sin(k), 0.4], [0, 0, 0]) for k in range(3)])
    dumps = to_graspnet_dumps(g, poses)
    assert sorted(dumps) == sorted(set(g.view_id.tolist()))
    for v, arr in dumps.items():
        sel = g.subset(g.view_id == v)
        assert arr.shape == (len(sel), 17) and arr.dtype == np.float64
        cam = GraspSet.from_graspnet_array(arr)
        back = cam.transformed(poses[v])  # camera -> scene
        np.testing.assert_allclose(back.translation, sel.translation, atol=1e-12)
        np.testing.assert_allclose(back.rotation, sel.rotation, atol=1e-12)
        np.testing.assert_allclose(arr[:, [0, 1, 2, 3, 16]], sel.to_graspnet_array()[:, [0, 1, 2, 3, 16]])
        # camera frame: the translation is the scene point seen from that camera
        np.testing.assert_allclose(arr[:, 13:16], sel.translation @ invert(poses[v])[:3, :3].T + invert(poses[v])[:3, 3])
    as_dict = to_graspnet_dumps(g, {k: poses[k] for k in range(3)})
    for v in dumps:
        np.testing.assert_array_equal(as_dict[v], dumps[v])


def test_graspnet_dumps_errors():
    g = sample(4, 4)
    with pytest.raises(ValueError, match="poses: no pose for view_id"):
        to_graspnet_dumps(g, {})
    with pytest.raises(ValueError, match=r"poses: expected a \(V, 4, 4\) array"):
        to_graspnet_dumps(g, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="no view"):
        to_graspnet_dumps(GraspSet.create(rotation=[np.eye(3)], translation=[[0, 0, 0]]), np.eye(4)[None])
    with pytest.raises(ValueError, match=r"poses\[0\]: last row"):
        to_graspnet_dumps(g.subset(g.view_id == g.view_id[0]).with_extra(), {int(g.view_id[0]): np.ones((4, 4))})


def test_validate_messages():
    g = sample()
    g.validate()
    wide = GraspSet.create(rotation=[np.eye(3)], translation=[[0, 0, 0]], width=0.2)
    with pytest.raises(ValueError, match="width"):
        wide.validate()


def test_oracle_sets_follow_the_papers_three():
    from nvsgrasp.grasps import ORACLE_SETS, SET_VIEW_KINDS, SETS, VIEW_KINDS, sets_for

    assert SETS == ("real", "nvs", "real+nvs")  # the paper's three stay as they are
    assert ORACLE_SETS == ("oracle", "real+oracle") and "oracle" in VIEW_KINDS
    assert sets_for(False) == SETS and sets_for(True) == SETS + ORACLE_SETS
    assert set(SET_VIEW_KINDS) == set(sets_for(True))
    assert SET_VIEW_KINDS["real+nvs"] == ("real", "novel") and SET_VIEW_KINDS["real+oracle"] == ("real", "oracle")
    # no paper set is made of oracle grasps, every kind a set names is a view kind
    assert all("oracle" not in SET_VIEW_KINDS[s] for s in SETS)
    assert {k for kinds in SET_VIEW_KINDS.values() for k in kinds} == set(VIEW_KINDS)


def test_oracle_view_kind_round_trips_through_the_table():
    g = GraspSet.create(rotation=np.stack([np.eye(3)] * 2), translation=np.zeros((2, 3)),
                        view_kind=np.array(["oracle", "real"], dtype=object), view_id=[9, 1])
    back = GraspSet.from_frame(g.to_frame())
    assert back.view_kind.tolist() == ["oracle", "real"] and back.view_id.tolist() == [9, 1]
