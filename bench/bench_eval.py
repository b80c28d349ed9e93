"""Benchmark: evaluation throughput (grasps/s, 8-object scene) and pose-NMS time on 50 k grasps.

Run: ``.venv/bin/python -m bench.bench_eval [--grasps N] [--nms-grasps N] [--repeats R]``.
Prints figures and the machine (bench._machine.describe(), including the load average: on a
shared box the figures are slower than on an idle one).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import trimesh

from bench._machine import describe
from nvsgrasp.config import EvaluateConfig, PostprocessConfig
from nvsgrasp.evaluate import SceneMesh, evaluate_grasps
from nvsgrasp.geometry import make_pose
from nvsgrasp.grasps import SETS, GraspSet
from nvsgrasp.postprocess import nms_indices, pose_nms


def eight_objects(rng: np.random.Generator) -> list[SceneMesh]:
    """8 objects on the table (boxes, cylinders, spheres, a capsule; 80-5k faces), random poses."""
    meshes = [
        trimesh.creation.box(extents=[0.06, 0.04, 0.10]),
        trimesh.creation.box(extents=[0.12, 0.08, 0.05]),
        trimesh.creation.cylinder(radius=0.03, height=0.12, sections=64),
        trimesh.creation.cylinder(radius=0.05, height=0.06, sections=128),
        trimesh.creation.icosphere(subdivisions=4, radius=0.035),
        trimesh.creation.icosphere(subdivisions=3, radius=0.05),
        trimesh.creation.capsule(height=0.08, radius=0.025, count=[32, 32]),
        trimesh.creation.annulus(r_min=0.02, r_max=0.04, height=0.05, sections=64),
    ]
    out = []
    for k, m in enumerate(meshes):
        ang = rng.uniform(0, 2 * math.pi)
        Rz = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0], [0, 0, 1]])
        xy = [(-0.15 + 0.1 * (k % 4)), (-0.06 + 0.12 * (k // 4))]
        z = -m.bounds[0, 2]  # rest on the table
        out.append(SceneMesh.from_trimesh(k, m, make_pose(Rz, [xy[0], xy[1], z])))
    return out


def random_grasps(objects: list[SceneMesh], n: int, rng: np.random.Generator) -> GraspSet:
    """Detector-like grasps: at a random surface point of a random object, approaching against the
    surface normal (perturbed), closing axis random about the approach, opening just wider than the
    object across it (at most 10 cm), depth 1-4 cm,
    so that a fair share is force-closed and a fair share collides (both paths get exercised)."""
    pts, Rs, widths = [], [], []
    per = np.bincount(rng.integers(0, len(objects), n), minlength=len(objects))
    for m, k in zip(objects, per):
        k = int(k)
        tm = trimesh.Trimesh(m.world_vertices, m.faces, process=False)
        p, f = trimesh.sample.sample_surface(tm, 3 * k + 10, seed=int(rng.integers(1 << 31)))
        up = tm.face_normals[f][:, 2] > -0.3  # no grasps from under the table
        p, f = p[up][:k], f[up][:k]
        a = -tm.face_normals[f] + 0.4 * rng.normal(size=(k, 3))
        a[:, 2] = np.minimum(a[:, 2], 0.0)
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        b = np.cross(a, rng.normal(size=(k, 3)))
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        # Open just wider than the object across the closing axis (as a detector would), capped.
        proj = np.einsum("vj,kj->kv", tm.vertices, b)
        span = proj.max(axis=1) - proj.min(axis=1)
        widths.append(np.minimum(span + rng.uniform(0.0, 0.02, k), 0.1))
        mid = 0.5 * (proj.max(axis=1) + proj.min(axis=1))  # centre the jaws on the object
        pts.append(p + (mid - np.einsum("kj,kj->k", p, b))[:, None] * b)
        Rs.append(np.stack([a, b, np.cross(a, b)], axis=2))
    p, R, width = np.concatenate(pts), np.concatenate(Rs), np.concatenate(widths)
    a = R[:, :, 0]
    depth = rng.choice([0.01, 0.02, 0.03, 0.04], n)
    t = p + (0.01 - depth)[:, None] * a  # finger tips 1 cm below the surface point
    perm = rng.permutation(n)
    kinds = np.where(rng.random(n) < 0.3, "real", "novel").astype(object)
    return GraspSet.create(
        rotation=R[perm], translation=t[perm], width=width[perm], score=rng.random(n),
        depth=depth[perm], view_id=rng.integers(0, 19, n), view_kind=kinds,
    )


def surface_grasps(n: int, rng: np.random.Generator) -> GraspSet:
    """50 k-style detector output: grasps on 8 object-sized spheres, approach along the inward normal,
    in-plane angle in 12 bins (graspnet-baseline's), score random -- many near-duplicates for NMS."""
    centres = rng.uniform(-0.2, 0.2, (8, 3))
    centres[:, 2] = 0.05
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = centres[rng.integers(0, 8, n)] + d * rng.uniform(0.03, 0.06, (n, 1))
    a = -d
    y0 = np.stack([-a[:, 1], a[:, 0], np.zeros(n)], axis=1)
    y0 /= np.linalg.norm(y0, axis=1, keepdims=True)
    z0 = np.cross(a, y0)
    ang = rng.integers(0, 12, n) * math.pi / 12
    y = np.cos(ang)[:, None] * y0 + np.sin(ang)[:, None] * z0
    R = np.stack([a, y, np.cross(a, y)], axis=2)
    return GraspSet.create(rotation=R, translation=t, score=rng.random(n), view_kind="real")


def _nms_timings(objects: list, n_grasps: int, repeats: int, rng: np.random.Generator) -> None:
    """Pose-NMS at the paper's and graspnetAPI's angles on surface grasps, then on the evaluation scene's."""
    pcfg = PostprocessConfig()
    for label, cfg_deg in (("paper 0.03 m / 15 deg", pcfg.nms_rotation_deg), ("graspnetAPI 0.03 m / 30 deg", 30.0)):
        big = surface_grasps(n_grasps, rng)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            keep = nms_indices(big.translation, big.rotation, big.score, pcfg.nms_translation_m, math.radians(cfg_deg))
            times.append(time.perf_counter() - t0)
        print(
            f"pose-NMS ({label}): {len(big)} surface grasps -> {len(keep)} kept; "
            f"best {min(times):.3f} s, median {np.median(times):.3f} s of {repeats}"
        )
    big = random_grasps(objects, n_grasps, rng)
    t0 = time.perf_counter()
    kept = pose_nms(big, pcfg)
    print(f"pose-NMS (paper) on {len(big)} grasps of the evaluation scene -> {len(kept)} kept: {time.perf_counter() - t0:.3f} s")



def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grasps", type=int, default=20000, help="grasps evaluated per repeat")
    p.add_argument("--nms-grasps", type=int, default=50000, help="grasps given to pose-NMS")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    print(describe())

    objects = eight_objects(rng)
    g = random_grasps(objects, args.grasps, rng)
    g = g.with_extra(set=np.full(len(g), SETS[2], dtype=object))
    free = None
    # Detector-like grasps (most collide, which ends their fcl checks early), then only the
    # collision-free ones (every broad-phase pair goes to fcl: the slow path), then the same
    # scene with every mesh subdivided to edges <= 4 mm (~10x the faces, closer to GraspNet models).
    dense = [SceneMesh(m.object_id, *trimesh.remesh.subdivide_to_size(m.vertices, m.faces, 0.004)[:2], m.pose)
             for m in objects]
    for label, objs, check, which in (
        ("detector-like", objects, True, "all"), ("detector-like", objects, False, "all"),
        ("collision-free only", objects, True, "free"), ("detector-like, fine meshes", dense, True, "all"),
    ):
        grasp_set = g if which == "all" else free
        cfg = EvaluateConfig(check_collision=check)
        evaluate_grasps(grasp_set.subset(np.arange(200)), objs, cfg)  # warm-up (imports)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = evaluate_grasps(grasp_set, objs, cfg)
            times.append(time.perf_counter() - t0)
        best = min(times)
        tab = res.table
        if free is None:
            free = grasp_set.subset(~tab["collision"].to_numpy(bool))
        faces = sum(len(m.faces) for m in objs)
        print(
            f"evaluate_grasps [{label}]: {len(grasp_set)} grasps, 8 objects ({faces} faces), "
            f"collision={'on' if check else 'off'}: "
            f"best {best:.3f} s of {args.repeats} -> {len(g) / best:,.0f} grasps/s "
            f"(median {np.median(times):.3f} s); fc {int(tab['fc'].sum())}, "
            f"contacts_found {int(tab['contacts_found'].sum())}"
            + (f", collision {int(tab['collision'].sum())}, fc_collision_free {int(tab['fc_collision_free'].sum())}"
               if check else "")
        )

    _nms_timings(objects, args.nms_grasps, args.repeats, rng)

if __name__ == "__main__":
    main()
