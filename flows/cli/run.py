"""The ``run`` and ``sweep`` commands: the flows in this process, then the run's table."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator

from flows.cli.console import logs_to_file, progress_line, terse_run_failures
from flows.errors import CLIError


@contextlib.contextmanager
def command_log(artifacts: str, command: str, verbose: bool) -> Iterator[str | None]:
    """While open, Prefect's lines below WARNING (and the project's) go to the command's log file
    (storage.runs.command_log_path), named in one line on stderr first; yields its path. With
    ``verbose`` (or a file that cannot be opened) nothing changes and it yields None."""
    if verbose:
        yield None
        return
    from storage.runs import command_log_path

    path = command_log_path(artifacts, command)
    try:
        restore = logs_to_file(path)
    except OSError as exc:
        progress_line(f"log: cannot write {path} ({exc.strerror or exc}); Prefect's lines stay here")
        yield None
        return
    progress_line(f"log: {path} (Prefect's own lines; --verbose shows them here)")
    try:
        yield path
    finally:
        restore()


def cmd_run(args: argparse.Namespace) -> int:
    from nvsgrasp.config import build_config, read_overrides

    # Validate the configuration before anything starts, so a typo fails in a second.
    overrides = read_overrides(args.config, args.set or [])  # the YAML read and --set parsed once
    build_config(args.profile, overrides, source=args.config or "config")
    scenes = _parse_scene_ids(args.scenes)
    from flows.inputs import check_inputs

    check_inputs(args.dataset, scenes, args.num_scenes, args.artifacts)  # before Prefect is imported
    terse_run_failures()
    from flows.nvs_grasp import run_pipeline
    from flows.progress import RunObserver, TerminalProgress

    with command_log(args.artifacts, "run", args.verbose) as log_path:
        observer = RunObserver() if args.quiet else TerminalProgress(sys.stderr)
        result = run_pipeline(
            dataset=args.dataset, scenes=scenes, num_scenes=args.num_scenes, profile=args.profile,
            config=overrides, artifacts=args.artifacts, observer=observer, say=progress_line,
        )
        scenes_doc = result.get("scenes", {})
        failed = {k: v.get("error") for k, v in scenes_doc.items() if v.get("status") != "completed"}
        _print_run_table(result.get("report_dir"))
        for sid, err in failed.items():
            print(f"scene {sid} failed: {err}")
        report_md = f"{result['report_dir'].rstrip('/')}/report.md" if result.get("report_dir") else None
        headline = _headline(report_md)
        if headline:
            print(f"\n{headline}\n")
        print(f"run.json: {result.get('run_json')}")
        if report_md:
            print(f"report:   {report_md}")
        if log_path:
            print(f"log:      {log_path}")
        return 0 if not failed else 1


def _headline(report_md: str | None) -> str | None:
    """report.md's opening paragraph (the verdict and the base reading's gain), without its markdown
    emphasis: what the terminal's final block repeats. None when the report cannot be read."""
    if not report_md:
        return None
    try:
        with open(report_md, encoding="utf-8") as fh:
            text = fh.read(20_000)
    except (OSError, ValueError):
        return None
    paragraphs = [p.strip() for p in text.split("\n\n") if p.strip() and not p.lstrip().startswith("#")]
    return paragraphs[0].replace("**", "") if paragraphs else None


def _parse_grid(text: str) -> dict[str, list] | str:
    """``--grid``: ``demo``, ``full``, JSON, or ``M=1,3 N=0,4,16 strategies=dataset,coverage``."""

    text = text.strip()
    if text.startswith("{"):
        try:
            return json.loads(text)
        except json.JSONDecodeError as exc:
            raise CLIError(f"--grid {text!r}: not valid JSON ({exc})") from None
    if "=" not in text:
        return text
    out: dict[str, list] = {}
    for part in text.replace(";", " ").split():
        key, sep, values = part.partition("=")
        if not sep or not values:
            raise CLIError(f"--grid {text!r}: expected KEY=V1,V2 ... (e.g. M=1,3 N=0,4,16 strategies=dataset)")
        items = [v for v in values.split(",") if v]
        out[key] = [int(v) if v.lstrip("-").isdigit() else v for v in items]
    return out


def cmd_sweep(args: argparse.Namespace) -> int:
    from nvsgrasp.config import build_config, read_overrides

    overrides = read_overrides(args.config, args.set or [])
    build_config(args.profile, overrides, source=args.config or "config")
    scenes, grid = _parse_scene_ids(args.scenes), _parse_grid(args.grid)
    from flows.inputs import check_inputs

    check_inputs(args.dataset, scenes, args.num_scenes, args.artifacts)  # before Prefect is imported
    terse_run_failures()
    from flows.progress import RunObserver, TerminalProgress
    from flows.sweep import run_sweep

    with command_log(args.artifacts, "sweep", args.verbose) as log_path:
        observer = RunObserver() if args.quiet else TerminalProgress(sys.stderr)
        result = run_sweep(dataset=args.dataset, scenes=scenes, num_scenes=args.num_scenes,
                           profile=args.profile, config=overrides, grid=grid,
                           camera_move_s=args.camera_move_s, branch=args.branch, artifacts=args.artifacts,
                           observer=observer, say=progress_line)
        failed = [(p["label"], s, e["error"]) for p in result.get("points", []) for s, e in p["scenes"].items()
                  if e["status"] != "completed"]
        _print_upper_bound(result.get("report_dir"), args.branch)
        for label, sid, err in failed:
            print(f"grid point {label}, scene {sid} failed: {err}")
        print("computed now: " + ", ".join(f"{v} {k}" for k, v in result.get("computed", {}).items()))
        print(f"sweep.json: {result.get('sweep_json')}")
        print(f"report:     {result.get('report_md')}")
        if log_path:
            print(f"log:        {log_path}")
        return 0 if not failed else 1


def _print_upper_bound(report_dir: str | None, branch: str) -> None:
    """The sweep's upper-bound table for ``branch`` (median over scenes), from its Parquet."""
    if not report_dir:
        return
    import pandas as pd

    try:
        ub = pd.read_parquet(f"{report_dir.rstrip('/')}/upper_bound.parquet")
    except (FileNotFoundError, OSError):
        return
    if "branch" in ub.columns:
        ub = ub[ub["branch"] == branch]
    if ub.empty:
        return
    print(f"\nbranch {branch}, median over scenes (the report has every branch):")
    print(ub.drop(columns=["branch"], errors="ignore").to_string(index=False, float_format=lambda v: f"{v:.2f}"))


def _parse_scene_ids(text: str | None) -> list[int] | None:
    if not text:
        return None
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise CLIError(f"--scenes {text!r}: expected comma-separated scene ids, e.g. 0,3,7") from None


def _print_run_table(report_dir: str | None) -> None:
    """A short table: per branch and set, mean FC grasps and coverage over the finished scenes."""
    if not report_dir:
        return
    import pandas as pd

    try:
        counts = pd.read_parquet(f"{report_dir.rstrip('/')}/counts.parquet")
    except (FileNotFoundError, OSError):
        return
    if counts.empty:
        print("no finished scenes")
        return
    n = counts["scene"].nunique()
    print(f"\nmean over {n} scene(s): FC grasps, FC collision-free, covered objects / objects")
    print(f"{'branch':<8} {'set':<11} {'grasps':>8} {'FC':>8} {'FC-cf':>8} {'covered':>8} {'coverage':>9}")
    order = {"raw": 0, "nms": 1, "nms30": 2, "cluster": 3, "real": 0, "nvs": 1, "real+nvs": 2, "oracle": 3,
             "real+oracle": 4}
    g = counts.groupby(["branch", "set"], sort=False).mean(numeric_only=True).reset_index()
    g = g.sort_values(["branch", "set"], key=lambda c: c.map(order).fillna(9))
    for r in g.itertuples():
        print(f"{r.branch:<8} {r.set:<11} {r.n_grasps:>8.1f} {r.n_fc:>8.1f} {r.n_fc_collision_free:>8.1f} "
              f"{r.n_covered:>4.1f}/{r.n_objects:<3.0f} {r.coverage:>9.1%}")


def _flow_options(p, num_scenes_help: str, quiet_help: str) -> None:
    """The options ``run`` and ``sweep`` share: dataset, scenes, artifact root, profile, overrides, quiet, verbose."""
    from nvsgrasp.config import PROFILES

    p.add_argument("--dataset", default="synthetic", help="GraspNet-layout dataset root, or 'synthetic' (default)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--scenes", default=None, help="comma-separated scene ids")
    g.add_argument("--num-scenes", type=int, default=None, help=num_scenes_help)
    p.add_argument("--artifacts", default="./artifacts",
                   help="artifact root, path or fsspec URL (default ./artifacts, in the current folder)")
    p.add_argument("--profile", default="demo", choices=list(PROFILES), help="settings profile (default demo)")
    p.add_argument("--config", default=None, help="YAML file of overrides (sections as in PipelineConfig)")
    p.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override one field (repeatable)")
    p.add_argument("--quiet", action="store_true", help=quiet_help)
    p.add_argument("--verbose", action="store_true",
                   help="Prefect's own log lines (flow run begun, each task run finished, ...) on stderr too; without it "
                        "they go to a log file under <artifacts>/logs/ (named first), and only warnings and errors "
                        "show here")


def add_parsers(sub) -> None:
    """Register ``run`` and ``sweep`` on the ``nvsgrasp`` sub-command parsers."""
    r = sub.add_parser("run", help="run the pipeline in-process (ephemeral Prefect API)",
                       description="Run the nvs-grasp flow in this process and print where run.json and the report are.")
    _flow_options(r, "the first N scenes", "no progress display (Prefect's warnings and errors and the final table stay)")
    r.set_defaults(func=cmd_run)

    w = sub.add_parser("sweep", help="run the sweep over M, N and view strategies in-process (docs/sweep.md)",
                       description="Run the nvs-grasp-sweep flow in this process: the stage graph at every grid "
                                   "point on each scene, sharing the artifact store; then the sweep's report.")
    _flow_options(w, "the first N scenes (default: the profile's)", "no progress display")
    w.add_argument("--grid", default="demo",
                   help="demo (M=1,3 N=0,4,16, all strategies; default), full (M=1,2,3,5 N=0,2,4,8,16,32), JSON, "
                        "or e.g. 'M=1,3 N=0,4,16 strategies=dataset,synthesized,random,coverage'")
    w.add_argument("--camera-move-s", type=float, default=2.0, help="seconds one real camera move takes (default 2)")
    w.add_argument("--branch", default="nms", help="branch the report's curves show (default nms)")
    w.set_defaults(func=cmd_sweep)
