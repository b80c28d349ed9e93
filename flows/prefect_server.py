"""The Prefect API an nvsgrasp command talks to: the user's server, or a temporary one it owns.

``nvsgrasp run`` needs a Prefect API. When ``PREFECT_API_URL`` is set, that server is used (and
checked first, so a dead address is one line, not a traceback). Otherwise nvsgrasp starts a
temporary server of its own instead of Prefect's built-in ephemeral one, for three reasons
(docs/flow.md, "The temporary Prefect server"):

* **Patience.** A first start creates and migrates a SQLite database; on a busy 2-core laptop that
  took about 70 s, and Prefect's ephemeral server gives up after 20 s
  (``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS``). nvsgrasp waits
  :data:`DEFAULT_STARTUP_TIMEOUT_S` unless the user set that variable, and says what it is waiting
  for after a few seconds.
* **No orphans.** The server runs in its own process group, under a small supervisor (this
  module's ``__main__``) that stops it when its parent dies: Linux's parent-death signal
  (``prctl(PR_SET_PDEATHSIG)``) where available, and a watchdog thread that polls the parent PID
  everywhere. ``kill -9`` of the command takes the server with it.
* **Quiet and offline.** Prefect's server analytics are off for the servers nvsgrasp starts
  (unless the user set ``PREFECT_SERVER_ANALYTICS_ENABLED``); the server's own log goes to a file
  under ``$PREFECT_HOME`` and is quoted only when it fails.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Self

#: Seconds to wait for a temporary server when the user did not set STARTUP_TIMEOUT_ENV.
DEFAULT_STARTUP_TIMEOUT_S = 600
STARTUP_TIMEOUT_ENV = "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"
ANALYTICS_ENV = "PREFECT_SERVER_ANALYTICS_ENABLED"
#: After this many seconds of waiting, say why (a first start migrates a new database).
_SAY_WAITING_AFTER_S = 5.0
_PORT_IN_USE_EXIT = 3  # uvicorn's exit status when it cannot bind


class PrefectServerError(RuntimeError):
    """No Prefect API could be reached or started; the message is one line with what to do."""


_WHAT_TO_DO = ("or run a server yourself (`make serve`) and point nvsgrasp at it with "
               "PREFECT_API_URL=http://127.0.0.1:4200/api")


def startup_timeout() -> float:
    """The user's STARTUP_TIMEOUT_ENV if set (a positive number), else DEFAULT_STARTUP_TIMEOUT_S."""
    raw = os.environ.get(STARTUP_TIMEOUT_ENV)
    if raw is None or not raw.strip():
        return float(DEFAULT_STARTUP_TIMEOUT_S)
    try:
        value = float(raw)
    except ValueError:
        raise PrefectServerError(f"{STARTUP_TIMEOUT_ENV}={raw!r}: expected a number of seconds") from None
    if value <= 0:
        raise PrefectServerError(f"{STARTUP_TIMEOUT_ENV}={raw!r}: expected a positive number of seconds")
    return value


def server_env() -> dict[str, str]:
    """The environment of a temporary server: the user's, their Prefect settings, analytics off."""
    from prefect.settings import get_current_settings

    env = {**os.environ, **get_current_settings().to_environment_variables(exclude_unset=True)}
    env.setdefault(ANALYTICS_ENV, "false")
    # As Prefect's own ephemeral server: no UI, ephemeral mode (no background services it does not need).
    env.update({"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"})
    env.pop("PREFECT_API_URL", None)
    return env


def _health(api_url: str, timeout: float) -> str:
    """``ok`` (``/health`` answered 200), ``refused`` (nothing listens there) or ``silent``.

    With the standard library's urllib: a probe costs a fraction of a millisecond of CPU, where
    ``httpx.get`` builds a TLS context per call (about 57 ms of CPU on the 2-core test machine,
    docs/measurements.md), which a start polling 4 times a second took from the starting server."""
    import urllib.error
    import urllib.request

    try:
        with urllib.request.urlopen(f"{api_url}/health", timeout=timeout) as r:
            return "ok" if r.status == 200 else "silent"
    except urllib.error.URLError as exc:
        return "refused" if isinstance(exc.reason, ConnectionRefusedError) else "silent"
    except ConnectionRefusedError:
        return "refused"
    except (OSError, ValueError):  # timeouts, resets, an unparsable answer
        return "silent"


def _healthy(api_url: str, timeout: float = 2.0) -> bool:
    return _health(api_url, timeout) == "ok"


def _free_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return " | ".join(t.strip() for t in text[-lines:])


LOG_PREFIX = "nvsgrasp-server-"


def remove_stale_logs(log_dir: Path) -> list[Path]:
    """Remove the temporary servers' logs (``nvsgrasp-server-<pid>.log``) whose command is no longer
    running: a run killed with ``kill -9`` cannot remove its own. A log whose PID is alive (another
    run, or a reused PID) stays. Returns the logs removed."""
    removed = []
    for log in log_dir.glob(f"{LOG_PREFIX}*.log"):
        pid = log.name[len(LOG_PREFIX):-len(".log")]
        if not pid.isdigit() or int(pid) == os.getpid() or _alive(int(pid)):
            continue
        with contextlib.suppress(OSError):
            log.unlink()
            removed.append(log)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


#: Where a migrated, empty copy of a first start's database is kept (docs/flow.md, "The temporary
#: Prefect server"): ``$NVSGRASP_PREFECT_DB_CACHE``, else ``$XDG_CACHE_HOME/nvsgrasp`` or ``~/.cache/nvsgrasp``.
DB_CACHE_ENV = "NVSGRASP_PREFECT_DB_CACHE"


def _sqlite_db() -> Path | None:
    """The SQLite file of the server's database (``None`` for another database, e.g. PostgreSQL)."""
    from prefect.settings import get_current_settings

    url = get_current_settings().server.database.connection_url
    url = url.get_secret_value() if url is not None else ""
    prefix = "sqlite+aiosqlite:///"
    if not url.startswith(prefix) or ":memory:" in url:
        return None
    return Path(url[len(prefix):].split("?", 1)[0]).expanduser()


def _db_template() -> Path:
    """The empty, migrated database of this Prefect version (migrations differ between versions)."""
    import prefect

    base = os.environ.get(DB_CACHE_ENV) or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache"), "nvsgrasp")
    return Path(base) / f"prefect-{prefect.__version__}.db"


def _sqlite_copy(src: Path, dst: Path) -> bool:
    """Copy a SQLite database consistently (the backup API: safe while a server writes it in WAL
    mode), through a temporary file and an atomic rename. False (and no ``dst``) when it fails."""
    import sqlite3

    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    try:
        dst.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.closing(sqlite3.connect(f"file:{src}?mode=ro", uri=True)) as a, \
                contextlib.closing(sqlite3.connect(tmp)) as b:
            a.backup(b)
            if b.execute("select count(*) from alembic_version").fetchone()[0] != 1:
                raise sqlite3.DatabaseError("no alembic version")
        os.replace(tmp, dst)
        return True
    except (OSError, sqlite3.Error):
        with contextlib.suppress(OSError):
            tmp.unlink()
        return False


def keep_as_template(db: Path) -> bool:
    """Keep ``db``, a database just created and migrated and not used yet (scripts/setup.sh makes one
    in a new Prefect home), as this Prefect version's template, unless there is one; True when the
    template is there afterwards. A later first start on any new home then copies it instead of
    migrating (docs/flow.md, The temporary Prefect server)."""
    template = _db_template()
    return template.is_file() or _sqlite_copy(db, template)


def seed_database() -> tuple[Path | None, bool]:
    """Before a server starts on the current Prefect home: if its SQLite database does not exist yet,
    copy this Prefect version's template there when there is one. Returns the new database's path
    (``None`` when there is one already, or the database is not SQLite) and whether it was copied;
    an existing database is never touched."""
    db = _sqlite_db()
    if db is None or db.exists():
        return None, False
    template = _db_template()
    return db, template.is_file() and _sqlite_copy(template, db)


class TemporaryServer:
    """A Prefect server subprocess on a free loopback port that dies with this process."""

    def __init__(self, log_dir: Path, say: Callable[[str], None] = lambda _m: None) -> None:
        self.log_path = log_dir / f"{LOG_PREFIX}{os.getpid()}.log"
        self.say = say
        self.proc: subprocess.Popen | None = None
        self.port = 0

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api"

    def _spawn(self) -> None:
        self.port = _free_port()
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_logs(self.log_path.parent)
        with open(self.log_path, "wb") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "flows.prefect_server", "--port", str(self.port),
                 "--parent", str(os.getpid())],
                env=server_env(), stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True,  # its own process group: a terminal's Ctrl-C does not hit it mid-run
            )

    def start(self, timeout: float) -> str:
        """Start the server and wait until it answers; returns the API URL.

        A first start on a new home migrates an empty database (about 9 s of a 14 s start on the
        2-core test machine, docs/measurements.md). The first one on this machine keeps a copy of
        its database, migrated and still empty, as this Prefect version's template; later first
        starts begin from a copy of it, and Prefect's own check at start finds nothing to migrate.
        """
        db, seeded = seed_database()
        self._spawn()
        api = self._wait(timeout)
        if db is not None and not seeded and db.is_file():  # no template, or one that could not be read
            _sqlite_copy(db, _db_template())  # answered, so migrated; nothing has used it yet
        return api

    def _wait(self, timeout: float) -> str:
        t0 = time.monotonic()
        said = False
        while True:
            assert self.proc is not None
            code = self.proc.poll()
            if code == _PORT_IN_USE_EXIT:  # someone took the port between our probe and its bind
                self._spawn()
                continue
            if code is not None:
                raise PrefectServerError(
                    f"the temporary Prefect server exited with status {code} before answering "
                    f"({_tail(self.log_path) or 'no output'}; full log {self.log_path}); {_WHAT_TO_DO}")
            if _healthy(self.api_url):
                return self.api_url
            waited = time.monotonic() - t0
            if waited > timeout:
                self.stop(keep_log=True)
                raise PrefectServerError(
                    f"the temporary Prefect server did not answer within {timeout:g} s (log {self.log_path}); "
                    f"set {STARTUP_TIMEOUT_ENV} to wait longer, {_WHAT_TO_DO}")
            if not said and waited > _SAY_WAITING_AFTER_S:
                self.say(f"waiting for the temporary Prefect server on 127.0.0.1:{self.port} (a first start "
                         f"creates its database; up to {timeout:g} s, {STARTUP_TIMEOUT_ENV})")
                said = True
            time.sleep(0.25)

    def stop(self, keep_log: bool = False) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
        if not keep_log:
            with contextlib.suppress(OSError):
                self.log_path.unlink()


def _drain_client() -> None:
    """Hand the server the client's last events and logs before it stops."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    EventsWorker.drain_all(timeout=10)
    APILogWorker.drain_all(timeout=10)


@contextlib.contextmanager
def prefect_api(say: Callable[[str], None] = lambda _m: None) -> Iterator[str]:
    """The API URL for this command, with Prefect's settings pointed at it for the duration.

    ``PREFECT_API_URL`` set: that server, checked to answer. Otherwise a :class:`TemporaryServer`,
    stopped on the way out (and by its supervisor if this process dies first).

    Raises:
        PrefectServerError: the user's server does not answer, or a temporary one did not start.
    """
    from prefect.settings import PREFECT_API_URL, PREFECT_UI_URL, get_current_settings, temporary_settings

    url = get_current_settings().api.url
    if url:
        if not _healthy(url.rstrip("/"), timeout=10):
            raise PrefectServerError(f"PREFECT_API_URL={url}: no Prefect server answers there; start it "
                                     "(`make serve`) or unset PREFECT_API_URL to let nvsgrasp start a temporary one")
        with ServerWatch(url, hint="start it again (`make serve`), or unset PREFECT_API_URL to let nvsgrasp "
                              "start a temporary one"):
            yield url
        return
    home = Path(get_current_settings().home).expanduser()
    server = TemporaryServer(home, say=say)
    previous = os.environ.get("PREFECT_API_URL")
    try:
        api = server.start(startup_timeout())
        os.environ["PREFECT_API_URL"] = api  # for any subprocess this command starts
        say(f"Prefect: a temporary server at {api} for this command only (no UI; it stops when the command "
            "ends). For a UI that stays: `make serve` and PREFECT_API_URL=http://127.0.0.1:4200/api")
        hint = f"the temporary server this command started is gone (its log: {server.log_path})"
        # No UI URL: Prefect would log "View at <url>" for a page this server does not serve and that
        # is gone when the command ends.
        with temporary_settings(updates={PREFECT_API_URL: api, PREFECT_UI_URL: ""}), ServerWatch(api, hint=hint):
            try:
                yield api
            finally:
                _drain_client()
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous
        server.stop()


# ---------------------------------------------------------------------------- a server that goes away
#: A server counts as gone after this many seconds in which every probe was refused (nothing listens
#: on its port any more: it was stopped or killed) ...
LOST_REFUSED_S = 15.0
#: ... or after this many seconds without any answer (a host or network gone; a busy server on a
#: loaded laptop still answers its health check within seconds, so this is generous).
LOST_SILENT_S = 60.0
_PROBE_EVERY_S = 2.0
_PROBE_TIMEOUT_S = 5.0


def is_connection_error(exc: BaseException) -> bool:
    """Whether ``exc`` (or what caused it) is a failure to reach a server (refused, unreachable, timed out)."""
    import httpx

    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, ConnectionError | TimeoutError | httpx.TransportError):
            return True
        e = e.__cause__ or e.__context__
    return False


def _probe(api_url: str) -> str:
    """One probe of the watch: :func:`_health` with the watch's timeout."""
    return _health(api_url, _PROBE_TIMEOUT_S)


class ServerWatch:
    """Probes the Prefect API while a command runs; when it is gone, records what finished and exits.

    Prefect's client retries every call for minutes when its server is gone, and at exit its event
    worker waits seconds per queued event, so a run whose server died would hang (issue: >300 s).
    The watch thread probes ``/health`` every 2 s; after :data:`LOST_REFUSED_S` of refusals (or
    :data:`LOST_SILENT_S` of silence) it calls each recorder registered with :func:`on_server_lost`
    (the flow's: run.json with what finished; each returns a clause for the message), prints one
    ``nvsgrasp: error:`` line naming the server and what to do, and ends the process with status 2
    (``os._exit``: no Prefect exit hook may wait on the dead server). Artifacts are written
    atomically (docs/storage.md), so none is left half-written.
    """

    def __init__(self, api_url: str, hint: str, exit_status: int = 2) -> None:
        self.api_url, self.hint, self.exit_status = api_url.rstrip("/"), hint, exit_status
        self._recorders: list[Callable[[str], str]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="nvsgrasp-server-watch", daemon=True)

    def __enter__(self) -> Self:
        global _WATCH
        _WATCH = self
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        global _WATCH
        self._stop.set()
        self._thread.join(timeout=_PROBE_TIMEOUT_S + 1)
        _WATCH = None

    def _watch(self) -> None:
        refused_since: float | None = None
        silent_since: float | None = None
        while not self._stop.wait(_PROBE_EVERY_S):
            state = _probe(self.api_url)
            now = time.monotonic()
            if state == "ok":
                refused_since = silent_since = None
                continue
            silent_since = silent_since if silent_since is not None else now
            refused_since = (refused_since if refused_since is not None else now) if state == "refused" else None
            if refused_since is not None and now - refused_since >= LOST_REFUSED_S:
                return self._lost(f"connection refused for {now - refused_since:.0f} s")
            if now - silent_since >= LOST_SILENT_S:
                return self._lost(f"no answer for {now - silent_since:.0f} s")
        return None

    def _lost(self, how: str) -> None:
        if self._stop.is_set():
            return
        reason = f"the Prefect server at {self.api_url} stopped answering"
        with self._lock:
            recorders = list(self._recorders)
        clauses = []
        for record in recorders:
            try:
                clauses.append(record(reason))
            except Exception as exc:  # noqa: BLE001 (the line below must still come out)
                clauses.append(f"the run's record could not be written ({type(exc).__name__}: {exc})")
        if not clauses:
            clauses.append("no run had started, so no run record was written")
        line = (f"nvsgrasp: error: {reason} ({how}); {self.hint}; then rerun: what finished is reused; "
                + "; ".join(clauses))
        with contextlib.suppress(Exception):
            sys.stdout.flush()
        print(line, file=sys.stderr, flush=True)
        os._exit(self.exit_status)

    def add(self, record: Callable[[str], str]) -> None:
        with self._lock:
            self._recorders.append(record)

    def remove(self, record: Callable[[str], str]) -> None:
        with self._lock:
            if record in self._recorders:
                self._recorders.remove(record)


_WATCH: ServerWatch | None = None


@contextlib.contextmanager
def on_server_lost(record: Callable[[str], str]) -> Iterator[None]:
    """Register ``record(reason) -> clause`` with the current :class:`ServerWatch` for the duration
    (a no-op when there is none, e.g. a flow run by a worker); it runs on the watch's thread."""
    watch = _WATCH
    if watch is None:
        yield
        return
    watch.add(record)
    try:
        yield
    finally:
        watch.remove(record)


# ---------------------------------------------------------------------------- the supervisor
def _die_with_parent(parent: int) -> None:
    """Stop this process (gracefully, then hard) as soon as ``parent`` is gone."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGTERM)  # uvicorn shuts down on SIGTERM
        time.sleep(15)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def _serve(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m flows.prefect_server")
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--parent", type=int, required=True, help="PID whose death stops this server")
    args = p.parse_args(argv)
    _die_with_parent(args.parent)
    import uvicorn

    uvicorn.run("prefect.server.api.server:create_app", factory=True, host="127.0.0.1", port=args.port,
                log_level="error", lifespan="on")


if __name__ == "__main__":
    _serve()
