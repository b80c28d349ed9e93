"""Parity metrics of Contact-GraspNet against the ground truth of the package's bundled samples.

The samples (``cgn_pytorch/scenes/*.npz``, converted by :mod:`nvsgrasp.detect.weights`) hold a
mean-centred world-frame cloud (z up, table in view) and ground-truth Panda grasp poses in the
un-centred world frame. The metric here is our own definition:

* **Pose distance** between a predicted and a ground-truth Panda grasp: the mean distance of five
  gripper points (hand base, both finger roots at z = 0.066 m, both finger tips at z = 0.1034 m,
  fingers at x = ±0.04 m, i.e. a fully open hand), taken in the better of the two finger
  pairings (a parallel-jaw grasp is symmetric under a half-turn about its approach axis).
* **Match**: a prediction is *close to the ground truth* if its pose distance to the nearest
  ground-truth grasp is below ``threshold_m`` (2 cm).

A random-rotation baseline (same hand positions, uniformly random orientations) scores near zero
on this metric, which is what makes it a test of the network's orientations.
"""

from __future__ import annotations

import numpy as np

from nvsgrasp.detect.contact_graspnet import GRIPPER_DEPTH_M
from nvsgrasp.geometry import quat_wxyz_to_matrix

__all__ = ["CONTROL_POINTS", "match_fraction", "pose_distance_to_set", "random_rotations", "table_height"]

#: (5, 3) gripper points in the Panda frame (x closing, z approach), metres; our own choice.
CONTROL_POINTS = np.array(
    [[0.0, 0.0, 0.0], [0.04, 0.0, 0.066], [-0.04, 0.0, 0.066], [0.04, 0.0, GRIPPER_DEPTH_M], [-0.04, 0.0, GRIPPER_DEPTH_M]]
)
_MIRROR = np.array([0, 2, 1, 4, 3])  # the same points after a half-turn about z


def _points(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.einsum("nij,kj->nki", R, CONTROL_POINTS) + t[:, None, :]  # (N, 5, 3)


def pose_distance_to_set(R: np.ndarray, t: np.ndarray, R_gt: np.ndarray, t_gt: np.ndarray, chunk: int = 64) -> np.ndarray:
    """Symmetric control-point distance of each grasp (R (N,3,3), t (N,3)) to its nearest ground truth.

    Duplicate ground-truth poses (the samples repeat each grasp for several contacts) are merged first.

    Returns:
        (N,) metres (inf if there is no ground truth).
    """
    if len(R_gt) == 0:
        return np.full(len(R), np.inf)
    flat = np.concatenate([np.asarray(R_gt, np.float64).reshape(-1, 9), np.asarray(t_gt, np.float64)], 1)
    _, first = np.unique(np.round(flat, 6), axis=0, return_index=True)
    P = _points(np.asarray(R, np.float64), np.asarray(t, np.float64))
    G = _points(np.asarray(R_gt, np.float64)[first], np.asarray(t_gt, np.float64)[first])
    Gm = G[:, _MIRROR]
    out = np.empty(len(P))
    for s in range(0, len(P), chunk):
        p = P[s : s + chunk, None]  # (n, 1, 5, 3)
        d1 = np.linalg.norm(p - G[None], axis=-1).mean(-1)
        d2 = np.linalg.norm(p - Gm[None], axis=-1).mean(-1)
        out[s : s + chunk] = np.minimum(d1, d2).min(1)
    return out


def match_fraction(R, t, R_gt, t_gt, threshold_m: float = 0.02, max_eval: int = 300, seed: int = 0) -> float:
    """Fraction of grasps whose :func:`pose_distance_to_set` is below ``threshold_m`` (nan if none).

    More than ``max_eval`` grasps are estimated on a seeded random subset of that size.
    """
    if len(R) == 0:
        return float("nan")
    if len(R) > max_eval:
        sub = np.random.default_rng(seed).choice(len(R), max_eval, replace=False)
        R, t = np.asarray(R)[sub], np.asarray(t)[sub]
    return float(np.mean(pose_distance_to_set(R, t, R_gt, t_gt) < threshold_m))


def table_height(points: np.ndarray, bin_m: float = 0.002) -> float:
    """z of the most populated horizontal slab of a z-up cloud (the table when it fills the view)."""
    z = np.asarray(points)[:, 2]
    edges = np.arange(z.min(), z.max() + 2 * bin_m, bin_m)
    hist, edges = np.histogram(z, edges)
    k = int(np.argmax(hist))
    return float(0.5 * (edges[k] + edges[k + 1]))


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    q = rng.normal(size=(n, 4))
    return quat_wxyz_to_matrix(q)
