"""``nvsgrasp show``: one scene of a run as a 3D glTF scene (.glb) to open in any glTF viewer.

The scene holds the objects' meshes at their poses, the point cloud fused from the real views'
RGB-D images, and one parallel-jaw gripper per grasp of the chosen branch and set, coloured by
evaluation outcome (nvsgrasp.gripper: green = force closure and collision-free, orange = force
closure but colliding, blue = force closure with collision not checked, red = not force closure).

Wiring only: the run's artifacts are read through storage, the dataset scene through
nvsgrasp.data, and the scene is assembled and encoded by nvsgrasp.viz; this module writes the
bytes to ``--out``. Imports are lazy so that ``nvsgrasp --help`` stays light.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``show`` on the ``nvsgrasp`` sub-command parsers."""
    s = subparsers.add_parser(
        "show", help="write one scene's objects, real-view cloud and grasps as a 3D .glb",
        description="Write a glTF binary (.glb) scene of one scene of a run: object meshes at their poses, the "
                    "point cloud fused from the real views, and the grippers of one branch and set coloured by "
                    "outcome (green = force closure and collision-free, orange = force closure but colliding, "
                    "blue = force closure, collision not checked, red = not force closure).")
    s.add_argument("--scene", required=True, metavar="ID", help="scene id (e.g. 0 or 0000)")
    s.add_argument("--branch", default="nms", metavar="BRANCH", help="post-processing branch: raw, nms or cluster (default nms)")
    s.add_argument("--set", dest="grasp_set", default="real+nvs", metavar="SET",
                   help="grasp set: real, nvs or real+nvs (default real+nvs)")
    s.add_argument("--artifacts", default="./artifacts", metavar="DIR", help="artifact root (default ./artifacts)")
    s.add_argument("--run", default=None, metavar="RUN_KEY", help="run key (default: the latest run)")
    s.add_argument("--out", required=True, metavar="FILE.glb", help="output .glb file")
    s.add_argument("--max-points", type=int, default=200_000, metavar="N",
                   help="at most this many cloud points (default 200000)")
    s.set_defaults(func=cmd_show)
    return s


def _run_doc(store, run_key: str | None) -> dict:
    from flows.errors import CLIError
    from storage import list_runs, read_run
    from storage.store import ArtifactError

    if run_key is None:
        runs = list_runs(store)
        if not runs:
            raise CLIError(f"--artifacts {store.root}: no runs (no runs/<key>/run.json)")
        return runs[-1]
    try:
        return read_run(store, run_key)
    except (ArtifactError, ValueError) as exc:
        raise CLIError(f"--run {run_key}: {exc}") from None


def cmd_show(args: argparse.Namespace) -> int:
    from flows.errors import CLIError
    from nvsgrasp.grasps import SETS

    out = Path(args.out)
    if out.suffix.lower() != ".glb":
        raise CLIError(f"--out {args.out}: expected a file name ending in .glb")
    if args.grasp_set not in SETS:
        raise CLIError(f"--set {args.grasp_set}: expected one of {', '.join(SETS)}")
    if args.max_points < 0:
        raise CLIError(f"--max-points {args.max_points}: must be >= 0 (0 = no limit)")

    import numpy as np

    from storage import ArtifactStore, scene_dir_name
    from storage.keys import InvalidName
    from storage.store import ArtifactError

    store = ArtifactStore(args.artifacts)
    doc = _run_doc(store, args.run)
    try:
        scene = scene_dir_name(int(args.scene)) if str(args.scene).isdigit() else scene_dir_name(args.scene)
    except InvalidName as exc:
        raise CLIError(f"--scene {args.scene}: {exc}") from None
    entry = doc["scenes"].get(scene)
    if entry is None:
        have = ", ".join(sorted(doc["scenes"])) or "none"
        raise CLIError(f"--scene {args.scene}: not in run {doc['run_key']} (scenes: {have})")
    if entry["status"] != "completed":
        raise CLIError(f"--scene {args.scene}: failed in run {doc['run_key']}: {entry['error']}")
    arts = entry["artifacts"]
    if f"post-{args.branch}" not in arts or f"eval-{args.branch}" not in arts:
        have = ", ".join(sorted(st[len("post-"):] for st in arts if st.startswith("post-")))
        raise CLIError(f"--branch {args.branch}: not in run {doc['run_key']} (branches: {have})")
    refs = {st: store.ref(st, scene, arts[st]["key"]) for st in ("load", "views", "render", f"post-{args.branch}",
                                                                 f"eval-{args.branch}")}
    from nvsgrasp.gripper import CATEGORY_LABELS
    from nvsgrasp.report.visuals import scene_glb
    from storage.bundles import read_scene_artifacts

    try:
        glb, what = scene_glb(read_scene_artifacts(store, scene, refs, [args.branch]), args.branch, args.grasp_set,
                              args.max_points)
    except (ArtifactError, ValueError) as exc:
        raise CLIError(f"--scene {args.scene}: {exc}") from None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(glb)
    except OSError as exc:
        raise CLIError(f"--out {args.out}: cannot write ({exc.strerror or exc})") from None
    cats = what["categories"]
    tally = ", ".join(f"{int(np.sum(cats == c))} {CATEGORY_LABELS[c]}" for c in CATEGORY_LABELS if np.any(cats == c))
    print(f"wrote {out}: {what['objects']} object meshes, {what['points']} cloud points from real views "
          f"{', '.join(map(str, what['real_views']))}, {what['grasps']} grippers ({args.branch}, {args.grasp_set})"
          + (f": {tally}" if tally else ""))
    print("colours: green = force closure, collision-free; orange = force closure, gripper collides; "
          "blue = force closure, collision not checked; red = not force closure")
    return 0
