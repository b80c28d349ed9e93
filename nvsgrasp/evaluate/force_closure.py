"""Two-contact force closure under Coulomb friction (Dex-Net's fast antipodal test, docs/evaluate.md §3).

.. note::
    Dex-Net (``quality.PointGraspMetrics3D.force_closure``, "fast force closure test, Nguyen 1988"),
    as graspnetAPI uses it: for contact i with v = p_other - p_i, the angle between the contact
    line and the normal is α_i = arccos(|n_i · v| / (|n_i| |v|)) (absolute value, so the normals'
    orientation does not matter); the pair is force-closed at friction μ iff α_1 ≤ arctan μ and
    α_2 ≤ arctan μ. Coincident contacts are not force-closed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["FCResult", "contact_angles", "force_closure"]


@dataclass(frozen=True)
class FCResult:
    """Force closure of N contact pairs over a μ list.

    Attributes:
        mu: (M,) float64 the friction coefficients tested, ascending.
        fc_at: (N, M) bool force-closed at each μ.
        fc: (N,) bool force-closed at some μ of the list.
        min_mu: (N,) float64 the smallest μ of the list at which the pair is force-closed (NaN if none).
        angles: (N, 2) float64 α_1, α_2 in radians (NaN where the pair is invalid).
        valid: (N,) bool the pair had two distinct contacts with normals.
    """

    mu: np.ndarray
    fc_at: np.ndarray
    fc: np.ndarray
    min_mu: np.ndarray
    angles: np.ndarray
    valid: np.ndarray


def contact_angles(p1: np.ndarray, n1: np.ndarray, p2: np.ndarray, n2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (N, 2) rad between the contact line and each contact's normal (absolute value), and validity (N,).

    Args:
        p1, p2: (N, 3) contact points, m. n1, n2: (N, 3) normals (any length > 0, any orientation).
    """
    p1, n1, p2, n2 = (np.asarray(x, dtype=np.float64) for x in (p1, n1, p2, n2))
    v = p2 - p1
    lv = np.linalg.norm(v, axis=1)
    l1 = np.linalg.norm(n1, axis=1)
    l2 = np.linalg.norm(n2, axis=1)
    valid = np.isfinite(lv) & (lv > 0) & np.isfinite(l1) & (l1 > 0) & np.isfinite(l2) & (l2 > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        c1 = np.abs(np.einsum("ij,ij->i", n1, v)) / (l1 * lv)
        c2 = np.abs(np.einsum("ij,ij->i", n2, -v)) / (l2 * lv)
    angles = np.arccos(np.clip(np.stack([c1, c2], axis=1), 0.0, 1.0))
    angles[~valid] = np.nan
    return angles, valid


def force_closure(
    p1: np.ndarray,
    n1: np.ndarray,
    p2: np.ndarray,
    n2: np.ndarray,
    friction_coefficients: Sequence[float],
    valid: np.ndarray | None = None,
) -> FCResult:
    """Force closure of contact pairs at every μ of a list (module note).

    Args:
        p1, p2: (N, 3) float64 contact points, m (any common frame).
        n1, n2: (N, 3) float64 contact normals.
        friction_coefficients: μ values (> 0), any order.
        valid: optional (N,) bool; pairs where it is False (e.g. a jaw found nothing, or the two
            contacts lie on different objects) are not force-closed.

    Returns:
        :class:`FCResult`.

    Example:
        >>> p1, p2 = np.array([[0., -0.02, 0.]]), np.array([[0., 0.02, 0.]])
        >>> n1, n2 = np.array([[0., -1., 0.]]), np.array([[0., 1., 0.]])
        >>> bool(force_closure(p1, n1, p2, n2, [0.2]).fc[0])
        True
    """
    mu = np.sort(np.asarray(friction_coefficients, dtype=np.float64).reshape(-1))
    if mu.size == 0 or np.any(~np.isfinite(mu)) or np.any(mu <= 0):
        raise ValueError(f"friction_coefficients: need at least one finite value > 0, got {mu.tolist()}")
    angles, ok = contact_angles(p1, n1, p2, n2)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        if valid.shape != ok.shape:
            raise ValueError(f"valid: expected shape {ok.shape}, got {valid.shape}")
        ok = ok & valid
    worst = np.where(ok, np.nanmax(np.where(ok[:, None], angles, 0.0), axis=1), np.inf)
    fc_at = worst[:, None] <= np.arctan(mu)[None, :]
    fc = fc_at.any(axis=1)
    first = np.argmax(fc_at, axis=1)
    min_mu = np.where(fc, mu[first], np.nan)
    return FCResult(mu=mu, fc_at=fc_at, fc=fc, min_mu=min_mu, angles=angles, valid=ok)
