"""The ``synth`` command: a synthetic dataset in the GraspNet-1Billion layout."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from flows.cli.console import progress_line


def cmd_synth(args: argparse.Namespace) -> int:
    from nvsgrasp.data.synthetic import generate_dataset

    ids = generate_dataset(
        args.out, num_scenes=args.scenes, seed=args.seed, width=args.width, height=args.height,
        num_views=args.views, meshes_dir=args.meshes, depth_noise=args.depth_noise, progress=progress_line,
    )
    print(f"wrote {len(ids)} scene(s) to {Path(args.out).resolve()}")
    if args.summary:
        _print_dataset_summary(Path(args.out), ids)
    return 0


def _print_dataset_summary(root: Path, ids: Sequence[int]) -> None:
    """One line per scene: objects, image size, views, depth coverage of view 0."""
    from nvsgrasp.data.graspnet import load_scene

    print(f"{'scene':>6} {'objects':>8} {'size':>10} {'views':>6} {'obj px (view 0)':>16}  object ids")
    for sid in ids:
        sc = load_scene(root, sid)
        lab = sc.label(0)
        frac = float((lab >= 0).mean())
        print(f"{sid:>6} {len(sc.objects):>8} {sc.width:>4}x{sc.height:<5} {sc.num_views:>6} {frac:>15.1%}  "
              f"{' '.join(str(o.object_id) for o in sc.objects)}")


def add_parsers(sub) -> None:
    """Register ``synth`` on the ``nvsgrasp`` sub-command parsers."""
    s = sub.add_parser("synth", help="write a synthetic dataset in the GraspNet-1Billion layout",
                       description="Generate seeded synthetic tabletop scenes in the GraspNet-1Billion layout.")
    s.add_argument("--out", required=True, help="dataset root to write (scenes/ and models/ go here)")
    s.add_argument("--scenes", type=int, default=2, help="number of scenes (default 2)")
    s.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    s.add_argument("--width", type=int, default=320, help="image width in px (default 320)")
    s.add_argument("--height", type=int, default=180, help="image height in px (default 180)")
    s.add_argument("--views", type=int, default=256, help="views per scene (default 256, as GraspNet)")
    s.add_argument("--meshes", default=None, help="folder of user meshes to use instead of the built-in shapes")
    s.add_argument("--depth-noise", action="store_true", help="RealSense-like depth noise and holes")
    s.add_argument("--summary", action="store_true", help="print a table of the written scenes")
    s.set_defaults(func=cmd_synth)
