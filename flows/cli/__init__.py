"""The ``nvsgrasp`` command line (README, "The command line").

The command line is the outermost layer: it runs flows and opens the artifact store, so it lives
beside the flows rather than in the pure ``nvsgrasp`` package (which must not import prefect or
storage). Each sub-command imports what it needs when it runs, so ``nvsgrasp --help`` is fast.

Every command exits 0 on success and 2 with a one-line ``nvsgrasp: error: ...`` on bad input.

One module per command group: :mod:`flows.cli.run` (run, sweep), :mod:`flows.cli.data` (synth),
:mod:`flows.cli.detect` (detect, weights), :mod:`flows.cli.artifacts` (artifacts, report),
:mod:`flows.cli.show` (show); :mod:`flows.cli.console` is how they talk to the terminal, and
:mod:`flows.errors` holds the error they raise.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

from flows.cli import artifacts, data, detect, run, show
from flows.cli.console import error_line, one_line_warnings, stdout_gone, stop_on_sigterm
from flows.errors import CLIError

__all__ = ["CLIError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The ``nvsgrasp`` parser; each command module registers its own sub-commands."""
    p = argparse.ArgumentParser(
        prog="nvsgrasp",
        description="Novel-view grasp generation from Gaussian splats: synthetic data, the pipeline, its artifacts.",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in (data, run, detect, artifacts):
        module.add_parsers(sub)
    show.add_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    from nvsgrasp.config import ConfigError
    from nvsgrasp.data.graspnet import DatasetError

    expected: tuple[type[BaseException], ...] = (CLIError, ConfigError, DatasetError, FileNotFoundError, ValueError)
    restore_warnings = None
    if args.command in ("artifacts", "report", "detect", "show"):
        from storage.store import ArtifactError

        # Storage and OS errors (a root that is a file, no write permission) are one line too, and so
        # are warnings (a corrupt artifact, an unreadable run.json that gc went past).
        expected += (ArtifactError, OSError)
        restore_warnings = one_line_warnings()
    if args.command in ("run", "sweep"):
        from flows.errors import ClusterError
        from flows.prefect_server import PrefectServerError
        from storage.store import ArtifactError

        expected += (PrefectServerError, ArtifactError, ClusterError)
        stop_on_sigterm()  # terse_run_failures: in the command, once its inputs are checked (it loads Prefect)
    try:
        status = func(args)
        sys.stdout.flush()  # here, so a reader gone before the last buffered line is seen below
        return status
    except BrokenPipeError:
        if not stdout_gone():
            raise
        # The reader of the output went away (`nvsgrasp artifacts gc | head`): stop quietly, as Unix
        # tools do on SIGPIPE (status 128 + 13), and keep Python's exit-time flush from complaining.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except expected as exc:
        print(f"nvsgrasp: error: {error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("nvsgrasp: interrupted", file=sys.stderr)
        return 130
    finally:
        if restore_warnings:
            restore_warnings()
