"""Owner object of every grasp, so that each grasp counts for exactly one object in coverage."""

from __future__ import annotations

import numpy as np

from nvsgrasp.evaluate.contacts import JawContacts
from nvsgrasp.evaluate.scene import MeshIndex

__all__ = ["assign_owners"]


def assign_owners(contacts: JawContacts, translation: np.ndarray, index: MeshIndex) -> np.ndarray:
    """Owner object id (N,) int64 of N grasps.

    The object both jaws touch when they touch the same one; otherwise the object whose surface
    is nearest the grasp translation (graspnetAPI's rule, docs/evaluate.md §3, which uses the nearest of
    its 8 mm-downsampled model points; we use the exact closest point on the mesh surfaces).

    Args:
        contacts: jaw contacts of the grasps.
        translation: (N, 3) grasp centres, scene frame, m.
        index: the scene's meshes.
    """
    owner = np.where(contacts.same_object, contacts.object_id[:, 0], -1).astype(np.int64)
    rest = np.flatnonzero(owner < 0)
    if len(rest):
        k, _ = index.nearest_object(np.asarray(translation, dtype=np.float64)[rest])
        owner[rest] = index.object_ids[np.maximum(k, 0)]
    return owner
