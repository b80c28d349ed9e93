"""How the command line talks to its terminal: one-line errors and warnings, a reader that went away,
Prefect's log lines cut short for the failures a command reports itself, SIGTERM as Ctrl-C."""

from __future__ import annotations

import sys
from collections.abc import Callable


def progress_line(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)

def stdout_gone() -> bool:
    """Whether stdout is a pipe whose reading end is closed (poll reports an error on it)."""
    import select

    try:
        fd = sys.stdout.fileno()
    except (OSError, ValueError):
        return True
    if not hasattr(select, "poll"):
        return True
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(ev & (select.POLLERR | select.POLLHUP) for _fd, ev in poller.poll(0))


def error_line(exc: BaseException) -> str:
    """One line for an expected error; an OS error as ``<path>: <reason>``."""
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def one_line_warnings() -> Callable[[], None]:
    """Show each warning as one ``nvsgrasp: warning: ...`` line; returns the function that undoes it."""
    import logging
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message).splitlines()[0] if str(message) else category.__name__
        print(f"nvsgrasp: warning: {text}", file=sys.stderr)

    # The storage logger repeats its warnings; without a handler Python would print them a second time.
    storage_log = logging.getLogger("storage")
    null = logging.NullHandler()
    storage_log.addHandler(null)
    previous = warnings.showwarning
    warnings.showwarning = show

    def restore() -> None:
        warnings.showwarning = previous
        storage_log.removeHandler(null)

    return restore


def terse_run_failures() -> None:
    """Prefect logs a task's or flow's exception with its traceback; for the failures the CLI reports
    in one line itself (a full artifact root, a Prefect server gone: flows.prefect_server.ServerWatch),
    the console shows Prefect's line without the traceback, cut to its first 200 characters."""
    import logging

    import prefect  # noqa: F401 (sets up Prefect's log handlers)

    from flows.prefect_server import is_connection_error
    from storage.store import is_disk_full

    # Prefect's event client and its background services log each failed send with the whole event.
    CLIENT_SERVICES = ("prefect.events.clients", "prefect._internal.concurrency")

    class Terse(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            exc = record.exc_info[1] if record.exc_info else None
            if exc is not None and is_disk_full(exc):
                record.exc_info, record.exc_text = None, None
            elif (exc is not None and is_connection_error(exc)) or record.name in CLIENT_SERVICES:
                msg = record.getMessage()
                record.msg, record.args = (msg[:200] + " …" if len(msg) > 200 else msg), ()
                record.exc_info, record.exc_text = None, None
            return True

    # On the loggers that emit the records (Prefect's engines and client workers), not on handlers:
    # Prefect may set its handlers up again during a run, and a logger's filters survive that.
    for name in ("prefect.flow_runs", "prefect.task_runs", "prefect.flow_engine", "prefect.task_engine",
                 *CLIENT_SERVICES):
        lg = logging.getLogger(name)
        if not any(isinstance(f, Terse) for f in lg.filters):
            lg.addFilter(Terse())


def stop_on_sigterm() -> None:
    """SIGTERM unwinds like Ctrl-C (so a temporary Prefect server is stopped on the way out)."""
    import signal

    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)
