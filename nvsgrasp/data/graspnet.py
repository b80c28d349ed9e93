"""Reader for scenes in the GraspNet-1Billion on-disk layout (docs/dataset.md).

One reader serves the real dataset and the synthetic twin (:mod:`nvsgrasp.data.synthetic`),
which writes the same layout. Images are read lazily, per view, and validated on read; the
scene-level files (intrinsics, poses, object list, view-0 annotations) are read and validated
when the scene is opened.

Frames: ``Scene.poses[i]`` is T_table←cam_i = cam0_wrt_table · camera_poses[i]; object poses
are T_table←obj = T_table←cam_0 · (XML pose of view 0, which is cam_0←obj). Object ids are
0-based; label PNGs hold id + 1 (0 = background).
"""

from __future__ import annotations

import hashlib
import re
import warnings
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from PIL import Image

from nvsgrasp.geometry import make_pose, quat_wxyz_to_matrix

NUM_VIEWS = 256
CAMERAS = ("realsense", "kinect")
#: GraspNet-1Billion's image size for both cameras (1280 × 720 px).
GRASPNET_IMAGE_SIZE = (1280, 720)
#: Mesh files looked for in models/%03d/, in order of preference.
MESH_FILES = ("nontextured.ply", "textured.obj", "textured.ply")
#: Depth PNG units per metre (meta.mat factor_depth).
FACTOR_DEPTH = 1000.0


class DatasetError(ValueError):
    """A dataset file is missing or malformed; the message starts with the file's path."""


class DatasetWarning(UserWarning):
    """Something in the dataset is ignored (a folder that is not a scene, an unlisted annotated object);
    the message starts with its path."""


_SCENE_DIR_RE = re.compile(r"^scene_(\d+)$")


@dataclass(frozen=True)
class ObjectPose:
    """One object of a scene, with its pose in the table frame."""

    object_id: int
    """0-based GraspNet object id (the models/%03d folder)."""
    name: str
    """Model name from the annotation XML."""
    mesh_path: Path
    """Mesh file in the object frame, metres."""
    pose: np.ndarray
    """(4, 4) float64 T_table←obj."""


@dataclass(frozen=True, eq=False)
class Scene:
    """A scene of the GraspNet layout: calibration, poses and lazily read images.

    Attributes:
        root: dataset root (the folder holding ``scenes/`` and ``models/``).
        scene_id: integer scene id (folder ``scene_%04d``).
        camera: ``realsense`` or ``kinect``.
        K: (3, 3) float64 intrinsics of that camera (camK.npy).
        width, height: image size in px, checked against the first view's images.
        poses: (256, 4, 4) float64 T_table←cam for every view id.
        objects: the objects in object_id_list order, with T_table←obj from view 0's XML.
    """

    root: Path
    scene_id: int
    camera: str
    K: np.ndarray
    width: int
    height: int
    poses: np.ndarray
    objects: tuple[ObjectPose, ...]
    #: Read files whose real path lies outside the dataset root (symbolic links out of it); default:
    #: refuse them with a DatasetError naming the file (docs/dataset.md, "Links out of the dataset").
    follow_outside_links: bool = False
    #: Table plane (a, b, c, d) with a x + b y + c z + d = 0 in the table frame: z = 0.
    table_plane: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0, 0.0]))

    @property
    def scene_dir(self) -> Path:
        return self.root / "scenes" / f"scene_{self.scene_id:04d}"

    @property
    def camera_dir(self) -> Path:
        return self.scene_dir / self.camera

    @property
    def num_views(self) -> int:
        return len(self.poses)

    @property
    def object_ids(self) -> list[int]:
        return [o.object_id for o in self.objects]

    # ------------------------------------------------------------------ per-view images
    def _image_path(self, kind: str, view: int, ext: str) -> Path:
        if not 0 <= view < self.num_views:
            raise IndexError(f"view id {view} out of range 0..{self.num_views - 1}")
        return self.camera_dir / kind / f"{view:04d}.{ext}"

    def _read_png(self, kind: str, view: int) -> np.ndarray:
        path = self._image_path(kind, view, "png")
        if not path.is_file():
            raise DatasetError(f"{path}: missing file")
        check_inside(self.root, path, self.follow_outside_links)
        try:
            with Image.open(path) as im:
                arr = np.array(im)
        except Exception as exc:  # noqa: BLE001 (PIL raises several types for broken files)
            raise DatasetError(f"{path}: cannot read PNG ({exc})") from None
        if arr.shape[:2] != (self.height, self.width):
            raise DatasetError(
                f"{path}: wrong image size {arr.shape[1]}x{arr.shape[0]}, expected {self.width}x{self.height}"
            )
        return arr

    def rgb(self, view: int) -> np.ndarray:
        """(H, W, 3) uint8 colour image of view ``view``."""
        arr = self._read_png("rgb", view)
        if arr.ndim == 3 and arr.shape[2] == 4:
            arr = arr[:, :, :3]
        if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
            raise DatasetError(
                f"{self._image_path('rgb', view, 'png')}: expected 8-bit RGB, got {arr.dtype} shape {arr.shape}"
            )
        return arr

    def depth(self, view: int) -> np.ndarray:
        """(H, W) float32 depth of view ``view`` in metres (0 = no depth); PNG is uint16 mm."""
        arr = self._read_png("depth", view)
        if arr.ndim != 2 or arr.dtype not in (np.uint16, np.int32, np.uint32):
            raise DatasetError(
                f"{self._image_path('depth', view, 'png')}: expected a 16-bit single-channel depth PNG "
                f"(millimetres), got {arr.dtype} shape {arr.shape}"
            )
        return (arr.astype(np.float32) / FACTOR_DEPTH).astype(np.float32)

    def label(self, view: int) -> np.ndarray:
        """(H, W) int32 object ids of view ``view``: 0-based id per pixel, -1 = background."""
        arr = self._read_png("label", view)
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.integer):
            raise DatasetError(
                f"{self._image_path('label', view, 'png')}: expected an integer single-channel label PNG, "
                f"got {arr.dtype} shape {arr.shape}"
            )
        return arr.astype(np.int32) - 1

    def object_poses_in_view(self, view: int) -> dict[int, np.ndarray]:
        """Object poses T_cam_i←obj read from the view's annotation XML (id -> (4, 4))."""
        path = check_inside(self.root, self.camera_dir / "annotations" / f"{view:04d}.xml", self.follow_outside_links)
        return {oid: T for oid, _, T in read_annotation_xml(path)}

    # ------------------------------------------------------------------ identity
    @cached_property
    def fingerprint(self) -> str:
        """sha256 (16 hex) over the scene-level files and the object meshes; changes when the inputs do.

        Per-view images are covered by their sizes and modification-independent content of the
        files that define the scene (camK, poses, object list, view-0 XML, meshes); reading every
        image would make opening a scene cost as much as loading it.
        """
        h = hashlib.sha256()
        files = [
            self.camera_dir / "camK.npy",
            self.camera_dir / "camera_poses.npy",
            self.camera_dir / "cam0_wrt_table.npy",
            self.scene_dir / "object_id_list.txt",
            self.camera_dir / "annotations" / "0000.xml",
        ] + [o.mesh_path for o in self.objects]
        for f in files:
            h.update(str(f.relative_to(self.root)).encode())
            h.update(hashlib.sha256(f.read_bytes()).digest())
        for kind in ("rgb", "depth", "label"):
            d = self.camera_dir / kind
            sizes = sorted((p.name, p.stat().st_size) for p in d.glob("*.png")) if d.is_dir() else []
            h.update(repr(sizes).encode())
        return h.hexdigest()[:16]


# ---------------------------------------------------------------------- file readers
def check_inside(root: Path, path: Path, follow_outside_links: bool = False) -> Path:
    """``path``, if its real path (every symbolic link resolved) lies inside the dataset root's.

    A file of the dataset reached through a link that leaves the dataset (``rgb/0130.png ->
    /elsewhere/x.png``) would make a scene's result depend on a file nobody sees in the dataset;
    it is refused unless ``follow_outside_links``. Links that stay inside the root, and a root
    that is itself a link, are fine: only where a file resolves counts.

    Raises:
        DatasetError: the path resolves outside the root (naming both and the setting that allows it).
    """
    if follow_outside_links:
        return path
    base = Path(root).resolve()
    real = Path(path).resolve()
    if real != base and base not in real.parents:
        raise DatasetError(f"{path}: resolves to {real}, outside the dataset root {base}; refused (set "
                           "dataset.follow_outside_links=true to read files linked from outside the dataset)")
    return path


def _load_npy(path: Path, shape: tuple[int, ...] | None = None) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 (numpy raises ValueError, OSError, EOFError, ... for broken files)
        raise DatasetError(f"{path}: cannot read .npy ({exc})") from None
    if shape is not None and arr.shape != shape:
        raise DatasetError(f"{path}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{path}: contains non-finite values")
    return arr.astype(np.float64)


def read_annotation_xml(path: Path) -> list[tuple[int, str, np.ndarray]]:
    """Parse an annotations/%04d.xml file: [(object_id, name, T_cam←obj)] in file order (docs/dataset.md)."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise DatasetError(f"{path}: not valid XML ({exc})") from None
    out = []
    for k, obj in enumerate(root.findall("obj")):
        try:
            oid = int(obj.findtext("obj_id"))
            name = obj.findtext("obj_name") or ""
            t = np.array([float(x) for x in obj.findtext("pos_in_world").split()])
            q = np.array([float(x) for x in obj.findtext("ori_in_world").split()])
        except (TypeError, ValueError, AttributeError):
            raise DatasetError(f"{path}: object #{k} lacks a valid obj_id / pos_in_world / ori_in_world") from None
        if t.shape != (3,) or q.shape != (4,):
            raise DatasetError(f"{path}: object #{k} (id {oid}): position needs 3 and quaternion 4 numbers")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))) or np.linalg.norm(q) == 0:
            raise DatasetError(f"{path}: object #{k} (id {oid}): non-finite pose")
        out.append((oid, name, make_pose(quat_wxyz_to_matrix(q), t)))
    return out


def find_mesh(root: Path, object_id: int, follow_outside_links: bool = False) -> Path:
    """Mesh file of object ``object_id`` under ``root/models/%03d`` (inside the root: :func:`check_inside`)."""
    d = Path(root) / "models" / f"{object_id:03d}"
    for name in MESH_FILES:
        if (d / name).is_file():
            return check_inside(root, d / name, follow_outside_links)
    raise DatasetError(f"{d}: object id {object_id} has no model (looked for {', '.join(MESH_FILES)})")


def _has_mesh(root: Path, object_id: int) -> bool:
    try:
        find_mesh(root, object_id)
    except (DatasetError, ValueError):
        return False
    return True


def dataset_root(dataset: str) -> Path:
    """The GraspNet-layout root that ``dataset`` (a user's path, ``~`` allowed) names, resolved.

    Raises:
        FileNotFoundError: no such folder.
    """
    root = Path(dataset).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"dataset {dataset!r}: no such folder (give a GraspNet-layout root or 'synthetic')")
    return root.resolve()


def list_scenes(root: str | Path) -> list[int]:
    """Scene ids present under ``root/scenes`` (folders named scene_%04d), sorted.

    Other folders there (``scene_abc``, ``backup``) are skipped with a :class:`DatasetWarning` naming
    them; plain files and hidden entries are skipped silently.
    """
    d = Path(root) / "scenes"
    if not d.is_dir():
        raise DatasetError(f"{d}: missing folder (is {root} a GraspNet-layout dataset root?)")
    ids, skipped = [], []
    for p in sorted(d.iterdir()):
        if not p.is_dir() or p.name.startswith("."):
            continue
        m = _SCENE_DIR_RE.match(p.name)
        if m and m.group(1).isascii():
            ids.append(int(m.group(1)))
        else:
            skipped.append(p.name)
    if skipped:
        warnings.warn(f"{d}: skipping folder(s) not named scene_<number>: {', '.join(skipped)}", DatasetWarning,
                      stacklevel=2)
    return sorted(ids)


def load_scene(root: str | Path, scene_id: int, camera: str = "realsense",
               follow_outside_links: bool = False) -> Scene:
    """Open scene ``scene_id`` of the dataset at ``root`` (GraspNet-1Billion layout, docs/dataset.md).

    Reads and validates camK.npy, camera_poses.npy, cam0_wrt_table.npy, object_id_list.txt, the
    view-0 annotation XML and the first view's image sizes; images of other views are read lazily.
    Every file is read only if it lies inside the root (:func:`check_inside`), unless
    ``follow_outside_links``.

    Raises:
        DatasetError: naming the file and what is wrong with it.
    """
    if camera not in CAMERAS:
        raise DatasetError(f"camera {camera!r}: must be one of {CAMERAS}")
    root = Path(root)
    scene_dir = root / "scenes" / f"scene_{int(scene_id):04d}"
    if not scene_dir.is_dir():
        raise DatasetError(f"{scene_dir}: missing scene folder")
    cam_dir = scene_dir / camera

    def inside(path: Path) -> Path:
        return check_inside(root, path, follow_outside_links)

    K = _load_npy(inside(cam_dir / "camK.npy"), (3, 3))
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DatasetError(f"{cam_dir / 'camK.npy'}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    cam_poses = _load_npy(inside(cam_dir / "camera_poses.npy"))
    if cam_poses.ndim != 3 or cam_poses.shape[1:] != (4, 4) or len(cam_poses) < 1:
        raise DatasetError(f"{cam_dir / 'camera_poses.npy'}: expected shape (V, 4, 4), got {cam_poses.shape}")
    cam0 = _load_npy(inside(cam_dir / "cam0_wrt_table.npy"), (4, 4))
    poses = cam0[None] @ cam_poses

    id_file = scene_dir / "object_id_list.txt"
    if not id_file.is_file():
        raise DatasetError(f"{id_file}: missing file")
    try:
        ids = [int(line) for line in inside(id_file).read_text().split()]
    except (ValueError, UnicodeDecodeError):
        raise DatasetError(f"{id_file}: expected one integer object id per line") from None
    if not ids:
        raise DatasetError(f"{id_file}: lists no objects")

    ann_path = cam_dir / "annotations" / "0000.xml"
    ann = read_annotation_xml(inside(ann_path))
    ann_by_id = {oid: (name, T) for oid, name, T in ann}
    missing = [i for i in ids if i not in ann_by_id]
    if missing:
        raise DatasetError(f"{ann_path}: no pose for object id(s) {missing}")
    unlisted = sorted(set(ann_by_id) - set(ids))
    if unlisted:
        no_model = [i for i in unlisted if not _has_mesh(root, i)]
        note = f" (no model for {no_model})" if no_model else ""
        warnings.warn(f"{ann_path}: object id(s) {unlisted} are not in {id_file.name} and are ignored{note}",
                      DatasetWarning, stacklevel=2)
    objects = tuple(
        ObjectPose(object_id=i, name=ann_by_id[i][0], mesh_path=find_mesh(root, i, follow_outside_links), pose=poses[0] @ ann_by_id[i][1])
        for i in ids
    )

    first = cam_dir / "rgb" / "0000.png"
    if not first.is_file():
        raise DatasetError(f"{first}: missing file")
    inside(first)  # a DatasetError naming the file and where it leads
    try:
        with Image.open(first) as im:
            width, height = im.size
    except (OSError, ValueError) as exc:  # PIL's UnidentifiedImageError is an OSError
        raise DatasetError(f"{first}: cannot read PNG ({exc})") from None
    return Scene(root=root, scene_id=int(scene_id), camera=camera, K=K, width=width, height=height,
                 poses=poses, objects=objects, follow_outside_links=follow_outside_links)
