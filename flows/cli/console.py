"""How the command line talks to its terminal: one-line errors and warnings, a reader that went away,
Prefect's log lines cut short for the failures a command reports itself, Prefect's lines below
WARNING sent to a log file instead of the terminal (unless ``--verbose``), SIGTERM as Ctrl-C."""

from __future__ import annotations

import logging
import sys
import time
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


#: The project's loggers: their INFO records go to the log file too (they would be dropped at the
#: root's WARNING otherwise; Prefect's own loggers are at INFO already).
PROJECT_LOGGERS = ("flows", "tasks", "storage", "nvsgrasp")


class _LogFile(logging.FileHandler):
    """The command's log file; a failed write (a full disk: the file may be under the artifact root)
    is dropped quietly, not printed with a traceback as logging does by default."""

    def handleError(self, record: logging.LogRecord) -> None:
        pass


class _BelowWarning(logging.Filter):
    """Drops what is below WARNING: on Prefect's console handlers while their lines go to the log
    file (a filter survives Prefect setting its handlers' levels again, an incremental dictConfig)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING


def logs_to_file(path: str, verbose: bool = False) -> Callable[[], None]:
    """Prefect's log lines and the project's below WARNING go to the file ``path`` only; WARNING and
    above still reach the console (stderr, or the live display: flows.progress.TerminalProgress).
    With ``verbose``, nothing changes (every line on the console, as without a log file). Returns
    the function that undoes it."""
    if verbose:
        return lambda: None
    from prefect.logging.configuration import ensure_logging_setup
    from prefect.logging.formatters import PrefectFormatter
    from prefect.logging.handlers import PrefectConsoleHandler

    # Prefect sets its handlers up lazily (when prefect.main is first imported, not on `import
    # prefect`); set them up now, so that the console handlers changed below are the ones it uses.
    ensure_logging_setup()

    handler = _LogFile(path, encoding="utf-8")
    handler.setLevel(logging.INFO)
    fmt = "%(asctime)s.%(msecs)03dZ %(levelname)-7s %(name)s - {}%(message)s"
    formatter = PrefectFormatter(fmt.format(""), datefmt="%Y-%m-%dT%H:%M:%S",
                                 flow_run_fmt=fmt.format("Flow run %(flow_run_name)r - "),
                                 task_run_fmt=fmt.format("Task run %(task_run_name)r - "),
                                 defaults={"flow_run_name": None, "task_run_name": None})  # logged outside a run
    formatter.converter = time.gmtime
    handler.setFormatter(formatter)
    root = logging.getLogger()
    # Prefect's loggers propagate to the root (but prefect.extra and prefect._internal, whose own
    # handlers print only what their levels let through); the root is where the file is read from.
    root.addHandler(handler)
    loggers = [root] + [lg for lg in logging.Logger.manager.loggerDict.values() if isinstance(lg, logging.Logger)]
    consoles: list[tuple[logging.Handler, int]] = []
    for lg in loggers:
        for h in lg.handlers:
            if isinstance(h, PrefectConsoleHandler) and all(h is not c for c, _ in consoles):
                consoles.append((h, h.level))
    below = _BelowWarning()
    for h, level in consoles:
        h.setLevel(max(level, logging.WARNING))
        h.addFilter(below)
    levels = []
    for name in PROJECT_LOGGERS:
        lg = logging.getLogger(name)
        if lg.level == logging.NOTSET:
            levels.append(lg)
            lg.setLevel(logging.INFO)

    def restore() -> None:
        for lg in levels:
            lg.setLevel(logging.NOTSET)
        for h, level in consoles:
            h.removeFilter(below)
            h.setLevel(level)
        root.removeHandler(handler)
        try:
            handler.close()
        except OSError:
            pass  # what could not be written (a full disk) is lost

    return restore


#: How long a SIGTERM'd command may take to unwind before it ends at once (:func:`stop_on_sigterm`).
SIGTERM_GRACE_S = 10.0
_WATCHDOG: list = []  # the watchdog's socket pair, kept open (and installed once) for the process's life


def stop_on_sigterm(grace_s: float = SIGTERM_GRACE_S) -> None:
    """SIGTERM unwinds like Ctrl-C (so a temporary Prefect server is stopped on the way out), and the
    process ends within ``grace_s`` seconds of it even when that unwinding never starts.

    It may not: a Python signal handler's exception is raised wherever the main thread happens to be,
    and is lost when that is a finalizer (``__del__``, e.g. asyncio's transports') or C code that
    clears errors; and while a flow runs, the handler that runs is Prefect's own (its
    ``TerminationSignal``), not this one. Both were seen: a SIGTERM'd ``nvsgrasp run`` went on to
    finish its scene (docs/flow.md). So a watchdog thread also hears of every SIGTERM, through the
    interpreter's wakeup file descriptor (written by its C-level handler whichever Python handler is
    set), and ends the process with status 143 (128 + SIGTERM) once ``grace_s`` has passed. The
    temporary server follows its parent on its own (flows.prefect_server's supervisor); artifacts
    are written whole or not at all (storage), so nothing half-written stays behind."""
    import os
    import signal
    import socket
    import threading

    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)
    if _WATCHDOG:
        return
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    try:
        signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    except ValueError:  # not the main thread: no watchdog, the handler alone
        reader.close()
        writer.close()
        return
    _WATCHDOG.extend((reader, writer))

    def watchdog() -> None:
        while True:
            got = reader.recv(64)
            if not got:
                return
            if signal.SIGTERM in got:
                break
        time.sleep(grace_s)
        os.write(2, f"nvsgrasp: terminated (SIGTERM); the command had not stopped {grace_s:g} s later, so it "
                    "ends now\n".encode())
        os._exit(128 + signal.SIGTERM)

    threading.Thread(target=watchdog, name="nvsgrasp-sigterm-watchdog", daemon=True).start()
