"""Force-closure, collision and coverage evaluation of grasps against the object meshes at their true poses.

Pipeline per scene (docs/evaluate.md):

1. widths clipped to [0, ``max_width_m``] (graspnetAPI);
2. jaw contacts by ray casting against all objects (:mod:`.contacts`);
3. force closure at every μ of the list, both contacts on the same object (:mod:`.force_closure`);
4. owner object of every grasp (:mod:`.assign`);
5. gripper collision with the objects and the table (:mod:`.collision`, python-fcl);
6. a per-grasp table and a per-set summary with coverage (:mod:`.coverage`).

``evaluate.mode = graspnetapi`` replaces steps 2-5 with graspnetAPI's reading (:mod:`.graspnetapi`):
owner by the nearest model point, jaws closed on the owner only, point collision and the "empty"
test, score −1 for colliding or empty grasps; same table columns.

Example:
    >>> from nvsgrasp.evaluate import SceneMesh, evaluate_grasps          # doctest: +SKIP
    >>> result = evaluate_grasps(post_grasps, meshes, EvaluateConfig())  # doctest: +SKIP
    >>> result.summary[["set", "n_fc", "coverage"]]                      # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from nvsgrasp.evaluate import graspnetapi
from nvsgrasp.evaluate.assign import assign_owners
from nvsgrasp.evaluate.collision import CollisionResult, gripper_boxes, gripper_collision, obb_overlaps_aabb
from nvsgrasp.evaluate.contacts import JawContacts, close_jaws, contact_columns
from nvsgrasp.evaluate.coverage import SUMMARY_COLUMNS, summarize
from nvsgrasp.evaluate.force_closure import FCResult, contact_angles, force_closure
from nvsgrasp.evaluate.scene import MeshIndex, SceneMesh, scene_meshes
from nvsgrasp.geometry import is_rotation
from nvsgrasp.grasps import SETS, GraspSet, sets_for

if TYPE_CHECKING:  # annotations only: storage's codecs import the summary columns without pydantic's models
    from nvsgrasp.config import EvaluateConfig

__all__ = [
    "SUMMARY_COLUMNS",
    "TABLE_COLUMNS",
    "CollisionResult",
    "EvalResult",
    "FCResult",
    "JawContacts",
    "MeshIndex",
    "SceneMesh",
    "assign_owners",
    "close_jaws",
    "contact_angles",
    "evaluate_grasps",
    "force_closure",
    "graspnetapi",
    "gripper_boxes",
    "gripper_collision",
    "obb_overlaps_aabb",
    "scene_meshes",
    "summarize",
]

#: Columns of :attr:`EvalResult.table`, in order (docs/evaluate.md describes each).
TABLE_COLUMNS = [
    "set", "owner_object_id", "min_mu", "fc", "collision", "fc_collision_free", "contacts_found",
    "contacts_same_object",
    "contact1_x", "contact1_y", "contact1_z", "normal1_x", "normal1_y", "normal1_z", "contact1_object_id",
    "contact2_x", "contact2_y", "contact2_z", "normal2_x", "normal2_y", "normal2_z", "contact2_object_id",
    "angle1_deg", "angle2_deg", "collision_table", "collision_object", "empty_grasp",
]


@dataclass(frozen=True)
class EvalResult:
    """Evaluation of one post-processed grasp set of a scene.

    Attributes:
        table: one row per input grasp, same order, columns :data:`TABLE_COLUMNS`.
        summary: one row per set of the ``sets`` evaluated (``real``, ``nvs``, ``real+nvs`` first, then
            ``oracle``, ``real+oracle`` when asked for), empty ones included, columns
            :data:`~nvsgrasp.evaluate.coverage.SUMMARY_COLUMNS`.
    """

    table: pd.DataFrame
    summary: pd.DataFrame


def _check_grasps(grasps: GraspSet) -> np.ndarray:
    if "set" not in grasps.extra:
        raise ValueError("grasps: missing the 'set' column (evaluate post-processed grasps, see nvsgrasp.postprocess)")
    if len(grasps) == 0:
        return np.zeros(0, dtype=object)
    ok = is_rotation(grasps.rotation, atol=1e-4)
    if not np.all(ok):
        raise ValueError(f"grasps.rotation: {int((~ok).sum())} matrix(es) are not rotations (orthonormal, det +1)")
    for name in ("translation", "width", "depth"):
        if not np.all(np.isfinite(getattr(grasps, name))):
            raise ValueError(f"grasps.{name}: contains non-finite values")
    return grasps.extra["set"].astype(str)


def _strict_poses(g: GraspSet, width: np.ndarray, index: MeshIndex, cfg: EvaluateConfig) -> dict[str, object]:
    """Strict-mode columns (all of TABLE_COLUMNS but ``set``), one row per grasp of ``g``."""
    n = len(g)
    contacts = close_jaws(g.tip_centers, g.closing, width, index)
    fc = force_closure(
        contacts.point[:, 0], contacts.normal[:, 0], contacts.point[:, 1], contacts.normal[:, 1],
        cfg.friction_coefficients, valid=contacts.same_object,
    )
    owner = assign_owners(contacts, g.translation, index)
    if cfg.check_collision:
        col = gripper_collision(g.rotation, g.translation, width, g.depth, index, cfg)
        collision = pd.array(col.collision, dtype="boolean")
        col_table = pd.array(col.with_table, dtype="boolean")
        col_object = pd.array(col.with_object, dtype="boolean")
        fc_free = pd.array(fc.fc & ~col.collision, dtype="boolean")
    else:
        collision = col_table = col_object = fc_free = pd.array([pd.NA] * n, dtype="boolean")
    data: dict[str, object] = {
        "owner_object_id": owner,
        "min_mu": fc.min_mu,
        "fc": fc.fc,
        "collision": collision,
        "fc_collision_free": fc_free,
        "contacts_found": contacts.both_found,
        "contacts_same_object": contacts.same_object,
    }
    data.update(contact_columns(contacts, fc.angles))
    data["collision_table"] = col_table
    data["collision_object"] = col_object
    data["empty_grasp"] = pd.array([pd.NA] * n, dtype="boolean")  # graspnetapi mode's test only
    return data


def evaluate_grasps(
    grasps: GraspSet, objects: Sequence[SceneMesh], cfg: EvaluateConfig, sets: Sequence[str] | None = None
) -> EvalResult:
    """Evaluate every grasp of a scene: contacts, force closure, owner, collision; then per-set coverage.

    ``cfg.mode`` picks the reading: ``strict`` (the steps of docs/evaluate.md §3) or ``graspnetapi``
    (graspnetAPI's, :mod:`.graspnetapi`, docs/evaluate.md §3.3); both give the same table columns.

    Args:
        grasps: N grasps in the scene frame with an ``extra['set']`` column (post-processing output).
        objects: every object of the scene at its true pose (at least one).
        cfg: mode, μ lists, width clip, gripper and table dimensions.
        sets: the sets the summary has a row for, in order, each even when it has no grasps (zeros);
            None = :data:`~nvsgrasp.grasps.SETS`. Pass ``sets_for(True)`` for grasps post-processed
            with ``oracle=True``, so that an empty G_oracle still gets its row. A set found in the
            grasps but not listed gets a row after them.

    Returns:
        :class:`EvalResult` with the per-grasp table (same order as ``grasps``) and the summary.

    Raises:
        ValueError: no ``set`` column, bad rotations or non-finite values, no objects, duplicate ids,
            unknown mode, an unknown or repeated set name in ``sets``.
    """
    if cfg.mode not in ("strict", "graspnetapi"):
        raise ValueError(f"evaluate.mode: expected 'strict' or 'graspnetapi', got {cfg.mode!r}")
    sets = SETS if sets is None else tuple(sets)
    unknown = [s for s in sets if s not in sets_for(True)]
    if unknown or len(set(sets)) != len(sets):
        raise ValueError(f"sets: expected distinct names among {list(sets_for(True))}, got {list(sets)}")
    set_col = _check_grasps(grasps)
    index = MeshIndex(objects)
    # The same grasp appears once per set it belongs to (real+nvs repeats real and nvs): evaluate
    # each distinct gripper pose (rotation, translation, clipped width, depth) once, then expand.
    width_all = np.clip(grasps.width, 0.0, cfg.max_width_m)
    key = np.concatenate(
        [grasps.rotation.reshape(-1, 9), grasps.translation, width_all[:, None], grasps.depth[:, None]], axis=1
    )
    key, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    g = grasps.subset(first)
    width = width_all[first]
    poses = _strict_poses if cfg.mode == "strict" else graspnetapi.evaluate_poses
    cols = poses(g, width, index, cfg)
    data: dict[str, object] = {"set": set_col}
    for name in TABLE_COLUMNS[1:]:
        data[name] = cols[name][inverse]
    table = pd.DataFrame(data, columns=TABLE_COLUMNS)
    summary = summarize(table, index.object_ids.tolist(), sets, view_kind=grasps.view_kind)
    return EvalResult(table=table, summary=summary)
