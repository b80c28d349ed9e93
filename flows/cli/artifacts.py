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
