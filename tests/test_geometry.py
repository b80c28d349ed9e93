"""Geometry helpers: transforms, quaternions, projection round trip, rotation distance, crop."""

from __future__ import annotations

import numpy as np
import pytest

from nvsgrasp import geometry as g


def _random_pose(rng):
    q = rng.normal(size=4)
    return g.make_pose(g.quat_wxyz_to_matrix(q), rng.normal(size=3))


def test_invert_and_transform():
    rng = np.random.default_rng(0)
    T = _random_pose(rng)
    np.testing.assert_allclose(g.invert(T) @ T, np.eye(4), atol=1e-12)
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(g.transform_points(g.invert(T), g.transform_points(T, p)), p, atol=1e-12)
    Ts = np.stack([_random_pose(rng) for _ in range(3)])
    np.testing.assert_allclose(g.invert(Ts) @ Ts, np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-12)


def test_quaternion_round_trip_and_known_values():
    rng = np.random.default_rng(1)
    R = g.quat_wxyz_to_matrix(rng.normal(size=(50, 4)))
    assert g.is_rotation(R).all()
    np.testing.assert_allclose(g.quat_wxyz_to_matrix(g.matrix_to_quat_wxyz(R)), R, atol=1e-10)
    # 90° about z, scalar first.
    Rz = g.quat_wxyz_to_matrix(np.array([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]))
    np.testing.assert_allclose(Rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    with pytest.raises(ValueError, match="zero norm"):
        g.quat_wxyz_to_matrix(np.zeros(4))


def test_rotation_angle():
    Rz = lambda a: np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    assert g.rotation_angle(np.eye(3), Rz(0.3)) == pytest.approx(0.3)
    assert g.rotation_angle(Rz(0.1), Rz(-0.2)) == pytest.approx(0.3)
    assert g.rotation_angle(np.eye(3), Rz(np.pi)) == pytest.approx(np.pi)  # no symmetry folding
    M = g.pairwise_rotation_angle(np.stack([Rz(0), Rz(1)]), np.stack([Rz(0.5), Rz(0), Rz(2)]))
    np.testing.assert_allclose(M, [[0.5, 0, 2], [0.5, 1, 1]], atol=1e-7)


def test_backproject_project_round_trip():
    K = np.array([[100.0, 0, 31.5], [0, 90.0, 20.0], [0, 0, 1]])
    depth = np.zeros((40, 64), np.float32)
    depth[10, 7] = 0.5
    depth[30, 50] = 1.25
    pts, pix = g.backproject(depth, K)
    assert pts.dtype == np.float32 and list(pix) == [10 * 64 + 7, 30 * 64 + 50]
    # GraspNet convention: x = (u - cx) / fx * z with u the column, no +0.5.
    np.testing.assert_allclose(pts[0], [(7 - 31.5) / 100 * 0.5, (10 - 20) / 90 * 0.5, 0.5], rtol=1e-6)
    uv, z = g.project(pts, K)
    np.testing.assert_allclose(uv, [[7, 10], [50, 30]], atol=1e-4)
    np.testing.assert_allclose(z, [0.5, 1.25], rtol=1e-6)
    mask = np.zeros_like(depth, bool)
    mask[30, 50] = True
    assert len(g.backproject(depth, K, mask)[0]) == 1
    with pytest.raises(ValueError, match="mask: shape"):
        g.backproject(depth, K, mask[:5])


def test_look_at_is_opencv():
    T = g.look_at([0.0, -0.5, 0.5], [0, 0, 0])
    assert g.is_rotation(T[:3, :3])
    np.testing.assert_allclose(T[:3, 2], np.array([0, 0.5, -0.5]) / np.sqrt(0.5), atol=1e-12)  # z forward
    assert T[:3, 1] @ np.array([0, 0, 1.0]) < 0  # image down points away from world up
    p = g.transform_points(g.invert(T), np.array([[0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(p[0, :2], 0, atol=1e-12)


def test_as_pose_errors():
    with pytest.raises(ValueError, match="pose: expected a 4x4"):
        g.as_pose(np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        g.as_pose(bad)
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(ValueError, match="not orthonormal"):
        g.as_pose(bad, "T_scene_cam")


def test_crop_workspace():
    pts = np.array([[0, 0, 0.05], [0, 0, 0.001], [0.6, 0, 0.05], [0, 0, -0.01], [0.2, -0.4, 0.3]])
    np.testing.assert_array_equal(g.crop_workspace(pts), [True, False, False, False, True])
