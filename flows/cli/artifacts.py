"""The ``artifacts`` and ``report`` commands: the artifact store (ls, show, path, gc) and a run's report."""

from __future__ import annotations

import argparse
import json
import sys

from flows.errors import CLIError


def cmd_artifacts(args: argparse.Namespace) -> int:
    import storage

    if args.action == "ls":
        rows = storage.list_artifacts(args.artifacts, scene=args.scene, stage=args.stage)
        for r in rows:
            print("  ".join(str(r.get(k, "")) for k in ("scene", "stage", "key", "created", "size", "status")))
        for r in rows:
            if r["status"] != "valid":
                print(f"nvsgrasp: warning: {r['problem']}", file=sys.stderr)
        if not rows:
            print(f"no artifacts under {args.artifacts}", file=sys.stderr)
    elif args.action == "show":
        _need(args, "stage", "scene")
        print(json.dumps(storage.show_artifact(args.artifacts, args.stage, args.scene, args.key or "latest"),
                         indent=2, default=str))
    elif args.action == "path":
        _need(args, "stage", "scene")
        print(storage.artifact_path(args.artifacts, args.stage, args.scene, args.key or "latest"))
    elif args.action == "gc":
        removed = storage.gc(args.artifacts, keep_runs=args.keep_runs, dry_run=args.dry_run,
                             ignore_unreadable_runs=args.ignore_unreadable_runs)
        for p in removed:
            print(("would remove " if args.dry_run else "removed ") + str(p))
    return 0


def _need(args: argparse.Namespace, *names: str) -> None:
    missing = [f"--{n}" for n in names if getattr(args, n) in (None, "")]
    if missing:
        raise CLIError(f"artifacts {args.action}: {' and '.join(missing)} required")


def cmd_report(args: argparse.Namespace) -> int:
    import storage

    # Check the root, run.json and write permission before the flow modules (Prefect) load.
    store = storage.ArtifactStore(args.artifacts)
    run_key = args.run or storage.latest_run_key(store)
    storage.read_run(store, run_key)
    problem = store.unwritable(storage.report_dir(store, run_key))
    if problem:
        raise CLIError(problem)
    from flows.nvs_grasp import rebuild_report

    print(rebuild_report(store.root, run_key))
    return 0


def add_parsers(sub) -> None:
    """Register ``artifacts`` and ``report`` on the ``nvsgrasp`` sub-command parsers."""
    from tasks.graph import name_patterns  # no heavy imports: the declared stage graph only

    a = sub.add_parser("artifacts", help="list, show, locate or clean cached artifacts",
                       description="Inspect the artifact store: ls, show (manifest), path (payload folder), gc.")
    a.add_argument("action", choices=["ls", "show", "path", "gc"])
    a.add_argument("--artifacts", default="./artifacts", help="artifact root (default ./artifacts)")
    a.add_argument("--scene", default=None, help="scene id")
    a.add_argument("--stage", default=None, help=f"stage name ({', '.join(name_patterns())}, e.g. post-nms)")
    a.add_argument("--key", default=None, help="artifact key (default: the latest)")
    a.add_argument("--dry-run", action="store_true", help="gc: only list what would be removed")
    a.add_argument("--keep-runs", type=int, default=1,
                   help="gc: keep every artifact used by the newest N runs (default 1)")
    a.add_argument("--ignore-unreadable-runs", action="store_true",
                   help="gc: go on past run and sweep folders whose run.json or sweep.json cannot be read "
                        "(they are kept, but the artifacts they use are not protected)")
    a.set_defaults(func=cmd_artifacts)

    rp = sub.add_parser("report", help="rebuild a run's dataset report",
                        description="Rebuild the reduce outputs (tables, histograms, report.md) of a run.")
    rp.add_argument("--artifacts", default="./artifacts", help="artifact root (default ./artifacts)")
    rp.add_argument("--run", default=None, help="run key (default: the latest run)")
    rp.set_defaults(func=cmd_report)
