"""View selection: real views close together, novel views near them with similar orientation."""

from __future__ import annotations

import numpy as np
import pytest

from nvsgrasp.config import ViewsConfig
from nvsgrasp.geometry import is_rotation, look_at
from nvsgrasp.views import (
    eligible_novel_view_ids,
    novel_random_view_ids,
    poses_from_column,
    real_view_ids,
    real_views,
    select_views,
)


def sweep_poses(n_rows: int = 8, per_row: int = 32, radius: float = 0.5) -> np.ndarray:
    """A serpentine sweep over a quarter sphere (consecutive ids are neighbours), looking at the origin."""
    poses = []
    for r in range(n_rows):
        elev = np.radians(20 + 60 * r / (n_rows - 1))
        az = np.radians(np.linspace(0, 90, per_row))
        if r % 2:
            az = az[::-1]
        for a in az:
            eye = radius * np.array([np.cos(elev) * np.cos(a), np.cos(elev) * np.sin(a), np.sin(elev)])
            poses.append(look_at(eye, [0, 0, 0]))
    return np.stack(poses)


POSES = sweep_poses()


def test_real_views_centred_and_spaced():
    ids = real_view_ids(256, ViewsConfig())
    assert list(ids) == [126, 128, 130]
    assert list(real_view_ids(256, ViewsConfig(num_real=4, real_center=10, real_spacing=1))) == [9, 10, 11, 12]
    with pytest.raises(ValueError, match=r"views\.real_center=1.*outside 0\.\.255"):
        real_view_ids(256, ViewsConfig(real_center=1, real_spacing=3))


def test_dataset_strategy_properties():
    cfg = ViewsConfig()
    df = select_views(POSES, cfg)
    assert list(df.columns) == ["view_id", "kind", "pose", "has_gt", "source"]
    real = df[df.kind == "real"]
    novel = df[df.kind == "novel"]
    assert list(real.view_id) == [126, 128, 130] and len(novel) == 16
    assert df.has_gt.all() and (df.source == "dataset").all()
    assert not set(novel.view_id) & set(real.view_id) and novel.view_id.is_unique
    P = poses_from_column(df["pose"])
    np.testing.assert_allclose(P, POSES[df.view_id.to_numpy()])
    # Real views are close together (eye-in-hand: little motion).
    rc = P[:3, :3, 3]
    assert np.linalg.norm(rc[1:] - rc[:-1], axis=1).max() < 0.1
    # Every novel view looks within the angle limit of some real view.
    ang = np.degrees(np.arccos(np.clip(P[3:, :3, 2] @ P[:3, :3, 2].T, -1, 1)))
    assert (ang.min(axis=1) <= cfg.novel_max_angle_deg).all()
    # The chosen novel views are the nearest eligible ones: none left out is nearer than the farthest chosen.
    d = lambda ids: np.linalg.norm(POSES[ids, None, :3, 3] - rc[None], axis=-1).min(1)
    chosen = d(novel.view_id.to_numpy())
    others = np.setdiff1d(np.arange(256), df.view_id)
    eligible = others[(np.degrees(np.arccos(np.clip(POSES[others, :3, 2] @ P[:3, :3, 2].T, -1, 1))) <= 30).any(1)]
    assert d(eligible).min() >= chosen.max() - 1e-12
    # Deterministic.
    assert select_views(POSES, cfg).equals(df)


def test_dataset_strategy_angle_limit_bounds_the_count():
    df = select_views(POSES, ViewsConfig(num_novel=200, novel_max_angle_deg=5))
    assert 0 < (df.kind == "novel").sum() < 200


def test_synthesized_strategy():
    cfg = ViewsConfig(novel_strategy="synthesized", num_novel=10, synth_spread_deg=10)
    df = select_views(POSES, cfg)
    novel = df[df.kind == "novel"]
    assert len(novel) == 10 and not novel.has_gt.any() and (novel.source == "synthesized").all()
    assert list(novel.view_id) == list(range(256, 266))
    P = poses_from_column(df["pose"])
    assert all(is_rotation(T[:3, :3]) for T in P)
    # Near the real cameras, looking at the same point (the origin for this sweep).
    rc = P[:3, :3, 3]
    for T in P[3:]:
        to_target = -T[:3, 3] / np.linalg.norm(T[:3, 3])
        assert np.degrees(np.arccos(np.clip(T[:3, 2] @ to_target, -1, 1))) < 1.0
        assert np.linalg.norm(rc - T[:3, 3], axis=1).min() < 0.5 * np.radians(2 * 10) + 0.02
    # The 'between' half lies on the real trajectory.
    between = P[3:8, :3, 3]
    assert np.all(np.linalg.norm(between - rc.mean(0), axis=1) < np.linalg.norm(rc[0] - rc[-1]))
    assert select_views(POSES, cfg).equals(df)
    assert not select_views(POSES, cfg.model_copy(update={"seed": 1})).equals(df)


def test_bad_poses():
    with pytest.raises(ValueError, match=r"poses: expected shape \(V, 4, 4\)"):
        select_views(np.zeros((5, 3, 3)), ViewsConfig())


def _eligible_by_hand(cfg: ViewsConfig) -> set[int]:
    real = real_view_ids(len(POSES), cfg)
    axes = POSES[:, :3, 2]
    ang = np.degrees(np.arccos(np.clip(axes @ axes[real].T, -1, 1))).min(1)
    return {i for i in range(len(POSES)) if i not in set(real) and ang[i] <= cfg.novel_max_angle_deg}


def test_random_strategy_nested_seeded_within_limit():
    cfg = ViewsConfig(novel_strategy="random", num_novel=16, novel_max_angle_deg=20, seed=3)
    df = select_views(POSES, cfg)
    real, novel = df[df.kind == "real"], df[df.kind == "novel"]
    assert df.iloc[: len(real)].equals(real_views(POSES, cfg))
    assert len(novel) == 16 and novel.view_id.is_unique
    assert novel.has_gt.all() and (novel.source == "dataset").all()
    ids = novel.view_id.to_numpy()
    eligible = _eligible_by_hand(cfg)
    assert set(ids) <= eligible and not set(ids) & set(real.view_id)  # within the limit, never real
    np.testing.assert_allclose(poses_from_column(novel["pose"]), POSES[ids])
    # Nested: N = 4 is a prefix of N = 16 (the same permutation of the sorted eligible ids).
    four = select_views(POSES, cfg.model_copy(update={"num_novel": 4}))
    assert list(four.view_id[len(real):]) == list(ids[:4])
    # Seeded: the same seed gives the same draw, another seed another one; neither is the nearest N.
    assert select_views(POSES, cfg).equals(df)
    other = select_views(POSES, cfg.model_copy(update={"seed": 4})).view_id[len(real):]
    assert list(other) != list(ids)
    nearest = select_views(POSES, cfg.model_copy(update={"novel_strategy": "dataset"})).view_id[len(real):]
    assert set(nearest) != set(ids)
    # Asking for more than exist gives every eligible view once.
    rids = real_view_ids(len(POSES), cfg)
    every = novel_random_view_ids(POSES, rids, cfg.model_copy(update={"num_novel": 255}))
    assert sorted(every) == sorted(eligible) == list(eligible_novel_view_ids(POSES, rids, cfg))
    assert list(every[:16]) == list(ids)
