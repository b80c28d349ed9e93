"""Real and novel view selection (docs/views.md; docs/architecture.md, "The paper's settings").

The paper's setting is an eye-in-hand camera that moves little: M real views close together on
the dataset's 256-view sweep, and N novel viewpoints near them with similar orientation.

* Real views (:func:`real_views`): ``num_real`` dataset views centred on ``real_center``,
  ``real_spacing`` sweep steps apart (consecutive view ids of GraspNet-1Billion and of the synthetic
  twin are neighbouring camera positions).
* Eligible dataset views (:func:`eligible_novel_view_ids`): the dataset views that are not real and
  whose optical axis lies within ``novel_max_angle_deg`` of some real view's axis.
* Novel views, strategy ``dataset``: the ``num_novel`` eligible views whose camera centres are
  nearest to a real camera centre (ties broken by view id). Each has a dataset image, so renders
  can be scored and G_oracle detected.
* Novel views, strategy ``synthesized``: new poses that do not exist in the dataset. Half lie
  between consecutive real views (poses interpolated along the real trajectory), the rest around
  them (the real cameras rotated about the vertical axis through the look-at point and tilted in
  elevation by up to ``synth_spread_deg``), all looking at the point the real views look at. They
  get view ids ``num_views, num_views + 1, ...`` and no dataset image.
* Novel views, strategy ``random``: ``num_novel`` eligible views drawn at random (a permutation of
  the sorted eligible ids by ``numpy.random.default_rng(seed)``, first N taken, in drawn order), so
  the choice for a smaller N is a prefix of that for a larger one. Each has a dataset image.
* Novel views, strategy ``coverage`` (:func:`coverage_views`, nvsgrasp.coverage): greedy
  next-best-view: each chosen candidate shows the most object surface that no real and no earlier
  chosen view shows, estimated from a depth renderer (in the pipeline, the fitted splat's own
  depth). Candidates are the eligible dataset views (``coverage_candidates="dataset"``: dataset
  view ids, a dataset image each) or ``coverage_num_candidates`` poses drawn like the "around" part
  of ``synthesized`` (``"synthesized"``: view ids ``num_views, ...`` in the order chosen, no
  dataset image). It needs ``select_views(..., depth_renderer=...)`` unless ``num_novel`` is 0.

The result is the views table of docs/formats.md: ``view_id`` (int64), ``kind`` (``real``/``novel``),
``pose`` (16 floats, T_scene←cam row-major), ``has_gt`` (bool), ``source``
(``dataset``/``synthesized``). Real views come first, then novel views in the strategy's order.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from nvsgrasp.coverage import CoverageChoice, DepthRenderer, choose_coverage
from nvsgrasp.geometry import look_at

if TYPE_CHECKING:  # annotations only: storage's codecs import this module's columns without pydantic's models
    from nvsgrasp.config import ViewsConfig

VIEW_COLUMNS = ["view_id", "kind", "pose", "has_gt", "source"]


def real_view_ids(num_views: int, cfg: ViewsConfig) -> np.ndarray:
    """The M real view ids: ``num_real`` ids centred on ``real_center``, ``real_spacing`` apart.

    Raises:
        ValueError: if the ids do not fit in 0..num_views-1 (names the config fields).
    """
    offsets = (np.arange(cfg.num_real) - (cfg.num_real - 1) / 2.0) * cfg.real_spacing
    ids = np.floor(cfg.real_center + offsets + 0.5).astype(np.int64)
    if ids.min() < 0 or ids.max() >= num_views:
        raise ValueError(
            f"views.real_center={cfg.real_center}, views.num_real={cfg.num_real}, views.real_spacing="
            f"{cfg.real_spacing} give real view ids {ids.min()}..{ids.max()}, outside 0..{num_views - 1}"
        )
    return ids


def _axis_angles_deg(axes_a: np.ndarray, axes_b: np.ndarray) -> np.ndarray:
    """Angles (degrees) between every unit axis in ``axes_a`` (A, 3) and ``axes_b`` (B, 3): (A, B)."""
    return np.degrees(np.arccos(np.clip(axes_a @ axes_b.T, -1.0, 1.0)))


def _eligible(poses: np.ndarray, real_ids: np.ndarray, cfg: ViewsConfig) -> tuple[np.ndarray, np.ndarray]:
    """The eligible novel dataset view ids, ascending, and each one's distance to the nearest real camera."""
    V = len(poses)
    centres = poses[:, :3, 3]
    axes = poses[:, :3, 2]
    candidates = np.setdiff1d(np.arange(V), real_ids)
    ang = _axis_angles_deg(axes[candidates], axes[real_ids])  # (C, M)
    dist = np.linalg.norm(centres[candidates, None, :] - centres[None, real_ids, :], axis=-1)  # (C, M)
    eligible = (ang <= cfg.novel_max_angle_deg).any(axis=1)
    return candidates[eligible], dist.min(axis=1)[eligible]


def eligible_novel_view_ids(poses: np.ndarray, real_ids: np.ndarray, cfg: ViewsConfig) -> np.ndarray:
    """Dataset view ids, ascending, that are not real and look within ``novel_max_angle_deg`` of a real view.

    Args:
        poses: (V, 4, 4) T_scene←cam of every dataset view.
        real_ids: (M,) real view ids.
    """
    return _eligible(poses, real_ids, cfg)[0]


def novel_dataset_view_ids(poses: np.ndarray, real_ids: np.ndarray, cfg: ViewsConfig) -> np.ndarray:
    """The N dataset views nearest the real ones with an optical axis within ``novel_max_angle_deg``.

    Args:
        poses: (V, 4, 4) T_scene←cam of every dataset view.
        real_ids: (M,) real view ids.

    Returns:
        (n,) view ids, n = min(N, number of eligible views), nearest first.
    """
    cand, near = _eligible(poses, real_ids, cfg)
    order = np.lexsort((cand, near))
    return cand[order][: cfg.num_novel]


def novel_random_view_ids(poses: np.ndarray, real_ids: np.ndarray, cfg: ViewsConfig) -> np.ndarray:
    """N eligible dataset views (:func:`eligible_novel_view_ids`) drawn at random with ``cfg.seed``.

    The draw is a permutation of the sorted eligible ids by ``np.random.default_rng(cfg.seed)``, of
    which the first N are taken, so the choice for a smaller N is a prefix of that for a larger N.

    Returns:
        (n,) view ids in drawn order, n = min(N, number of eligible views).
    """
    cand = eligible_novel_view_ids(poses, real_ids, cfg)
    return np.random.default_rng(cfg.seed).permutation(cand)[: cfg.num_novel]


def _look_target(poses: np.ndarray) -> np.ndarray:
    """The point closest (least squares) to all optical axes of ``poses`` (K, 4, 4)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for T in poses:
        c, d = T[:3, 3], T[:3, 2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    if np.linalg.matrix_rank(A) < 3:  # parallel axes: look one metre ahead of the mean camera
        return poses[:, :3, 3].mean(0) + poses[:, :3, 2].mean(0)
    return np.linalg.solve(A, b)


def _around_poses(
    centres: np.ndarray, target: np.ndarray, n: int, rng: np.random.Generator, spread_deg: float
) -> list[np.ndarray]:
    """``n`` poses around the real cameras: a real camera centre (drawn with ``rng``) rotated about the
    vertical through ``target`` and tilted in elevation, each by up to ``spread_deg``, looking at it."""
    spread = np.radians(spread_deg)
    out: list[np.ndarray] = []
    for _ in range(n):
        base = centres[rng.integers(len(centres))] - target
        dazi, delev = rng.uniform(-spread, spread, size=2)
        r = np.linalg.norm(base)
        azi = np.arctan2(base[1], base[0]) + dazi
        elev = np.clip(np.arcsin(np.clip(base[2] / r, -1, 1)) + delev, np.radians(5), np.radians(89))
        eye = target + r * np.array([np.cos(elev) * np.cos(azi), np.cos(elev) * np.sin(azi), np.sin(elev)])
        out.append(look_at(eye, target))
    return out


def synthesized_poses(real_poses: np.ndarray, cfg: ViewsConfig) -> np.ndarray:
    """``cfg.num_novel`` new camera poses between and around the real ones (no dataset image).

    Args:
        real_poses: (M, 4, 4) T_scene←cam of the real views, in sweep order.

    Returns:
        (N, 4, 4) poses, OpenCV convention, each looking at the real views' common look-at point.
    """
    n = cfg.num_novel
    if n == 0:
        return np.zeros((0, 4, 4))
    rng = np.random.default_rng(cfg.seed)
    target = _look_target(real_poses)
    centres = real_poses[:, :3, 3]
    out: list[np.ndarray] = []
    # Between: points on the real trajectory (piecewise linear in camera centre), strictly inside.
    n_between = n // 2 if len(real_poses) > 1 else 0
    if n_between:
        s = (np.arange(n_between) + 0.5) / n_between * (len(centres) - 1)
        for si in s:
            k = min(int(np.floor(si)), len(centres) - 2)
            f = si - k
            eye = (1 - f) * centres[k] + f * centres[k + 1]
            out.append(look_at(eye, target))
    # Around: rotate a real camera centre about the vertical through the target, tilt in elevation.
    out += _around_poses(centres, target, n - len(out), rng, cfg.synth_spread_deg)
    return np.stack(out)


def synthesized_candidate_poses(real_poses: np.ndarray, cfg: ViewsConfig) -> np.ndarray:
    """``cfg.coverage_num_candidates`` candidate poses for ``coverage`` with synthesized candidates.

    Drawn like the "around" part of :func:`synthesized_poses` (same generator, same ``seed``):
    real camera centres rotated about the vertical through the real views' look-at point and tilted
    in elevation by up to ``synth_spread_deg``, looking at that point.

    Returns:
        (C, 4, 4) poses, OpenCV convention.
    """
    rng = np.random.default_rng(cfg.seed)
    around = _around_poses(
        real_poses[:, :3, 3], _look_target(real_poses), cfg.coverage_num_candidates, rng, cfg.synth_spread_deg
    )
    return np.stack(around) if around else np.zeros((0, 4, 4))


def _as_poses(scene_or_poses) -> np.ndarray:
    """(V, 4, 4) float64 dataset poses from a Scene (its ``poses``) or an array."""
    poses = np.asarray(getattr(scene_or_poses, "poses", scene_or_poses), dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected shape (V, 4, 4), got {poses.shape}")
    return poses


def _frame(view_ids, kind: str, poses: np.ndarray, has_gt: bool, source: str) -> pd.DataFrame:
    """Rows of the views table (docs/formats.md), one per view id, all of one kind and source."""
    n = len(view_ids)
    return pd.DataFrame(
        {
            "view_id": np.asarray(view_ids, dtype=np.int64).reshape(n),
            "kind": [kind] * n,
            "pose": [np.asarray(T, dtype=np.float64).reshape(16).tolist() for T in poses],
            "has_gt": np.full(n, has_gt, dtype=bool),
            "source": [source] * n,
        }
    )


def real_views(poses, cfg: ViewsConfig) -> pd.DataFrame:
    """The M real rows of the views table (the same columns as :func:`select_views`).

    Args:
        poses: (V, 4, 4) T_scene←cam of the dataset's views, or a Scene (its ``poses``).
        cfg: the views stage config (only ``num_real``, ``real_center``, ``real_spacing`` matter).
    """
    poses = _as_poses(poses)
    ids = real_view_ids(len(poses), cfg)
    return _frame(ids, "real", poses[ids], True, "dataset")


def coverage_views(
    poses, cfg: ViewsConfig, renderer: DepthRenderer | None
) -> tuple[pd.DataFrame, CoverageChoice]:
    """The ``coverage`` strategy's N novel rows and the greedy choice behind them (docs/views.md).

    Candidates are the eligible dataset views, ascending by view id (``coverage_candidates="dataset"``;
    rows keep their dataset view ids, ``has_gt`` True, source ``dataset``), or
    :func:`synthesized_candidate_poses` (``"synthesized"``; rows get view ids V, V+1, ... in the
    order chosen, ``has_gt`` False, source ``synthesized``). nvsgrasp.coverage.choose_coverage picks
    ``num_novel`` of them (fewer only if there are fewer candidates) from ``renderer``'s depth at
    the real and the candidate poses.

    Args:
        poses: (V, 4, 4) T_scene←cam of the dataset's views, or a Scene.
        cfg: the views stage config.
        renderer: depth at given poses (nvsgrasp.coverage.DepthRenderer), in the pipeline the fitted
            splat's, at ``coverage_image_scale`` of its render size.

    Returns:
        (novel rows in the order chosen, the CoverageChoice: ``order`` indexes the candidates,
        ``gains`` the new voxels each added, ``seen_real`` the real views' voxels).

    Raises:
        ValueError: if ``renderer`` is None (names ``views.novel_strategy``).
    """
    if renderer is None:
        raise ValueError(
            "views.novel_strategy='coverage' chooses novel views from rendered depth: pass "
            "depth_renderer= (an nvsgrasp.coverage.DepthRenderer, in the pipeline the fitted splat's)"
        )
    poses = _as_poses(poses)
    V = len(poses)
    real = real_view_ids(V, cfg)
    if cfg.coverage_candidates == "dataset":
        cand_ids = eligible_novel_view_ids(poses, real, cfg)
        cand = poses[cand_ids]
    else:
        cand = synthesized_candidate_poses(poses[real], cfg)
    choice = choose_coverage(cand, poses[real], renderer, cfg.num_novel, cfg)
    if cfg.coverage_candidates == "dataset":
        rows = _frame(cand_ids[choice.order], "novel", cand[choice.order], True, "dataset")
    else:
        rows = _frame(V + np.arange(len(choice.order)), "novel", cand[choice.order], False, "synthesized")
    return rows, choice


def select_views(scene_or_poses, cfg: ViewsConfig, depth_renderer: DepthRenderer | None = None) -> pd.DataFrame:
    """The views table of a scene: M real views, then N novel ones (see the module docstring).

    Args:
        scene_or_poses: a :class:`~nvsgrasp.data.graspnet.Scene` or its (V, 4, 4) float64
            T_scene←cam poses of the dataset's views (``Scene.poses``).
        cfg: the views stage config.
        depth_renderer: depth at given poses (nvsgrasp.coverage.DepthRenderer); required by the
            ``coverage`` strategy when ``num_novel`` > 0, ignored by the others. Use
            :func:`coverage_views` for the greedy gains as well.

    Returns:
        DataFrame with columns view_id, kind, pose (list of 16 floats), has_gt, source.

    Raises:
        ValueError: if the poses are not (V, 4, 4), or ``coverage`` has no ``depth_renderer``.
    """
    poses = _as_poses(scene_or_poses)
    V = len(poses)
    real = real_views(poses, cfg)
    ids = real["view_id"].to_numpy()
    strategy = cfg.novel_strategy
    if strategy == "dataset":
        nid = novel_dataset_view_ids(poses, ids, cfg)
        novel = _frame(nid, "novel", poses[nid], True, "dataset")
    elif strategy == "random":
        nid = novel_random_view_ids(poses, ids, cfg)
        novel = _frame(nid, "novel", poses[nid], True, "dataset")
    elif strategy == "synthesized":
        synth = synthesized_poses(poses[ids], cfg)
        novel = _frame(V + np.arange(len(synth)), "novel", synth, False, "synthesized")
    elif strategy == "coverage":
        if cfg.num_novel == 0:
            return real
        novel = coverage_views(poses, cfg, depth_renderer)[0]
    else:
        raise ValueError(f"views.novel_strategy={strategy!r}: unknown (dataset, synthesized, random, coverage)")
    if len(novel) == 0:
        return real
    return pd.concat([real, novel], ignore_index=True)


def poses_from_column(column) -> np.ndarray:
    """(V, 4, 4) float64 poses from a ``pose`` column (16 floats per row, row-major)."""
    if len(column) == 0:
        return np.zeros((0, 4, 4))
    return np.stack([np.asarray(p, dtype=np.float64).reshape(4, 4) for p in column])
