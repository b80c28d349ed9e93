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
from nvsgrasp.grasps import GraspSet
from nvsgrasp.postprocess import SETS, nms_indices, pose_nms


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
    """Grasps around the objects: centre near an object's centre, random orientation and width."""
    centres = np.stack([m.world_vertices.mean(axis=0) for m in objects])
    which = rng.integers(0, len(objects), n)
    t = centres[which] + rng.normal(scale=0.015, size=(n, 3))
    a = rng.normal(size=(n, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(a, rng.normal(size=(n, 3)))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    R = np.stack([a, b, np.cross(a, b)], axis=2)
    t = t - 0.02 * a  # centre 2 cm before the object's middle, along the approach
    kinds = np.where(rng.random(n) < 0.3, "real", "novel").astype(object)
    return GraspSet.create(
        rotation=R, translation=t, width=rng.uniform(0.02, 0.1, n), score=rng.random(n),
        depth=rng.choice([0.01, 0.02, 0.03, 0.04], n), view_id=rng.integers(0, 19, n), view_kind=kinds,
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


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grasps", type=int, default=20000, help="grasps evaluated per repeat")
    p.add_argument("--nms-grasps", type=int, default=50000, help="grasps given to pose-NMS")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    print(describe())
    print("note: shared machine (other engineers' jobs running); see the load average above")

    objects = eight_objects(rng)
    faces = sum(len(m.faces) for m in objects)
    g = random_grasps(objects, args.grasps, rng)
    g = g.with_extra(set=np.full(len(g), SETS[2], dtype=object))
    for check in (True, False):
        cfg = EvaluateConfig(check_collision=check)
        evaluate_grasps(g.subset(np.arange(200)), objects, cfg)  # warm-up (imports, BVH build paths)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = evaluate_grasps(g, objects, cfg)
            times.append(time.perf_counter() - t0)
        best = min(times)
        tab = res.table
        print(
            f"evaluate_grasps: {len(g)} grasps, 8 objects ({faces} faces), collision={'on' if check else 'off'}: "
            f"best {best:.3f} s of {args.repeats} -> {len(g) / best:,.0f} grasps/s "
            f"(median {np.median(times):.3f} s); fc {int(tab['fc'].sum())}, "
            f"contacts_found {int(tab['contacts_found'].sum())}"
            + (f", collision {int(tab['collision'].sum())}" if check else "")
        )

    pcfg = PostprocessConfig()
    for label, cfg_deg in (("paper 0.03 m / 15 deg", pcfg.nms_rotation_deg), ("graspnetAPI 0.03 m / 30 deg", 30.0)):
        big = surface_grasps(args.nms_grasps, rng)
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            keep = nms_indices(big.translation, big.rotation, big.score, pcfg.nms_translation_m, math.radians(cfg_deg))
            times.append(time.perf_counter() - t0)
        print(
            f"pose-NMS ({label}): {len(big)} surface grasps -> {len(keep)} kept; "
            f"best {min(times):.3f} s, median {np.median(times):.3f} s of {args.repeats}"
        )
    big = random_grasps(objects, args.nms_grasps, rng)
    t0 = time.perf_counter()
    kept = pose_nms(big, pcfg)
    print(f"pose-NMS (paper) on {len(big)} random-orientation grasps -> {len(kept)} kept: {time.perf_counter() - t0:.3f} s")


if __name__ == "__main__":
    main()
