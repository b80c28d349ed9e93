"""Jaw contacts by ray casting: close the two jaws of every grasp onto the object meshes.

Follows graspnetAPI's conversion to a Dex-Net grasp (docs/evaluate.md §3): the closing line passes
through the finger-tip centre ``c = translation + depth * approach`` along the closing axis ``a``
(rotation column 1); jaw 1 starts at ``c - (w/2) a`` and travels along ``+a`` to ``c``, jaw 2
starts at ``c + (w/2) a`` and travels along ``-a`` to ``c``. A jaw's contact is the first mesh
surface it meets on that way (entering or leaving an object, as Dex-Net's SDF march accepts the
first zero crossing). Unlike Dex-Net, which marches the SDF of the one object the grasp was
assigned to, we cast against every object of the scene at once, so a jaw that meets a
neighbouring object first touches that object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nvsgrasp.evaluate.scene import MeshIndex

__all__ = ["JawContacts", "close_jaws", "contact_columns"]


@dataclass(frozen=True)
class JawContacts:
    """Where the two jaws of N grasps touch the scene (jaw 0 travels +closing, jaw 1 travels -closing).

    Attributes:
        found: (N, 2) bool, the jaw met a surface before reaching the centre.
        point: (N, 2, 3) float64 contact points, scene frame, m (NaN where not found).
        normal: (N, 2, 3) float64 unit surface normals there, oriented against the jaw's travel
            (Dex-Net's convention: outward when the jaw enters the object); NaN where not found.
        object_id: (N, 2) int64 object the contact lies on (-1 where not found).
    """

    found: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    object_id: np.ndarray

    @property
    def both_found(self) -> np.ndarray:
        """(N,) bool: both jaws found a contact."""
        return self.found.all(axis=1)

    @property
    def same_object(self) -> np.ndarray:
        """(N,) bool: both jaws found a contact on the same object."""
        return self.both_found & (self.object_id[:, 0] == self.object_id[:, 1])


def close_jaws(tip_centers: np.ndarray, closing: np.ndarray, width: np.ndarray, index: MeshIndex) -> JawContacts:
    """Close both jaws of N grasps by ray casting against all objects.

    Args:
        tip_centers: (N, 3) float64 closing-line centres (translation + depth * approach), scene frame, m.
        closing: (N, 3) float64 closing axes (normalised here).
        width: (N,) float64 jaw opening, m (already clipped by the caller).
        index: the scene's meshes.

    Returns:
        The contacts of both jaws.
    """
    c = np.asarray(tip_centers, dtype=np.float64)
    n = len(c)
    a = np.asarray(closing, dtype=np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    half = 0.5 * np.asarray(width, dtype=np.float64)
    # Rays (2N): jaw 0 from c - half a along +a, jaw 1 from c + half a along -a.
    dirs = np.concatenate([a, -a])
    origins = np.concatenate([c - half[:, None] * a, c + half[:, None] * a])
    t, idx, nrm = index.cast(origins, dirs)
    reach = np.concatenate([half, half])
    found = np.isfinite(t) & (t <= reach) & (idx >= 0) & (reach > 0)
    point = origins + np.where(found, t, np.nan)[:, None] * dirs
    flip = np.einsum("ij,ij->i", nrm, dirs) > 0
    nrm = np.where(flip[:, None], -nrm, nrm)
    nrm[~found] = np.nan
    oid = np.where(found, index.object_ids[np.maximum(idx, 0)], -1)
    return JawContacts(
        found=found.reshape(2, n).T.copy(),
        point=point.reshape(2, n, 3).transpose(1, 0, 2).copy(),
        normal=nrm.reshape(2, n, 3).transpose(1, 0, 2).copy(),
        object_id=oid.reshape(2, n).T.copy(),
    )


def contact_columns(contacts: JawContacts, angles_rad: np.ndarray) -> dict[str, np.ndarray]:
    """The evaluation table's per-jaw columns (``contact{1,2}_{x,y,z}``, ``normal{1,2}_{x,y,z}``,
    ``contact{1,2}_object_id``, then ``angle1_deg``, ``angle2_deg``) from the contacts and their (N, 2)
    friction-cone angles in radians; both evaluation modes write them the same way."""
    data: dict[str, np.ndarray] = {}
    for jaw in (0, 1):
        k = jaw + 1
        for a, axis in enumerate("xyz"):
            data[f"contact{k}_{axis}"] = contacts.point[:, jaw, a]
        for a, axis in enumerate("xyz"):
            data[f"normal{k}_{axis}"] = contacts.normal[:, jaw, a]
        data[f"contact{k}_object_id"] = contacts.object_id[:, jaw]
    angles = np.degrees(angles_rad)
    data["angle1_deg"] = angles[:, 0]
    data["angle2_deg"] = angles[:, 1]
    return data
