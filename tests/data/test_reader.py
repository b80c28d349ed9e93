"""The GraspNet-layout reader on hand-made scenes: values, frames, and every validation message."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nvsgrasp.data.graspnet import DatasetError, list_scenes, load_scene, read_annotation_xml
from nvsgrasp.geometry import look_at, matrix_to_quat_wxyz, quat_wxyz_to_matrix

W, H, V = 8, 6, 3


def _xml(objs: list[tuple[int, np.ndarray]]) -> str:
    parts = ["<scene>"]
    for oid, T in objs:
        q = matrix_to_quat_wxyz(T[:3, :3])
        parts.append(
            f"<obj><obj_id>{oid}</obj_id><obj_name>obj{oid}</obj_name><obj_path>models/{oid:03d}</obj_path>"
            f"<pos_in_world>{' '.join(f'{x:.6f}' for x in T[:3, 3])}</pos_in_world>"
            f"<ori_in_world>{' '.join(f'{x:.6f}' for x in q)}</ori_in_world></obj>"
        )
    parts.append("</scene>")
    return "".join(parts)


def write_scene(root: Path, scene_id: int = 0, ids=(3, 7)) -> dict:
    """A 3-view scene written straight from the layout in docs/dataset.md (PIL + numpy), with known values."""
    rng = np.random.default_rng(1)
    scene = root / "scenes" / f"scene_{scene_id:04d}"
    cam = scene / "realsense"
    for sub in ("rgb", "depth", "label", "annotations", "meta"):
        (cam / sub).mkdir(parents=True, exist_ok=True)
    K = np.array([[10.0, 0, 4.0], [0, 10.0, 3.0], [0, 0, 1]])
    T_table_cam = np.stack([look_at([0.5 * np.cos(a), 0.5 * np.sin(a), 0.4], [0, 0, 0]) for a in (0.0, 0.1, 0.2)])
    cam0 = T_table_cam[0]
    cam_poses = np.linalg.inv(cam0)[None] @ T_table_cam
    np.save(cam / "camK.npy", K)
    np.save(cam / "camera_poses.npy", cam_poses)
    np.save(cam / "cam0_wrt_table.npy", cam0)
    (scene / "object_id_list.txt").write_text("".join(f"{i}\n" for i in ids))
    T_table_obj = {i: np.eye(4) for i in ids}
    for k, i in enumerate(ids):
        T_table_obj[i][:3, 3] = [0.05 * k, -0.02 * k, 0.03]
        T_table_obj[i][:3, :3] = quat_wxyz_to_matrix(np.array([np.cos(0.3 * k), 0, 0, np.sin(0.3 * k)]))
    rgbs, depths, labels = [], [], []
    for v in range(V):
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        depth = rng.integers(300, 900, (H, W)).astype(np.uint16)
        depth[0, 0] = 0
        label = np.zeros((H, W), np.uint8)
        label[2:4, 2:5] = ids[0] + 1
        Image.fromarray(rgb).save(cam / "rgb" / f"{v:04d}.png")
        Image.fromarray(depth).save(cam / "depth" / f"{v:04d}.png")
        Image.fromarray(label).save(cam / "label" / f"{v:04d}.png")
        T_cam_table = np.linalg.inv(T_table_cam[v])
        (cam / "annotations" / f"{v:04d}.xml").write_text(_xml([(i, T_cam_table @ T_table_obj[i]) for i in ids]))
        rgbs.append(rgb), depths.append(depth), labels.append(label)
    for i in ids:
        d = root / "models" / f"{i:03d}"
        d.mkdir(parents=True, exist_ok=True)
        (d / "nontextured.ply").write_text(
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n0.01 0 0\n0 0.01 0\n3 0 1 2\n"
        )
    return {"K": K, "T_table_cam": T_table_cam, "T_table_obj": T_table_obj, "rgb": rgbs, "depth": depths,
            "label": labels}


@pytest.fixture()
def scene_root(tmp_path: Path) -> tuple[Path, dict]:
    return tmp_path, write_scene(tmp_path)


def test_reader_values_and_frames(scene_root):
    root, truth = scene_root
    sc = load_scene(root, 0)
    assert (sc.width, sc.height, sc.num_views, sc.camera) == (W, H, V, "realsense")
    np.testing.assert_allclose(sc.K, truth["K"])
    np.testing.assert_allclose(sc.poses, truth["T_table_cam"], atol=1e-12)
    assert sc.object_ids == [3, 7]
    for obj in sc.objects:
        np.testing.assert_allclose(obj.pose, truth["T_table_obj"][obj.object_id], atol=1e-5)
        assert obj.mesh_path.name == "nontextured.ply"
    for v in range(V):
        np.testing.assert_array_equal(sc.rgb(v), truth["rgb"][v])
        d = sc.depth(v)
        assert d.dtype == np.float32
        np.testing.assert_allclose(d, truth["depth"][v] / 1000.0, rtol=1e-6)
        lab = sc.label(v)
        assert lab.min() == -1 and set(np.unique(lab)) == {-1, 3}  # label = id + 1 on disk
    # XML poses of view i are the camera-frame poses of that view.
    for v in range(V):
        for oid, T in sc.object_poses_in_view(v).items():
            np.testing.assert_allclose(sc.poses[v] @ T, truth["T_table_obj"][oid], atol=1e-5)
    np.testing.assert_array_equal(sc.table_plane, [0, 0, 1, 0])
    assert list_scenes(root) == [0]
    assert len(sc.fingerprint) == 16


def test_fingerprint_changes_with_inputs(scene_root):
    root, _ = scene_root
    before = load_scene(root, 0).fingerprint
    assert load_scene(root, 0).fingerprint == before
    K = np.load(root / "scenes/scene_0000/realsense/camK.npy")
    K[0, 0] += 1
    np.save(root / "scenes/scene_0000/realsense/camK.npy", K)
    assert load_scene(root, 0).fingerprint != before


def _cam(root: Path) -> Path:
    return root / "scenes" / "scene_0000" / "realsense"


@pytest.mark.parametrize(
    "break_it, file_part, message",
    [
        (lambda r: (_cam(r) / "camK.npy").unlink(), "camK.npy", "missing file"),
        (lambda r: np.save(_cam(r) / "camK.npy", np.eye(4)), "camK.npy", "expected shape (3, 3)"),
        (lambda r: np.save(_cam(r) / "camera_poses.npy", np.full((3, 4, 4), np.nan)), "camera_poses.npy",
         "non-finite"),
        (lambda r: np.save(_cam(r) / "cam0_wrt_table.npy", np.zeros((3, 3))), "cam0_wrt_table.npy",
         "expected shape (4, 4)"),
        (lambda r: (r / "scenes/scene_0000/object_id_list.txt").write_text("3\nseven\n"), "object_id_list.txt",
         "one integer object id per line"),
        (lambda r: (r / "scenes/scene_0000/object_id_list.txt").write_text("3\n7\n9\n"), "0000.xml",
         "no pose for object id(s) [9]"),
        (lambda r: (_cam(r) / "annotations/0000.xml").write_text("<scene><obj>"), "0000.xml", "not valid XML"),
        (lambda r: (_cam(r) / "annotations/0000.xml").write_text(
            "<scene><obj><obj_id>3</obj_id><obj_name>a</obj_name><obj_path>p</obj_path>"
            "<pos_in_world>0 nan 0</pos_in_world><ori_in_world>1 0 0 0</ori_in_world></obj></scene>"),
         "0000.xml", "non-finite pose"),
        (lambda r: (r / "models/007/nontextured.ply").unlink(), "models/007", "object id 7 has no model"),
        (lambda r: (_cam(r) / "rgb/0000.png").unlink(), "rgb/0000.png", "missing file"),
    ],
)
def test_open_errors_name_the_file(scene_root, break_it, file_part, message):
    root, _ = scene_root
    break_it(root)
    with pytest.raises(DatasetError) as exc:
        load_scene(root, 0)
    assert file_part in str(exc.value) and message in str(exc.value)


def test_per_view_errors_name_the_file(scene_root):
    root, _ = scene_root
    sc = load_scene(root, 0)
    Image.fromarray(np.zeros((H + 1, W, 3), np.uint8)).save(_cam(root) / "rgb/0001.png")
    with pytest.raises(DatasetError, match=r"rgb/0001.png: wrong image size 8x7, expected 8x6"):
        sc.rgb(1)
    Image.fromarray(np.zeros((H, W), np.uint8)).save(_cam(root) / "depth/0002.png")
    with pytest.raises(DatasetError, match=r"depth/0002.png: expected a 16-bit single-channel depth PNG"):
        sc.depth(2)
    (_cam(root) / "label/0001.png").unlink()
    with pytest.raises(DatasetError, match=r"label/0001.png: missing file"):
        sc.label(1)
    (_cam(root) / "depth/0001.png").write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=r"depth/0001.png: cannot read PNG"):
        sc.depth(1)
    with pytest.raises(IndexError, match="view id 3 out of range"):
        sc.rgb(3)


def test_missing_scene_and_camera(tmp_path):
    with pytest.raises(DatasetError, match="scene_0004: missing scene folder"):
        load_scene(tmp_path, 4)
    with pytest.raises(DatasetError, match="camera 'zed'"):
        load_scene(tmp_path, 0, camera="zed")
    with pytest.raises(DatasetError, match="scenes: missing folder"):
        list_scenes(tmp_path)


def test_annotation_xml_order_and_quaternion(tmp_path):
    T = np.eye(4)
    T[:3, :3] = quat_wxyz_to_matrix(np.array([0.0, 0.0, 0.0, 1.0]))  # 180° about z
    T[:3, 3] = [0.1, 0.2, 0.3]
    p = tmp_path / "a.xml"
    p.write_text(_xml([(5, T), (2, np.eye(4))]))
    got = read_annotation_xml(p)
    assert [g[0] for g in got] == [5, 2]
    np.testing.assert_allclose(got[0][2], T, atol=1e-6)
    np.testing.assert_allclose(got[0][2][:3, :3], np.diag([-1, -1, 1]), atol=1e-6)


def test_annotation_objects_outside_the_object_list_are_named(scene_root):
    root, _ = scene_root
    xml = _cam(root) / "annotations/0000.xml"
    text = xml.read_text().replace("</scene>", _xml([(9, np.eye(4))])[len("<scene>"):])
    xml.write_text(text)
    with pytest.warns(UserWarning, match=r"0000\.xml: .*object id\(s\) \[9\].*ignored") as rec:
        sc = load_scene(root, 0)
    assert sc.object_ids == [3, 7]
    assert "no model" in str(rec[0].message)


def test_scene_folders_that_are_not_scene_ids_are_named(scene_root):
    root, _ = scene_root
    (root / "scenes" / "scene_abc").mkdir()
    (root / "scenes" / "notes").mkdir()
    (root / "scenes" / "README.txt").write_text("x")
    with pytest.warns(UserWarning, match="scene_abc") as rec:
        assert list_scenes(root) == [0]
    text = " ".join(str(w.message) for w in rec)
    assert "notes" in text and "README.txt" not in text


def _png_elsewhere(tmp_path: Path, name: str, like: Path) -> Path:
    """A valid PNG outside the dataset root, of the same size and mode as ``like``."""
    out = tmp_path / "elsewhere" / name
    out.parent.mkdir(exist_ok=True)
    with Image.open(like) as im:
        im.copy().save(out)
    return out


@pytest.mark.parametrize("kind", ["rgb", "depth", "label"])
def test_a_view_image_linked_out_of_the_dataset_is_refused(tmp_path, kind):
    """A dataset file that resolves outside the dataset root is refused, naming the file and the setting;
    ``follow_outside_links`` reads it."""
    root = tmp_path / "ds"
    write_scene(root)
    link = _cam(root) / kind / "0002.png"
    target = _png_elsewhere(tmp_path, f"{kind}.png", link)
    link.unlink()
    link.symlink_to(target)
    sc = load_scene(root, 0)  # images are read lazily: the scene opens, view 2 is refused when read
    with pytest.raises(DatasetError) as exc:
        getattr(sc, kind)(2)
    msg = str(exc.value)
    assert msg.startswith(f"{link}: ") and str(target) in msg and "dataset.follow_outside_links" in msg
    assert len(msg.splitlines()) == 1
    sc = load_scene(root, 0, follow_outside_links=True)
    assert getattr(sc, kind)(2).shape[:2] == (H, W)


def test_links_inside_the_dataset_and_a_linked_root_are_followed(tmp_path):
    """Only where a file resolves matters: a link to another file of the dataset, or a dataset root
    that is itself a link, is read as usual."""
    real = tmp_path / "ds"
    truth = write_scene(real)
    link = _cam(real) / "rgb" / "0002.png"
    link.unlink()
    link.symlink_to(_cam(real) / "rgb" / "0001.png")
    alias = tmp_path / "alias"
    alias.symlink_to(real)
    sc = load_scene(alias, 0)
    np.testing.assert_array_equal(sc.rgb(2), truth["rgb"][1])


@pytest.mark.parametrize("what", ["model", "scene file", "scene folder"])
def test_scene_files_and_models_linked_out_of_the_dataset_are_refused(tmp_path, what):
    root = tmp_path / "ds"
    write_scene(root)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    if what == "model":
        link = root / "models" / "007"
    elif what == "scene file":
        link = _cam(root) / "camK.npy"
    else:
        link = root / "scenes" / "scene_0000"
    shutil.move(str(link), str(outside / link.name))
    link.symlink_to(outside / link.name)
    with pytest.raises(DatasetError, match="outside the dataset root") as exc:
        load_scene(root, 0)
    assert str(link) in str(exc.value)
    assert load_scene(root, 0, follow_outside_links=True).object_ids == [3, 7]


def test_a_first_image_that_is_not_a_png_is_a_dataset_error(scene_root):
    root, _ = scene_root
    first = _cam(root) / "rgb" / "0000.png"
    first.write_text("root:x:0:0:root:/root:/bin/bash\n")
    with pytest.raises(DatasetError, match=f"^{first}: cannot read PNG"):
        load_scene(root, 0)


def test_follow_outside_links_reaches_the_later_stages(tmp_path):
    """``dataset.follow_outside_links`` keys load only when on (default keys unchanged), and the later
    stages, which rebuild the scene from load's artifact, read images under the same rule."""
    from nvsgrasp.config import build_config
    from nvsgrasp.data.graspnet import DatasetError
    from storage import ArtifactStore, codecs
    from tasks.common import SceneInput
    from tasks.keys import load_key
    from tasks.stages import load_task

    root = tmp_path / "ds"
    write_scene(root)
    link = root / "scenes/scene_0000/realsense/rgb/0001.png"
    target = tmp_path / "elsewhere.png"
    link.rename(target)
    link.symlink_to(target)
    off = build_config("smoke").dataset
    on = build_config("smoke", {"dataset": {"follow_outside_links": True}}).dataset
    assert load_key(off) == {"camera": "realsense"} != load_key(on)
    store = ArtifactStore(tmp_path / "art")
    for cfg, follows in ((off, False), (on, True)):
        ref = load_task.fn(str(store.root), "0000", SceneInput(str(root), 0), cfg)
        sc = codecs.read_loaded_scene(store, ref)
        assert sc.follow_outside_links is follows
        if follows:
            assert sc.rgb(1).shape == (6, 8, 3)
        else:
            with pytest.raises(DatasetError, match="outside the dataset root"):
                sc.rgb(1)
