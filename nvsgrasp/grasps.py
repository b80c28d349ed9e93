"""GraspSet: columnar 6-DoF parallel-jaw grasps in GraspNet-1Billion's 17-column convention.

Convention (docs/evaluate.md §1.1): columns score, width, height, depth, rotation (3x3 row-major),
translation, object_id. Rotation columns are the gripper axes in the frame of the set:
x = approach, y = jaw closing (width) direction, z = x × y (height). Translation is the grasp
centre; the finger tips reach ``translation + depth * approach``. All lengths in metres.

Besides the 17 columns, every grasp carries its provenance: the view it was detected in
(``view_id``), that view's kind (``real``, ``novel`` or ``oracle``: a dataset image at a novel
viewpoint, docs/evaluate.md, The real-view upper bound) and the detector's name. Column access
anywhere in nvsgrasp goes through this module, by name; the positional 17-column array exists
only at the graspnetAPI boundary (:meth:`GraspSet.to_graspnet_array`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from nvsgrasp.geometry import as_pose, invert, is_rotation

#: The 17 GraspNet columns, in their on-disk order (graspnetAPI's; docs/evaluate.md §1.1).
ROTATION_COLUMNS = [f"r{i}{j}" for i in range(3) for j in range(3)]
TRANSLATION_COLUMNS = ["tx", "ty", "tz"]
GRASPNET_COLUMNS = ["score", "width", "height", "depth", *ROTATION_COLUMNS, *TRANSLATION_COLUMNS, "object_id"]
#: Provenance columns that follow the 17 in every grasps table.
PROVENANCE_COLUMNS = ["view_id", "view_kind", "detector"]
#: What a grasp's view is: ``real`` (a render at a real viewpoint), ``novel`` (a render at a novel
#: viewpoint) or ``oracle`` (the dataset's own image at a novel viewpoint, where it has one).
VIEW_KINDS = ("real", "novel", "oracle")
#: The three grasp sets of the experiment, in report order: the real views' grasps, the novel views'
#: grasps, and both together (post-processing, evaluation and the report keep this order).
SETS: tuple[str, ...] = ("real", "nvs", "real+nvs")
#: The real-view upper bound's sets (docs/evaluate.md), after :data:`SETS` in report order: the
#: grasps detected on the dataset's images at the novel viewpoints, and those with the real views'.
ORACLE_SETS: tuple[str, ...] = ("oracle", "real+oracle")
#: The view kinds each set is made of (every set, oracle ones included; a set holds exactly these).
SET_VIEW_KINDS: dict[str, tuple[str, ...]] = {
    "real": ("real",),
    "nvs": ("novel",),
    "real+nvs": ("real", "novel"),
    "oracle": ("oracle",),
    "real+oracle": ("real", "oracle"),
}


def sets_for(oracle: bool) -> tuple[str, ...]:
    """The grasp sets of a run in report order: :data:`SETS`, followed by :data:`ORACLE_SETS` when ``oracle``.

    Example:
        >>> sets_for(False), sets_for(True)[3:]
        (('real', 'nvs', 'real+nvs'), ('oracle', 'real+oracle'))
    """
    return SETS + ORACLE_SETS if oracle else SETS


@dataclass(frozen=True, eq=False)
class GraspSet:
    """N grasps, one array per field, all in one frame (the scene frame unless stated otherwise).

    Attributes:
        score: (N,) float64, higher is better.
        width: (N,) float64 jaw opening, m.
        height: (N,) float64 finger height, m.
        depth: (N,) float64 finger-tip depth past the centre along the approach, m.
        rotation: (N, 3, 3) float64, columns = approach, closing, height axes.
        translation: (N, 3) float64 grasp centre, m.
        object_id: (N,) int64, 0-based object id or -1 if unknown.
        view_id: (N,) int64 view the grasp came from (-1 if none).
        view_kind: (N,) object array of "real" / "novel" / "oracle" (or "" if none).
        detector: (N,) object array of detector names.
    """

    score: np.ndarray
    width: np.ndarray
    height: np.ndarray
    depth: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    object_id: np.ndarray
    view_id: np.ndarray
    view_kind: np.ndarray
    detector: np.ndarray
    #: Extra per-grasp columns (e.g. ``set`` after post-processing); name -> (N,) array.
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    # ------------------------------------------------------------------ construction
    def __post_init__(self) -> None:
        n = len(self.score)
        shapes = {
            "width": (n,), "height": (n,), "depth": (n,), "rotation": (n, 3, 3),
            "translation": (n, 3), "object_id": (n,), "view_id": (n,), "view_kind": (n,), "detector": (n,),
        }
        for name, shape in shapes.items():
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"GraspSet.{name}: expected shape {shape}, got {arr.shape}")
        for name, arr in self.extra.items():
            if len(arr) != n:
                raise ValueError(f"GraspSet.extra[{name!r}]: expected {n} rows, got {len(arr)}")

    @classmethod
    def create(
        cls,
        rotation: np.ndarray,
        translation: np.ndarray,
        width: np.ndarray | float = 0.08,
        score: np.ndarray | float = 1.0,
        depth: np.ndarray | float = 0.02,
        height: np.ndarray | float = 0.02,
        object_id: np.ndarray | int = -1,
        view_id: np.ndarray | int = -1,
        view_kind: np.ndarray | str = "",
        detector: np.ndarray | str = "",
        extra: dict[str, np.ndarray] | None = None,
    ) -> GraspSet:
        """Build a set from arrays; scalars are broadcast to N = len(translation)."""
        rotation = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
        translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
        n = len(translation)
        if len(rotation) != n:
            raise ValueError(f"rotation has {len(rotation)} rows but translation has {n}")

        def col(v, dtype):
            a = np.asarray(v)
            if a.ndim == 0:
                a = np.full(n, v)
            return a.astype(dtype)

        return cls(
            score=col(score, np.float64), width=col(width, np.float64), height=col(height, np.float64),
            depth=col(depth, np.float64), rotation=rotation, translation=translation,
            object_id=col(object_id, np.int64), view_id=col(view_id, np.int64),
            view_kind=col(view_kind, object), detector=col(detector, object),
            extra={k: np.asarray(v) for k, v in (extra or {}).items()},
        )

    @classmethod
    def empty(cls) -> GraspSet:
        """A set with no grasps."""
        return cls.create(np.zeros((0, 3, 3)), np.zeros((0, 3)))

    @classmethod
    def from_graspnet_array(
        cls, array: np.ndarray, view_id: int = -1, view_kind: str = "", detector: str = ""
    ) -> GraspSet:
        """Read an (N, 17) GraspNet array (graspnetAPI's GraspGroup layout)."""
        a = np.asarray(array, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 17:
            raise ValueError(f"grasps must have 17 columns, got shape {a.shape}")
        return cls.create(
            rotation=a[:, 4:13].reshape(-1, 3, 3), translation=a[:, 13:16], width=a[:, 1], score=a[:, 0],
            depth=a[:, 3], height=a[:, 2], object_id=np.rint(a[:, 16]).astype(np.int64),
            view_id=view_id, view_kind=view_kind, detector=detector,
        )

    # ------------------------------------------------------------------ views of the data
    def __len__(self) -> int:
        return len(self.score)

    @property
    def approach(self) -> np.ndarray:
        """(N, 3) approach axes (rotation column 0)."""
        return self.rotation[:, :, 0]

    @property
    def closing(self) -> np.ndarray:
        """(N, 3) jaw-closing axes (rotation column 1)."""
        return self.rotation[:, :, 1]

    @property
    def tip_centers(self) -> np.ndarray:
        """(N, 3) centre of the closing line at the finger tips: translation + depth * approach."""
        return self.translation + self.depth[:, None] * self.approach

    def to_graspnet_array(self) -> np.ndarray:
        """(N, 17) float64 array in graspnetAPI's column order."""
        out = np.empty((len(self), 17))
        out[:, 0], out[:, 1], out[:, 2], out[:, 3] = self.score, self.width, self.height, self.depth
        out[:, 4:13] = self.rotation.reshape(-1, 9)
        out[:, 13:16] = self.translation
        out[:, 16] = self.object_id
        return out

    def to_frame(self) -> pd.DataFrame:
        """A flat table: the 17 GraspNet columns by name, provenance, then the extra columns."""
        data: dict[str, np.ndarray] = {
            "score": self.score, "width": self.width, "height": self.height, "depth": self.depth,
        }
        rot = self.rotation.reshape(-1, 9)
        for k, name in enumerate(ROTATION_COLUMNS):
            data[name] = rot[:, k]
        for k, name in enumerate(TRANSLATION_COLUMNS):
            data[name] = self.translation[:, k]
        data["object_id"] = self.object_id
        data["view_id"] = self.view_id
        data["view_kind"] = self.view_kind.astype(str)
        data["detector"] = self.detector.astype(str)
        for k, v in self.extra.items():
            data[k] = v
        return pd.DataFrame(data)

    @classmethod
    def from_frame(cls, df: pd.DataFrame, source: str = "table") -> GraspSet:
        """Inverse of :meth:`to_frame`; ``source`` names the table in error messages."""
        missing = [c for c in GRASPNET_COLUMNS + PROVENANCE_COLUMNS if c not in df.columns]
        if missing:
            raise ValueError(f"{source}: missing column(s) {missing}")
        known = set(GRASPNET_COLUMNS + PROVENANCE_COLUMNS)
        extra = {c: df[c].to_numpy() for c in df.columns if c not in known}
        return cls.create(
            rotation=df[ROTATION_COLUMNS].to_numpy(np.float64).reshape(-1, 3, 3),
            translation=df[TRANSLATION_COLUMNS].to_numpy(np.float64),
            width=df["width"].to_numpy(np.float64), score=df["score"].to_numpy(np.float64),
            depth=df["depth"].to_numpy(np.float64), height=df["height"].to_numpy(np.float64),
            object_id=df["object_id"].to_numpy(np.int64), view_id=df["view_id"].to_numpy(np.int64),
            view_kind=df["view_kind"].to_numpy(object), detector=df["detector"].to_numpy(object),
            extra=extra,
        )

    # ------------------------------------------------------------------ operations
    def subset(self, index: np.ndarray | Sequence[int]) -> GraspSet:
        """Rows selected by an integer index array or a boolean mask, in that order."""
        idx = np.asarray(index)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        return GraspSet(
            score=self.score[idx], width=self.width[idx], height=self.height[idx], depth=self.depth[idx],
            rotation=self.rotation[idx], translation=self.translation[idx], object_id=self.object_id[idx],
            view_id=self.view_id[idx], view_kind=self.view_kind[idx], detector=self.detector[idx],
            extra={k: v[idx] for k, v in self.extra.items()},
        )

    def sorted_by_score(self) -> GraspSet:
        """Rows in descending score order (stable, so ties keep their input order)."""
        return self.subset(np.argsort(-self.score, kind="stable"))

    def with_extra(self, **columns: np.ndarray | object) -> GraspSet:
        """A copy with extra columns added or replaced (scalars are broadcast)."""
        extra = dict(self.extra)
        for k, v in columns.items():
            a = np.asarray(v)
            extra[k] = np.full(len(self), v, dtype=object if isinstance(v, str) else None) if a.ndim == 0 else a
        return GraspSet(**{**self._fields(), "extra": extra})

    def transformed(self, T: np.ndarray) -> GraspSet:
        """The same grasps expressed in another frame: ``T`` (4, 4) maps this set's frame to the new one."""
        T = np.asarray(T, dtype=np.float64)
        R = T[:3, :3]
        return GraspSet(
            **{
                **self._fields(),
                "rotation": np.einsum("ij,njk->nik", R, self.rotation),
                "translation": self.translation @ R.T + T[:3, 3],
            }
        )

    def validate(self, max_width_m: float = 0.1) -> None:
        """Raise ValueError if any rotation is not a rotation or a width is outside [0, max_width_m]."""
        if len(self) == 0:
            return
        ok = is_rotation(self.rotation, atol=1e-4)
        if not np.all(ok):
            raise ValueError(f"{int((~ok).sum())} grasp rotation(s) are not orthonormal with det +1")
        bad = (self.width < 0) | (self.width > max_width_m + 1e-9) | ~np.isfinite(self.width)
        if np.any(bad):
            raise ValueError(f"{int(bad.sum())} grasp width(s) outside [0, {max_width_m}] m")
        if not np.all(np.isfinite(self.translation)) or not np.all(np.isfinite(self.score)):
            raise ValueError("non-finite grasp translation or score")

    def _fields(self) -> dict:
        return {
            "score": self.score, "width": self.width, "height": self.height, "depth": self.depth,
            "rotation": self.rotation, "translation": self.translation, "object_id": self.object_id,
            "view_id": self.view_id, "view_kind": self.view_kind, "detector": self.detector,
            "extra": self.extra,
        }


def concat(sets: Iterable[GraspSet]) -> GraspSet:
    """Concatenate grasp sets, keeping every row's provenance; extra columns must match."""
    sets = list(sets)
    if not sets:
        return GraspSet.empty()
    keys = set(sets[0].extra)
    for s in sets[1:]:
        if set(s.extra) != keys:
            raise ValueError(f"cannot concat grasp sets with different extra columns: {sorted(keys)} vs {sorted(s.extra)}")
    return GraspSet(
        score=np.concatenate([s.score for s in sets]),
        width=np.concatenate([s.width for s in sets]),
        height=np.concatenate([s.height for s in sets]),
        depth=np.concatenate([s.depth for s in sets]),
        rotation=np.concatenate([s.rotation for s in sets]),
        translation=np.concatenate([s.translation for s in sets]),
        object_id=np.concatenate([s.object_id for s in sets]),
        view_id=np.concatenate([s.view_id for s in sets]),
        view_kind=np.concatenate([s.view_kind for s in sets]),
        detector=np.concatenate([s.detector for s in sets]),
        extra={k: np.concatenate([s.extra[k] for s in sets]) for k in keys},
    )


def to_graspnet_dumps(grasps: GraspSet, poses: Mapping[int, np.ndarray] | np.ndarray) -> dict[int, np.ndarray]:
    """Split scene-frame grasps by view into graspnetAPI dump arrays, each in its view's camera frame.

    graspnetAPI's evaluation reads one ``(N, 17)`` float array per view, in that view's camera
    frame (docs/evaluate.md §1.1); this returns those arrays so that a caller can save them (as
    ``scene_%04d/<camera>/%04d.npy``) and run graspnetAPI's own evaluation on our grasps. A
    post-processed set carries a ``set`` column in which one grasp may appear several times:
    select one set (e.g. with :func:`nvsgrasp.postprocess.split_sets` or a mask) before exporting.

    Args:
        grasps: grasps in the scene frame with their ``view_id`` provenance.
        poses: T_scene_cam per view id, either a mapping ``view_id -> (4, 4)`` or a
            ``(V, 4, 4)`` array indexed by view id (e.g. ``Scene.poses``).

    Returns:
        ``{view_id: (N_v, 17) float64}`` in ascending view-id order; rows keep their input order.

    Raises:
        ValueError: a grasp has no view (``view_id`` < 0) or its view has no pose in ``poses``.
    """
    if len(grasps) and np.any(grasps.view_id < 0):
        n_bad = int((grasps.view_id < 0).sum())
        raise ValueError(f"grasps: {n_bad} grasp(s) have no view (view_id < 0); cannot place them in a camera frame")
    if isinstance(poses, np.ndarray):
        arr = np.asarray(poses, dtype=np.float64)
        if arr.ndim != 3 or arr.shape[1:] != (4, 4):
            raise ValueError(f"poses: expected a (V, 4, 4) array or a mapping view_id -> (4, 4), got shape {arr.shape}")
        lookup = {i: arr[i] for i in range(len(arr))}
    else:
        lookup = dict(poses)
    out: dict[int, np.ndarray] = {}
    for view in np.unique(grasps.view_id):
        v = int(view)
        if v not in lookup:
            raise ValueError(f"poses: no pose for view_id {v} (have {len(lookup)} view(s))")
        T_scene_cam = as_pose(lookup[v], name=f"poses[{v}]")
        out[v] = grasps.subset(grasps.view_id == view).transformed(invert(T_scene_cam)).to_graspnet_array()
    return out
