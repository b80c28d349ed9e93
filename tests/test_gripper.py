"""nvsgrasp.gripper and nvsgrasp.viz: known-answer gripper geometry, outcome colours, the glTF scene."""

import io

import numpy as np
import pandas as pd
import pytest
import trimesh

from nvsgrasp.evaluate.scene import SceneMesh
from nvsgrasp.grasps import GraspSet
from nvsgrasp.gripper import (
    DEFAULT_SHAPE,
    GRIPPER_FACES,
    GripperShape,
    grasp_categories,
    grasp_colors,
    gripper_boxes,
    gripper_mesh,
    gripper_meshes,
)
from nvsgrasp.viz import OBJECT_COLOR, fuse_views, grasp_scene, project_grippers, scene_glb

# A top-down grasp: approach = -z (down), closing = +x, height = approach x closing = -y.
TOP_DOWN = np.column_stack([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CENTRE = np.array([0.1, 0.2, 0.3])
W, D = 0.06, 0.03


def _one(width=W, depth=D, R=TOP_DOWN, t=CENTRE) -> GraspSet:
    return GraspSet.create(R[None], np.asarray(t)[None], width=width, depth=depth)


def test_default_sizes_are_graspnetapis():
    # graspnetAPI, graspnetAPI/utils/utils.py, plot_gripper_pro_max
    assert (DEFAULT_SHAPE.finger_width, DEFAULT_SHAPE.height, DEFAULT_SHAPE.depth_base, DEFAULT_SHAPE.stem_length) \
        == (0.004, 0.004, 0.02, 0.04)
    with pytest.raises(ValueError, match="GripperShape.height"):
        GripperShape(height=0.0)


def test_gripper_mesh_known_extents_and_orientation():
    mesh = gripper_mesh(_one())
    fw, h, db, stem = 0.004, 0.004, 0.02, 0.04
    assert len(mesh.vertices) == 32 and len(mesh.faces) == 48
    # local x (approach) spans [-(db + fw + stem), d]; world z = 0.3 - x
    # local y (closing) spans [-(w/2 + fw), w/2 + fw]; world x = 0.1 + y
    # local z (height) spans [-h/2, h/2]; world y = 0.2 - z
    lo, hi = mesh.bounds
    np.testing.assert_allclose(lo, [0.1 - (W / 2 + fw), 0.2 - h / 2, 0.3 - D], atol=1e-12)
    np.testing.assert_allclose(hi, [0.1 + (W / 2 + fw), 0.2 + h / 2, 0.3 + db + fw + stem], atol=1e-12)
    np.testing.assert_allclose(mesh.extents, [W + 2 * fw, h, D + db + fw + stem], atol=1e-12)
    # four closed boxes with outward normals: the volume is the sum of the boxes'
    assert mesh.is_watertight
    finger = (D + db + fw) * fw * h
    assert mesh.volume == pytest.approx(2 * finger + W * fw * h + stem * fw * h, rel=1e-9)
    # the finger tips reach translation + depth * approach, their inner faces exactly `width` apart
    tips = mesh.vertices[np.isclose(mesh.vertices[:, 2], 0.3 - D)]
    assert len(tips) == 8  # 4 corners of each finger's tip face
    inner = np.sort(np.unique(np.round(tips[:, 0], 12)))
    np.testing.assert_allclose(inner, [0.1 - W / 2 - fw, 0.1 - W / 2, 0.1 + W / 2, 0.1 + W / 2 + fw], atol=1e-12)


def test_gripper_boxes_table():
    lo, hi = gripper_boxes(np.array([0.08]), np.array([0.01]))
    left, right, palm, stem = zip(lo[0], hi[0])
    np.testing.assert_allclose(left, [[-0.024, -0.044, -0.002], [0.01, -0.04, 0.002]])
    np.testing.assert_allclose(right, [[-0.024, 0.04, -0.002], [0.01, 0.044, 0.002]])
    np.testing.assert_allclose(palm, [[-0.024, -0.04, -0.002], [-0.02, 0.04, 0.002]])
    np.testing.assert_allclose(stem, [[-0.064, -0.002, -0.002], [-0.024, 0.002, 0.002]])


def test_meshes_follow_each_grasp():
    R2 = np.eye(3)  # approach +x, closing +y, height +z
    g = GraspSet.create(np.stack([TOP_DOWN, R2]), [CENTRE, [0.0, 0.0, 0.0]], width=[W, 0.02], depth=[D, 0.0])
    m = gripper_meshes(g, np.array([[1, 2, 3, 255], [4, 5, 6, 255]], np.uint8))
    assert len(m) == 2
    np.testing.assert_allclose(m[1].bounds, [[-0.064, -0.014, -0.002], [0.0, 0.014, 0.002]], atol=1e-12)
    assert (m[0].visual.face_colors == [1, 2, 3, 255]).all() and (m[1].visual.face_colors == [4, 5, 6, 255]).all()
    np.testing.assert_array_equal(m[0].faces, GRIPPER_FACES)


def test_outcome_categories_and_colours():
    fc = np.array([True, True, True, False, False])
    coll = pd.array([False, True, pd.NA, True, pd.NA], dtype="boolean")  # as read from eval.parquet
    cats = grasp_categories(fc, coll)
    assert cats.tolist() == ["fc_free", "fc_colliding", "fc_unchecked", "not_fc", "not_fc"]
    col = grasp_colors(fc, coll)
    assert col.dtype == np.uint8 and col.shape == (5, 4)
    assert tuple(col[0]) == (44, 160, 44, 255)  # green
    assert tuple(col[1]) == (255, 127, 14, 255)  # orange
    assert tuple(col[2]) == (31, 119, 180, 255)  # blue
    assert tuple(col[3]) == tuple(col[4]) == (214, 39, 40, 255)  # red
    assert grasp_categories(fc, None).tolist() == ["fc_unchecked"] * 3 + ["not_fc"] * 2


def test_glb_scene_round_trip():
    box = trimesh.creation.box([0.04, 0.04, 0.1])
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.05]
    objects = [SceneMesh.from_trimesh(3, box, T), SceneMesh.from_trimesh(7, box, np.eye(4))]
    g = GraspSet.create(np.stack([TOP_DOWN] * 3), [[0.1, 0, 0.15], [0, 0, 0.15], [0.05, 0, 0.1]], width=0.05)
    fc, coll = np.array([True, True, False]), np.array([False, True, None], dtype=object)
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (50, 3))
    glb = scene_glb(grasp_scene(objects, g, fc, coll, pts, np.full((50, 3), 128, np.uint8)))
    back = trimesh.load(io.BytesIO(glb), file_type="glb")
    assert sorted(back.geometry) == ["cloud", "grasp_0", "grasp_1", "grasp_2", "object_3", "object_7"]
    assert isinstance(back.geometry["cloud"], trimesh.PointCloud) and len(back.geometry["cloud"].vertices) == 50
    for i, want in enumerate(grasp_colors(fc, coll)):
        assert (back.geometry[f"grasp_{i}"].visual.vertex_colors == want).all()
    assert (back.geometry["object_3"].visual.vertex_colors == OBJECT_COLOR).all()
    node_T = {back.graph[n][1]: back.graph[n][0] for n in back.graph.nodes_geometry}
    np.testing.assert_allclose(node_T["object_3"], T)
    with pytest.raises(ValueError, match="fc: expected 3 values"):
        grasp_scene(objects, g, fc[:2])


def test_projection_culls_back_faces():
    # camera 0.5 m above the grasp looking down (OpenCV: z forward = -z scene, y down = -y scene)
    T_scene_cam = np.eye(4)
    T_scene_cam[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T_scene_cam[:3, 3] = [0.1, 0.2, 0.8]
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    p = project_grippers(_one(), K, T_scene_cam)
    # seen from above the centre: the 4 boxes' faces towards -approach (world +z), and each finger's
    # inner face (the camera is between the fingers); the others face away or are edge-on: 6 faces, 12 triangles
    assert len(p.uv) == 12 and (p.grasp == 0).all()
    assert np.all(np.diff(p.depth) <= 1e-12)  # far to near
    u = p.uv[..., 0]
    # outermost: the fingers' back corners, x = 0.1 -/+ (w/2 + fw), at z = 0.3 + db + fw (depth 0.8 - 0.324)
    edge = 500 * (W / 2 + 0.004) / (0.8 - 0.324)
    np.testing.assert_allclose([u.min(), u.max()], [320 - edge, 320 + edge], atol=1e-9)
    behind = T_scene_cam.copy()
    behind[:3, 3] = [0.1, 0.2, 0.2]  # the gripper reaches past the camera plane: left out
    assert len(project_grippers(_one(), K, behind).uv) == 0


def test_fuse_views_back_projects_into_the_scene_frame():
    K = np.array([[50.0, 0, 8], [0, 50.0, 6], [0, 0, 1]])
    depth = np.full((12, 16), 0.5, np.float32)
    depth[0, 0] = 0  # no depth: no point
    rgb = np.zeros((12, 16, 3), np.uint8)
    rgb[..., 1] = 200
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking down from z = 0.6: the plane lands at z = 0.1
    T[:3, 3] = [0, 0, 0.6]
    pts, cols = fuse_views([depth, depth], [rgb, rgb], K, [T, T])
    assert len(pts) == 2 * (12 * 16 - 1) and pts.dtype == np.float32
    np.testing.assert_allclose(pts[:, 2], 0.1, atol=1e-6)
    assert (cols == [0, 200, 0]).all()
    few, _ = fuse_views([depth], [rgb], K, [T], max_points=40)
    assert len(few) <= 40
