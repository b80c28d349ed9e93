"""Real and novel view selection (docs/architecture.md, "The paper's settings", 'select views').

The paper's setting is an eye-in-hand camera that moves little: M real views close together on
the dataset's 256-view sweep, and N novel viewpoints near them with similar orientation.

* Real views: ``num_real`` dataset views centred on ``real_center``, ``real_spacing`` sweep steps
  apart (consecutive view ids of GraspNet-1Billion and of the synthetic twin are neighbouring
  camera positions).
* Novel views, strategy ``dataset``: among the remaining dataset views whose optical axis lies
  within ``novel_max_angle_deg`` of some real view's axis, the ``num_novel`` whose camera centres
  are nearest to a real camera centre (ties broken by view id). Each has a ground-truth image, so
  renders can be scored.
* Novel views, strategy ``synthesized``: new poses that do not exist in the dataset. Half lie
  between consecutive real views (poses interpolated along the real trajectory), the rest around
  them (the real cameras rotated about the vertical axis through the look-at point and tilted in
  elevation by up to ``synth_spread_deg``), all looking at the point the real views look at. They
  get view ids ``num_views, num_views + 1, ...`` and no ground truth.

The result is the views table of docs/formats.md: ``view_id`` (int64), ``kind`` (``real``/``novel``),
``pose`` (16 floats, T_scene←cam row-major), ``has_gt`` (bool), ``source``
(``dataset``/``synthesized``). Real views come first, then novel views.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from nvsgrasp.config import ViewsConfig
from nvsgrasp.geometry import look_at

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


def novel_dataset_view_ids(poses: np.ndarray, real_ids: np.ndarray, cfg: ViewsConfig) -> np.ndarray:
    """The N dataset views nearest the real ones with an optical axis within ``novel_max_angle_deg``.

    Args:
        poses: (V, 4, 4) T_scene←cam of every dataset view.
        real_ids: (M,) real view ids.

    Returns:
        (n,) view ids, n = min(N, number of eligible views), nearest first.
    """
    V = len(poses)
    centres = poses[:, :3, 3]
    axes = poses[:, :3, 2]
    candidates = np.setdiff1d(np.arange(V), real_ids)
    ang = _axis_angles_deg(axes[candidates], axes[real_ids])  # (C, M)
    dist = np.linalg.norm(centres[candidates, None, :] - centres[None, real_ids, :], axis=-1)  # (C, M)
    eligible = (ang <= cfg.novel_max_angle_deg).any(axis=1)
    nearest = dist.min(axis=1)
    cand, near = candidates[eligible], nearest[eligible]
    order = np.lexsort((cand, near))
    return cand[order][: cfg.num_novel]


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
    spread = np.radians(cfg.synth_spread_deg)
    while len(out) < n:
        base = centres[rng.integers(len(centres))] - target
        dazi, delev = rng.uniform(-spread, spread, size=2)
        r = np.linalg.norm(base)
        azi = np.arctan2(base[1], base[0]) + dazi
        elev = np.clip(np.arcsin(np.clip(base[2] / r, -1, 1)) + delev, np.radians(5), np.radians(89))
        eye = target + r * np.array([np.cos(elev) * np.cos(azi), np.cos(elev) * np.sin(azi), np.sin(elev)])
        out.append(look_at(eye, target))
    return np.stack(out)


def select_views(scene_or_poses, cfg: ViewsConfig) -> pd.DataFrame:
    """The views table of a scene: M real views, then N novel ones (see the module docstring).

    Args:
        scene_or_poses: a :class:`~nvsgrasp.data.graspnet.Scene` or its (V, 4, 4) float64
            T_scene←cam poses of the dataset's views (``Scene.poses``).
        cfg: the views stage config.

    Returns:
        DataFrame with columns view_id, kind, pose (list of 16 floats), has_gt, source.
    """
    poses = np.asarray(getattr(scene_or_poses, "poses", scene_or_poses), dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses: expected shape (V, 4, 4), got {poses.shape}")
    V = len(poses)
    real = real_view_ids(V, cfg)
    rows = [(int(i), "real", poses[i], True, "dataset") for i in real]
    if cfg.novel_strategy == "dataset":
        novel = novel_dataset_view_ids(poses, real, cfg)
        rows += [(int(i), "novel", poses[i], True, "dataset") for i in novel]
    else:
        synth = synthesized_poses(poses[real], cfg)
        rows += [(V + k, "novel", T, False, "synthesized") for k, T in enumerate(synth)]
    return pd.DataFrame(
        {
            "view_id": np.array([r[0] for r in rows], dtype=np.int64),
            "kind": [r[1] for r in rows],
            "pose": [np.asarray(r[2], dtype=np.float64).reshape(16).tolist() for r in rows],
            "has_gt": np.array([r[3] for r in rows], dtype=bool),
            "source": [r[4] for r in rows],
        }
    )


def poses_from_column(column) -> np.ndarray:
    """(V, 4, 4) float64 poses from a ``pose`` column (16 floats per row, row-major)."""
    if len(column) == 0:
        return np.zeros((0, 4, 4))
    return np.stack([np.asarray(p, dtype=np.float64).reshape(4, 4) for p in column])
