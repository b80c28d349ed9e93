"""Payload codecs: Parquet for tables (pyarrow), NPZ for arrays (numpy), one pair per payload kind.

Every payload written here opens with plain pandas / pyarrow / numpy, without nvsgrasp
(``pd.read_parquet(path)``, ``np.load(path)``); docs/formats.md lists every file, column, dtype and
unit. Decoders check the columns / arrays a payload must have and raise
:class:`storage.store.ArtifactError` naming the file and what is missing.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa

from nvsgrasp.evaluate.coverage import SUMMARY_COLUMNS
from nvsgrasp.grasps import GRASPNET_COLUMNS, PROVENANCE_COLUMNS, GraspSet
from nvsgrasp.splat.columns import METRIC_COLUMNS
from nvsgrasp.views import VIEW_COLUMNS, poses_from_column
from storage.store import ArtifactError, ArtifactRef, ArtifactStore

# Required columns per table payload (docs/formats.md); extra columns are allowed. The views table's
# (VIEW_COLUMNS), the render metrics' and the eval summary's (SUMMARY_COLUMNS) are defined once, in nvsgrasp.
OBJECTS_COLUMNS = ["object_id", "name", "mesh_path", "pose"]
METRICS_COLUMNS = ["view_id", "kind", *METRIC_COLUMNS]
EVAL_COLUMNS = ["set", "owner_object_id", "min_mu", "fc", "collision", "fc_collision_free"]
GRASP_COLUMNS = [*GRASPNET_COLUMNS, *PROVENANCE_COLUMNS]

# File names of the payloads (docs/formats.md).
SCENE_NPZ, OBJECTS_PARQUET = "scene.npz", "objects.parquet"
VIEWS_PARQUET = "views.parquet"
SPLAT_NPZ = "splat.npz"
RENDER_NPZ, METRICS_PARQUET = "render.npz", "metrics.parquet"
GRASPS_PARQUET = "grasps.parquet"
EVAL_PARQUET, SUMMARY_PARQUET = "eval.parquet", "summary.parquet"

_PARAM, _HISTORY = "param__", "history__"


# ---------------------------------------------------------------------- generic
def encode_table(df: pd.DataFrame) -> bytes:
    """A DataFrame as Parquet bytes (pyarrow, no index)."""
    buf = io.BytesIO()
    df.reset_index(drop=True).to_parquet(buf, engine="pyarrow", index=False)
    return buf.getvalue()


def _arrow_owned(data: bytes) -> pa.Buffer:
    """A copy of ``data`` in memory of Arrow's own pool (no Python object behind it)."""
    buf = pa.allocate_buffer(len(data))
    np.frombuffer(buf, dtype=np.uint8)[:] = np.frombuffer(data, dtype=np.uint8)
    return buf


def decode_table(data: bytes, source: str, required: list[str] | None = None) -> pd.DataFrame:
    """Parquet bytes as a DataFrame; ``source`` (the file) names it in errors."""
    try:
        # The bytes copied into a buffer that Arrow owns, read with pyarrow's own reader: a pyarrow
        # thread that releases anything wrapping a Python object (an io.BytesIO, or a buffer over the
        # Python bytes themselves) needs the GIL, and while the interpreter exits it cannot have it, so
        # the process aborts (tests/storage/test_store_parquet_exit.py).
        df = pd.read_parquet(pa.BufferReader(_arrow_owned(data)), engine="pyarrow")
    except Exception as exc:  # noqa: BLE001 (pyarrow raises ArrowInvalid, OSError, ... for broken files)
        raise ArtifactError(f"{source}: not a readable Parquet file ({exc})") from None
    missing = [c for c in (required or []) if c not in df.columns]
    if missing:
        raise ArtifactError(f"{source}: missing column(s) {missing}")
    return df


def encode_arrays(arrays: Mapping[str, np.ndarray], compress: bool = True) -> bytes:
    """Named arrays as NPZ bytes (no pickled objects: every array must have a numeric/bool/str dtype)."""
    buf = io.BytesIO()
    clean = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise ValueError(f"array {k!r}: object arrays cannot be stored without pickle; convert to str or numbers")
        clean[k] = a
    (np.savez_compressed if compress else np.savez)(buf, **clean)
    return buf.getvalue()


def decode_arrays(data: bytes, source: str, required: list[str] | None = None) -> dict[str, np.ndarray]:
    """NPZ bytes as a dict of arrays (``allow_pickle=False``)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001 (numpy raises ValueError, BadZipFile, EOFError, ... for broken files)
        raise ArtifactError(f"{source}: not a readable NPZ file ({exc})") from None
    missing = [k for k in (required or []) if k not in out]
    if missing:
        raise ArtifactError(f"{source}: missing array(s) {missing}")
    return out


def _src(store: ArtifactStore, ref: ArtifactRef, name: str) -> str:
    return f"{ref.uri}/{name}"


def read_table(store: ArtifactStore, ref: ArtifactRef, name: str, required: list[str] | None = None) -> pd.DataFrame:
    """A verified table payload of an artifact."""
    return decode_table(store.read_bytes(ref, name), _src(store, ref, name), required)


def read_arrays(store: ArtifactStore, ref: ArtifactRef, name: str, required: list[str] | None = None) -> dict:
    """A verified NPZ payload of an artifact."""
    return decode_arrays(store.read_bytes(ref, name), _src(store, ref, name), required)


# ---------------------------------------------------------------------- poses
def poses_to_column(poses: np.ndarray) -> list[list[float]]:
    """(N, 4, 4) poses -> a ``pose`` column: one list of 16 float64 per row (row-major)."""
    return [row.tolist() for row in np.asarray(poses, dtype=np.float64).reshape(-1, 16)]


def column_to_poses(column: pd.Series) -> np.ndarray:
    """A ``pose`` column (16 floats per row) -> (N, 4, 4) float64 (the views table's own rule)."""
    return poses_from_column(column)


# ---------------------------------------------------------------------- load
def encode_scene(K: np.ndarray, poses: np.ndarray, width: int, height: int, objects: pd.DataFrame) -> dict[str, bytes]:
    """Payload of the ``load`` stage: scene.npz (K, poses, image_size) + objects.parquet."""
    arrays = {
        "K": np.asarray(K, np.float64),
        "poses": np.asarray(poses, np.float64),
        "image_size": np.array([width, height], np.int64),
    }
    return {SCENE_NPZ: encode_arrays(arrays), OBJECTS_PARQUET: encode_table(objects)}


def read_scene(store: ArtifactStore, ref: ArtifactRef) -> tuple[dict[str, np.ndarray], pd.DataFrame]:
    """(scene.npz arrays, objects table) of a ``load`` artifact."""
    arrays = read_arrays(store, ref, SCENE_NPZ, ["K", "poses", "image_size"])
    return arrays, read_table(store, ref, OBJECTS_PARQUET, OBJECTS_COLUMNS)


def read_loaded_scene(store: ArtifactStore, ref: ArtifactRef):
    """The dataset scene as its ``load`` artifact recorded it: K, image size, poses and objects from
    the artifact (nothing re-parsed), images read from the dataset's files on demand.

    Returns:
        nvsgrasp.data.graspnet.Scene (object meshes at the dataset root + their recorded paths).
    """
    from pathlib import Path

    from nvsgrasp.data.graspnet import ObjectPose, Scene

    arrays, objects = read_scene(store, ref)
    manifest = store.manifest(ref)
    root = Path(manifest["inputs"]["dataset_root"])
    poses = poses_from_column(objects["pose"])
    objs = tuple(ObjectPose(int(r.object_id), str(r.name), root / str(r.mesh_path), T)
                 for r, T in zip(objects.itertuples(index=False), poses))
    width, height = (int(v) for v in arrays["image_size"])
    return Scene(root=root, scene_id=int(manifest["inputs"]["scene_id"]), camera=str(manifest["config"]["camera"]),
                 K=arrays["K"], width=width, height=height, poses=arrays["poses"], objects=objs,
                 follow_outside_links=bool(manifest["config"].get("follow_outside_links", False)))


# ---------------------------------------------------------------------- views
def encode_views(views: pd.DataFrame) -> dict[str, bytes]:
    """Payload of the ``views`` stage (views.parquet); checks the required columns first."""
    missing = [c for c in VIEW_COLUMNS if c not in views.columns]
    if missing:
        raise ValueError(f"views table: missing column(s) {missing}")
    return {VIEWS_PARQUET: encode_table(views)}


def read_views(store: ArtifactStore, ref: ArtifactRef) -> pd.DataFrame:
    return read_table(store, ref, VIEWS_PARQUET, VIEW_COLUMNS)


# ---------------------------------------------------------------------- splat
def encode_splat(params: Mapping[str, np.ndarray], history: Mapping[str, np.ndarray]) -> dict[str, bytes]:
    """Payload of the ``splat`` stage: splat.npz with ``param__<name>`` and ``history__<name>`` arrays."""
    arrays = {f"{_PARAM}{k}": np.asarray(v) for k, v in params.items()}
    arrays.update({f"{_HISTORY}{k}": np.asarray(v) for k, v in history.items()})
    return {SPLAT_NPZ: encode_arrays(arrays)}


def read_splat(store: ArtifactStore, ref: ArtifactRef) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(params, history) of a ``splat`` artifact."""
    arrays = read_arrays(store, ref, SPLAT_NPZ)
    params = {k[len(_PARAM):]: v for k, v in arrays.items() if k.startswith(_PARAM)}
    history = {k[len(_HISTORY):]: v for k, v in arrays.items() if k.startswith(_HISTORY)}
    if not params:
        raise ArtifactError(f"{_src(store, ref, SPLAT_NPZ)}: holds no {_PARAM}* arrays")
    return params, history


# ---------------------------------------------------------------------- render
def encode_render(
    view_ids: np.ndarray, rgb: np.ndarray, depth: np.ndarray, valid: np.ndarray | None, metrics: pd.DataFrame,
    K: np.ndarray, alpha: np.ndarray | None = None, seen: np.ndarray | None = None,
    shown: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> dict[str, bytes]:
    """Payload of the ``render`` stage: render.npz (view_ids, rgb, depth, K[, valid, alpha, seen][, gt_view_ids,
    gt_rgb, gt_depth]) + metrics.parquet.

    ``K``: (3, 3) intrinsics of the rendered (and stored dataset) images, which are at
    ``splat.image_scale`` of the dataset's size (load's K is the full-size one).

    ``shown``: (view ids, (S, H, W, 3) uint8 colour, (S, H, W) float32 depth in m) of the dataset
    images the report shows (nvsgrasp.report.shown_views), stored so that it reads none itself.
    """
    view_ids = np.asarray(view_ids, np.int64)
    rgb = np.asarray(rgb)
    depth = np.asarray(depth, np.float32)
    v = len(view_ids)
    if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[0] != v or rgb.shape[3] != 3:
        raise ValueError(f"render rgb: expected ({v}, H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
    if depth.shape != rgb.shape[:3]:
        raise ValueError(f"render depth: expected shape {rgb.shape[:3]}, got {depth.shape}")
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"render K: expected (3, 3) intrinsics, got shape {K.shape}")
    arrays = {"view_ids": view_ids, "rgb": rgb, "depth": depth, "K": K}
    if valid is not None:
        arrays["valid"] = np.asarray(valid, bool).reshape(rgb.shape[:3])
    if alpha is not None:
        arrays["alpha"] = np.asarray(alpha, np.float32).reshape(rgb.shape[:3])
    if seen is not None:
        arrays["seen"] = np.asarray(seen, bool).reshape(rgb.shape[:3])
    if shown is not None:
        ids, gt_rgb, gt_depth = np.asarray(shown[0], np.int64), np.asarray(shown[1]), np.asarray(shown[2], np.float32)
        s = (len(ids), *rgb.shape[1:3])
        if gt_rgb.dtype != np.uint8 or gt_rgb.shape != (*s, 3) or gt_depth.shape != s:
            raise ValueError(f"render shown dataset images: expected {(*s, 3)} uint8 and {s} depth, "
                             f"got {gt_rgb.dtype} {gt_rgb.shape} and {gt_depth.shape}")
        arrays.update(gt_view_ids=ids, gt_rgb=gt_rgb, gt_depth=gt_depth)
    missing = [c for c in METRICS_COLUMNS if c not in metrics.columns]
    if missing:
        raise ValueError(f"render metrics table: missing column(s) {missing}")
    return {RENDER_NPZ: encode_arrays(arrays), METRICS_PARQUET: encode_table(metrics)}


def read_render(store: ArtifactStore, ref: ArtifactRef) -> dict[str, np.ndarray]:
    """render.npz arrays of a ``render`` artifact (view_ids, rgb, depth; K, valid, alpha, seen and the shown
    dataset images gt_view_ids, gt_rgb, gt_depth if stored: render stage version 6 on stores K)."""
    return read_arrays(store, ref, RENDER_NPZ, ["view_ids", "rgb", "depth"])


def shown_images(render: Mapping[str, np.ndarray], view_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray] | None:
    """(rgb, depth) dataset images of ``view_ids`` from a render artifact's arrays, None if it stored none of them."""
    if "gt_view_ids" not in render:
        return None
    pos = {int(v): k for k, v in enumerate(render["gt_view_ids"])}
    if any(int(v) not in pos for v in view_ids):
        return None
    idx = [pos[int(v)] for v in view_ids]
    return render["gt_rgb"][idx], render["gt_depth"][idx]


def read_metrics(store: ArtifactStore, ref: ArtifactRef) -> pd.DataFrame:
    return read_table(store, ref, METRICS_PARQUET, METRICS_COLUMNS)


# ---------------------------------------------------------------------- grasps (detect, post-*)
def encode_grasps(grasps: GraspSet) -> dict[str, bytes]:
    """Payload of ``detect`` and ``post-*``: grasps.parquet (GraspSet.to_frame, scene frame)."""
    return {GRASPS_PARQUET: encode_table(grasps.to_frame())}


def read_grasps(store: ArtifactStore, ref: ArtifactRef) -> GraspSet:
    src = _src(store, ref, GRASPS_PARQUET)
    df = read_table(store, ref, GRASPS_PARQUET, GRASP_COLUMNS)
    return GraspSet.from_frame(df, source=src)


# ---------------------------------------------------------------------- eval-*
#: A network pass's arrays (docs/formats.md, detect-net): the raw heads, the scores and the centring.
NETWORK_PASS_ARRAYS = ["contact", "score_logit", "z1", "z2", "width_raw", "score", "mean"]
#: ... and, under contact_graspnet's local-region regime, each prediction's region and the regions' boxes.
NETWORK_PASS_REGION_ARRAYS = ["region", "region_box"]


def encode_network_pass(arrays: Mapping[str, np.ndarray]) -> dict[str, bytes]:
    """One image's network pass as ``network.npz`` (the arrays as given: exact, so what is derived from it
    is what the detector derives from the pass in memory)."""
    missing = [n for n in NETWORK_PASS_ARRAYS if n not in arrays]
    if missing:
        raise ValueError(f"network pass: missing arrays {missing}")
    names = NETWORK_PASS_ARRAYS + [n for n in NETWORK_PASS_REGION_ARRAYS if n in arrays]
    return {"network.npz": encode_arrays({n: arrays[n] for n in names})}


def read_network_pass(store: ArtifactStore, ref: ArtifactRef) -> dict[str, np.ndarray]:
    return read_arrays(store, ref, "network.npz", required=NETWORK_PASS_ARRAYS)


def encode_eval(table: pd.DataFrame, summary: pd.DataFrame) -> dict[str, bytes]:
    """Payload of ``eval-*``: eval.parquet (one row per grasp) + summary.parquet (one row per set)."""
    for name, df, req in (("eval table", table, EVAL_COLUMNS), ("eval summary", summary, SUMMARY_COLUMNS)):
        missing = [c for c in req if c not in df.columns]
        if missing:
            raise ValueError(f"{name}: missing column(s) {missing}")
    return {EVAL_PARQUET: encode_table(table), SUMMARY_PARQUET: encode_table(summary)}


def read_eval(store: ArtifactStore, ref: ArtifactRef) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(eval table, summary) of an ``eval-*`` artifact."""
    return (read_table(store, ref, EVAL_PARQUET, EVAL_COLUMNS), read_table(store, ref, SUMMARY_PARQUET, SUMMARY_COLUMNS))


