"""Synthetic scene generation time per scene at 320×180 and 1280×720 (256 views each).

Run: ``.venv/bin/python -m bench.bench_synth [--scenes N] [--sizes 320x180,1280x720] [--views 256]``

Prints, per image size, the wall time of each scene (placement, ray casting of all views, PNG /
MAT / XML writing) and a split of one extra scene into its render and write parts, plus the
one-off cost of building the object library. Every run writes into a fresh temporary folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bench._machine import describe


def _render_only(width: int, height: int, views: int) -> tuple[float, float]:
    """Seconds to (set up the ray-casting scene, ray-cast and shade all views) of scene 0, seed 0, no files.

    open3d builds its BVH lazily, on the first cast, so that cost lands in the second figure.
    """
    from nvsgrasp.data import synthetic as S
    from nvsgrasp.data.raycast import prepare_scene, render_views
    from nvsgrasp.data.shapes import procedural_library

    lib = procedural_library()
    rng = np.random.default_rng([0, 0])
    n = min(int(rng.integers(S.OBJECTS_PER_SCENE[0], S.OBJECTS_PER_SCENE[1] + 1)), len(lib))
    pl = S.place_objects(lib, rng, n)
    K = S.scaled_realsense_K(width, height)
    T = S.sweep_camera_poses(views)
    batch = max(1, S.PIXELS_PER_BATCH // (width * height))
    t0 = time.perf_counter()
    prep = prepare_scene([lib[p.object_id].mesh for p in pl], np.stack([p.pose for p in pl]),
                         labels=[p.object_id + 1 for p in pl])
    t1 = time.perf_counter()
    for v0 in range(0, views, batch):
        render_views(prep, K, width, height, T[v0 : v0 + batch])
    return t1 - t0, time.perf_counter() - t1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=2, help="scenes per size (default 2)")
    ap.add_argument("--sizes", default="320x180,1280x720", help="comma-separated WxH (default 320x180,1280x720)")
    ap.add_argument("--views", type=int, default=256, help="views per scene (default 256)")
    args = ap.parse_args()
    print(describe())

    from nvsgrasp.data.shapes import _procedural, procedural_library
    from nvsgrasp.data.synthetic import generate_dataset

    _procedural.cache_clear()
    t0 = time.perf_counter()
    lib = procedural_library()
    print(f"object library: {len(lib)} shapes, {sum(len(o.mesh.faces) for o in lib)} triangles, "
          f"built in {time.perf_counter() - t0:.2f} s (once per process)")
    for size in args.sizes.split(","):
        w, h = (int(x) for x in size.lower().split("x"))
        with tempfile.TemporaryDirectory() as tmp:
            times: list[float] = []
            last = [time.perf_counter()]

            def tick(msg: str, times: list[float] = times, last: list[float] = last) -> None:
                now = time.perf_counter()
                times.append(now - last[0])
                last[0] = now

            root = Path(tmp) / "ds"
            t_all = time.perf_counter()
            generate_dataset(root, num_scenes=args.scenes, width=w, height=h, num_views=args.views, progress=tick)
            total = time.perf_counter() - t_all
            size_mb = sum(p.stat().st_size for p in (root / "scenes").rglob("*") if p.is_file()) / 2**20 / args.scenes
        prep_s, render = _render_only(w, h, args.views)
        print(f"{w}x{h}, {args.views} views: per scene " + ", ".join(f"{t:.1f} s" for t in times)
              + f" (mean {np.mean(times):.1f} s; first includes writing the models); total {total:.1f} s; "
              f"{size_mb:.0f} MiB per scene on disk; of one scene: scene setup {prep_s:.2f} s, ray casting + shading "
              f"{render:.1f} s ({args.views * w * h / render / 1e6:.1f} M rays/s)")
    print(describe())


if __name__ == "__main__":
    main()
