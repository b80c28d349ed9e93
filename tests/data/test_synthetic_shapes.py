"""The procedural object library and resting poses: watertight, realistic sizes, textured, stable."""

from __future__ import annotations

import fcl
import numpy as np
import pytest
import trimesh

from nvsgrasp.data.shapes import (
    TEXTURE_EDGE_M,
    procedural_library,
    revolve,
    stable_poses,
    table_albedo,
    value_noise,
)
from nvsgrasp.data.synthetic import CLEARANCE_M, place_objects


@pytest.fixture(scope="module")
def library():
    return procedural_library()


def test_library_is_watertight_and_textured(library):
    assert len(library) >= 10
    assert len({o.name for o in library}) == len(library)
    for o in library:
        m = o.mesh
        assert m.is_watertight and m.is_winding_consistent and m.is_volume, o.name
        assert m.volume > 0, o.name
        # Fine enough for the colour pattern to show, and the colours do vary.
        assert m.edges_unique_length.max() <= 1.5 * TEXTURE_EDGE_M, o.name
        rgb = np.asarray(m.visual.vertex_colors)[:, :3].astype(float)
        assert rgb.std(axis=0).mean() > 10, f"{o.name}: colours too uniform for photometric fitting"
        # The collision mesh is the same surface with fewer faces.
        c = o.collision_mesh
        assert len(c.faces) <= len(m.faces)
        assert c.volume == pytest.approx(m.volume, rel=1e-9), o.name
        assert np.allclose(c.bounds, m.bounds, atol=1e-12), o.name


def test_library_has_the_named_kinds_and_realistic_sizes(library):
    names = {o.name for o in library}
    for kind in ("box", "can", "ball", "capsule", "cone", "torus", "mug", "bowl", "bottle", "l_bracket"):
        assert any(kind in n for n in names), kind
    for o in library:
        ext = o.mesh.extents
        assert 0.02 <= ext.min() and ext.max() <= 0.25, f"{o.name}: extents {ext} m"
        assert 20e-6 <= o.mesh.volume <= 3e-3, f"{o.name}: volume {o.mesh.volume * 1e6:.0f} cm^3"
        assert np.allclose(o.mesh.bounds.mean(axis=0), 0, atol=1e-9), "object frame at the box centre"
    by = {o.name: o.mesh for o in library}
    # Handles and holes: the mug, torus and tape roll have genus 1 (Euler number 0).
    for name in ("mug", "torus", "tape_roll"):
        assert by[name].euler_number == 0, name
    assert by["cracker_box"].volume == pytest.approx(0.16 * 0.06 * 0.21)


def test_revolve_cylinder_known_volume():
    r, h = 0.03, 0.1
    v, f, cells = revolve(np.array([[0, 0], [r, 0], [r, h], [0, h]]), sections=64)
    m = trimesh.Trimesh(v, f)
    trimesh.repair.fix_normals(m)
    assert m.is_watertight and len(cells) == len(f)
    # A 64-gon prism: area (n/2) r^2 sin(2 pi / n).
    assert m.volume == pytest.approx(32 * r * r * np.sin(2 * np.pi / 64) * h, rel=1e-9)


def test_stable_poses_known_answers(library):
    by = {o.name: o for o in library}
    for o in library:
        P = o.poses
        assert len(P.transforms) >= 1 and P.probabilities.sum() == pytest.approx(1.0), o.name
        com = o.mesh.center_mass
        for T in P.transforms:
            v = trimesh.transform_points(o.mesh.vertices, T)
            assert v[:, 2].min() == pytest.approx(0.0, abs=1e-9), o.name
            c = T[:3, :3] @ com + T[:3, 3]
            assert np.allclose(c[:2], 0.0, atol=1e-9), o.name
    cube = by["cube"].poses
    assert len(cube.transforms) == 6 and np.allclose(cube.probabilities, 1 / 6, atol=1e-6)
    # A cracker box lies on a large face most often: then its 6 cm axis (object y) is vertical.
    box = by["cracker_box"].poses
    R = box.transforms[np.argmax(box.probabilities)][:3, :3]
    assert abs(R[2, 1]) == pytest.approx(1.0)
    # A cone stands on its base only; a bowl is kept upright; a ball still has rests.
    assert len(by["cone"].poses.transforms) == 1 and by["cone"].poses.transforms[0][2, 2] == pytest.approx(1.0)
    assert all(T[2, 2] == pytest.approx(1.0) for T in by["bowl"].poses.transforms)
    assert len(by["ball"].poses.transforms) > 10


def test_stable_poses_of_a_thin_plate():
    plate = trimesh.creation.box((0.2, 0.1, 0.01))
    P = stable_poses(plate)
    # Standing on a 1 cm edge has a 5 mm margin, which counts; lying flat is far more likely.
    flat = [abs(T[2, 2]) > 0.999 for T in P.transforms]
    assert sum(flat) == 2 and P.probabilities[np.array(flat)].sum() > 0.8


def test_noise_and_table_texture_are_deterministic():
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (1000, 3))
    a, b, c = value_noise(pts, 0.02, 1), value_noise(pts, 0.02, 1), value_noise(pts, 0.02, 2)
    assert np.array_equal(a, b) and not np.allclose(a, c)
    assert a.min() >= 0 and a.max() <= 1 and a.std() > 0.05
    t = table_albedo(pts[:, :2])
    assert t.shape == (1000, 3) and t.min() >= 0 and t.max() <= 1 and t.std(axis=0).mean() > 0.03


def test_place_objects_no_overlap_on_table_reproducible(library):
    for seed in range(3):
        p1 = place_objects(library, np.random.default_rng(seed), 10)
        p2 = place_objects(library, np.random.default_rng(seed), 10)
        assert [p.object_id for p in p1] == [p.object_id for p in p2]
        assert all(np.array_equal(a.pose, b.pose) for a, b in zip(p1, p2))
        assert len(p1) == 10 and len({p.object_id for p in p1}) == 10
        assert [p.object_id for p in p1] == sorted(p.object_id for p in p1)
        objs = []
        for p in p1:
            m = library[p.object_id].collision_mesh
            v = trimesh.transform_points(m.vertices, p.pose)
            assert v[:, 2].min() == pytest.approx(0.0, abs=1e-12)
            bvh = fcl.BVHModel()
            bvh.beginModel(len(m.vertices), len(m.faces))
            bvh.addSubModel(np.asarray(m.vertices, float), np.asarray(m.faces, np.int32))
            bvh.endModel()
            objs.append(fcl.CollisionObject(bvh, fcl.Transform(p.pose[:3, :3], p.pose[:3, 3])))
        for i in range(len(objs)):
            for j in range(i + 1, len(objs)):
                d = fcl.distance(objs[i], objs[j], fcl.DistanceRequest(), fcl.DistanceResult())
                assert d >= CLEARANCE_M * 0.999, (seed, i, j, d)
