"""The nvsgrasp command line: --help everywhere, one-line errors with exit status 2."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

COMMANDS = ["synth", "run", "detect", "artifacts", "report", "weights"]


def nvsgrasp(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], capture_output=True, text=True, cwd=cwd,
                          check=False)


@pytest.mark.parametrize("command", [None, *COMMANDS])
def test_help(command):
    r = nvsgrasp(*([command] if command else []), "--help")
    assert r.returncode == 0 and "usage: nvsgrasp" in r.stdout


def _one_line_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("nvsgrasp: error:"), r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_bad_config_override():
    _one_line_error(nvsgrasp("run", "--set", "views.num_rel=3"), "views.num_rel", "unknown field")
    _one_line_error(nvsgrasp("run", "--set", "views.num_real=-1"), "views.num_real")


def test_bad_config_file(tmp_path):
    _one_line_error(nvsgrasp("run", "--config", str(tmp_path / "x.yaml")), "x.yaml", "not found")


def test_detect_bad_cloud(tmp_path):
    _one_line_error(nvsgrasp("detect", "--cloud", str(tmp_path / "none.npy"), "--out", str(tmp_path / "o.parquet")),
                    "none.npy", "not found")
    np.save(tmp_path / "bad.npy", np.zeros((10, 2)))
    _one_line_error(nvsgrasp("detect", "--cloud", str(tmp_path / "bad.npy"), "--out", str(tmp_path / "o.parquet")),
                    "bad.npy", "(N, 3)")


def test_unknown_command_is_usage_error():
    r = nvsgrasp("fly")
    assert r.returncode == 2 and "invalid choice" in r.stderr


# ---------------------------------------------------------------------------- artifacts and report
RUN_KEY = "82dccf75f7f95df6"
K1, K2 = "1111111111111111", "2222222222222222"


def _artifact_root(tmp_path):
    """An artifact root with two views artifacts and one run that uses the first."""
    from storage import ArtifactStore, write_run

    root = tmp_path / "art"
    store = ArtifactStore(root)
    for k in (K1, K2):
        store.save("views", "0000", k, {"views.parquet": k.encode() * 10})
    write_run(store, {
        "run_key": RUN_KEY, "created": "2099-01-01T00:00:00+00:00", "dataset": "d", "profile": "smoke",
        "config": {}, "report": None,
        "scenes": {"0000": {"status": "completed", "error": None,
                            "artifacts": {"views": {"key": K1, "path": store.ref("views", "0000", K1).uri}}}},
    })
    return root


def _files(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


@pytest.mark.parametrize("args", [
    ["artifacts", "ls"], ["artifacts", "show", "--stage", "views", "--scene", "0000"],
    ["artifacts", "path", "--stage", "views", "--scene", "0000", "--key", K1], ["artifacts", "gc"],
    ["report"], ["report", "--run", RUN_KEY],
])
def test_artifact_root_that_is_a_regular_file(tmp_path, args):
    f = tmp_path / "file"
    f.write_text("x")
    _one_line_error(nvsgrasp(*args, "--artifacts", str(f)), f"{f}: ", "not a directory")
    _one_line_error(nvsgrasp(*args, "--artifacts", str(f / "below")), f"{f}", "not a directory")


def test_gc_stops_on_an_unreadable_run_json(tmp_path):
    root = _artifact_root(tmp_path)
    run_json = root / "runs" / RUN_KEY / "run.json"
    run_json.write_text("garbage{{{")
    before = _files(root)
    for extra in ([], ["--dry-run"]):
        _one_line_error(nvsgrasp("artifacts", "gc", "--artifacts", str(root), *extra), f"{run_json}: ",
                        "not valid JSON", "--ignore-unreadable-runs")
    assert _files(root) == before
    # With the flag gc goes on; with no readable run left, no artifact can be proven unused.
    r = nvsgrasp("artifacts", "gc", "--artifacts", str(root), "--ignore-unreadable-runs")
    assert r.returncode == 0 and str(run_json) in r.stderr and r.stdout.strip() == "", r.stderr
    assert _files(root) == before


def test_gc_cli_removes_what_no_run_uses(tmp_path):
    root = _artifact_root(tmp_path)
    r = nvsgrasp("artifacts", "gc", "--artifacts", str(root))
    assert r.returncode == 0 and r.stdout.split() == ["removed", str(root / "scenes/0000/views" / K2)], r.stderr


@pytest.mark.parametrize("text, words", [("{}", "expected fields"), ("garbage{{{", "not valid JSON")])
def test_report_on_a_bad_run_json(tmp_path, text, words):
    root = _artifact_root(tmp_path)
    run_json = root / "runs" / RUN_KEY / "run.json"
    run_json.write_text(text)
    _one_line_error(nvsgrasp("report", "--artifacts", str(root)), f"{run_json}: ", words)
    _one_line_error(nvsgrasp("report", "--artifacts", str(root), "--run", RUN_KEY), f"{run_json}: ", words)


def test_ls_marks_a_malformed_manifest_and_goes_on(tmp_path):
    import json

    root = _artifact_root(tmp_path)
    mpath = root / "scenes/0000/views" / K1 / "manifest.json"
    for files in ({"views.parquet": 160}, {"../../x": {"size": 1, "sha256": "0" * 64}}):
        doc = json.loads(mpath.read_text())
        doc["files"] = files
        mpath.write_text(json.dumps(doc))
        r = nvsgrasp("artifacts", "ls", "--artifacts", str(root))
        assert r.returncode == 0, r.stderr
        status = {ln.split()[2]: ln.split()[-1] for ln in r.stdout.splitlines()}
        assert status == {K1: "corrupt", K2: "valid"}
        assert str(mpath) in r.stderr


def test_path_warns_on_a_bit_flipped_payload(tmp_path):
    root = _artifact_root(tmp_path)
    payload = root / "scenes/0000/views" / K2 / "views.parquet"
    b = bytearray(payload.read_bytes())
    b[3] ^= 0xFF
    payload.write_bytes(bytes(b))
    for key in ([], ["--key", K2]):
        r = nvsgrasp("artifacts", "path", "--artifacts", str(root), "--stage", "views", "--scene", "0000", *key)
        assert r.returncode == 0 and r.stdout.strip() == str(payload.parent), r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("nvsgrasp: warning:") and "sha256" in lines[0], r.stderr
        assert str(payload) in lines[0]
    r = nvsgrasp("artifacts", "path", "--artifacts", str(root), "--stage", "views", "--scene", "0000", "--key", K1)
    assert r.returncode == 0 and r.stderr == ""
    _one_line_error(nvsgrasp("artifacts", "path", "--artifacts", str(root), "--stage", "views", "--scene", "0000",
                             "--key", "3333333333333333"), "no such artifact")


def _run_unprivileged(*args: str) -> subprocess.CompletedProcess:
    """Run nvsgrasp so that file permissions apply (as root: without the capabilities that override them)."""
    import os
    import shutil

    cmd = [sys.executable, "-m", "flows.cli", *args]
    if os.geteuid() == 0:
        if not shutil.which("setpriv"):
            pytest.skip("running as root without setpriv: cannot drop the permission override")
        cmd = ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner", *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, check=False)


def test_read_only_root(tmp_path):
    root = _artifact_root(tmp_path)
    before = _files(root)
    paths = [root, root / "runs", root / "runs" / RUN_KEY, root / "scenes/0000/views"]
    for p in paths:
        p.chmod(0o555)
    try:
        r = _run_unprivileged("artifacts", "gc", "--artifacts", str(root))
        if r.returncode == 0 and not r.stdout.strip():
            pytest.skip("permissions are not enforced here")
        _one_line_error(r, str(root / "scenes/0000/views"), "ermission denied")
        assert _files(root) == before  # not one payload file lost
        r = _run_unprivileged("report", "--artifacts", str(root))
        _one_line_error(r, str(root / "runs" / RUN_KEY), "ermission denied")
        r = _run_unprivileged("artifacts", "ls", "--artifacts", str(root))
        assert r.returncode == 0 and len(r.stdout.splitlines()) == 2, r.stderr
    finally:
        for p in paths:
            p.chmod(0o755)


def test_detect_cloud_that_is_not_a_plain_array(tmp_path):
    out = str(tmp_path / "o.parquet")
    np.save(tmp_path / "pickled.npy", np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    _one_line_error(nvsgrasp("detect", "--cloud", str(tmp_path / "pickled.npy"), "--out", out),
                    f"--cloud {tmp_path / 'pickled.npy'}: ")
    (tmp_path / "garbage.npy").write_bytes(b"\x93NUMPY garbage" * 10)
    _one_line_error(nvsgrasp("detect", "--cloud", str(tmp_path / "garbage.npy"), "--out", out),
                    f"--cloud {tmp_path / 'garbage.npy'}: ")
    np.savez(tmp_path / "arch.npz", a=np.zeros((3, 3)))
    _one_line_error(nvsgrasp("detect", "--cloud", str(tmp_path / "arch.npz"), "--out", out),
                    f"--cloud {tmp_path / 'arch.npz'}: ")
    np.save(tmp_path / "nan.npy", np.full((5, 3), np.nan))
    _one_line_error(nvsgrasp("detect", "--cloud", str(tmp_path / "nan.npy"), "--out", out),
                    f"--cloud {tmp_path / 'nan.npy'}: ", "non-finite")
    np.save(tmp_path / "cloud.npy", np.zeros((10, 3)))
    (tmp_path / "pose.npy").write_bytes(b"junk")
    _one_line_error(nvsgrasp("detect", "--cloud", str(tmp_path / "cloud.npy"), "--cam-pose", str(tmp_path / "pose.npy"),
                             "--out", out), f"--cam-pose {tmp_path / 'pose.npy'}: ")


@pytest.mark.parametrize("extra", [0, 400])
def test_a_reader_that_went_away_ends_the_command_quietly(tmp_path, extra):
    """``nvsgrasp artifacts ls | head``: the reader closes the pipe; the command stops with SIGPIPE's
    status (141) and says nothing (it printed "nvsgrasp: error: [Errno 32] Broken pipe"). Two lines
    (buffered, the error comes at the final flush) and 400 more (it comes while printing)."""
    from storage import ArtifactStore

    root = _artifact_root(tmp_path)
    store = ArtifactStore(root)
    for i in range(extra):
        store.save("views", f"{i:04d}", K1, {"views.parquet": b"x"})
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader is gone before the first line
    try:
        r = subprocess.run([sys.executable, "-m", "flows.cli", "artifacts", "ls", "--artifacts", str(root)],
                           stdout=write_end, stderr=subprocess.PIPE, text=True, check=False)
    finally:
        os.close(write_end)
    assert (r.returncode, r.stderr) == (141, "")


# ---------------------------------------------------------------------------- run and sweep: SIGTERM
LOST_SIGTERM = """
import os, signal, sys, time
from flows.cli.console import stop_on_sigterm
stop_on_sigterm(grace_s=1.0)

class Finalized:
    def __del__(self):  # the SIGTERM lands here, so the handler's KeyboardInterrupt is lost
        os.kill(os.getpid(), signal.SIGTERM)
        for _ in range(1000):
            pass

Finalized()
time.sleep(30)
print("still running")
"""


def test_a_sigterm_whose_interrupt_is_lost_still_ends_the_command():
    """A signal handler's exception raised inside a finalizer is printed and dropped ("Exception
    ignored in"): a SIGTERM'd `nvsgrasp run` went on to finish its scene that way (in asyncio's
    transport ``__del__``). The watchdog ends the process anyway, one grace period later, with
    128 + SIGTERM."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    r = subprocess.run([sys.executable, "-c", LOST_SIGTERM], capture_output=True, text=True, cwd=root, timeout=60,
                       check=False)
    assert "Exception ignored in" in r.stderr and "KeyboardInterrupt" in r.stderr, r.stderr  # the interrupt was lost
    assert r.returncode == 143 and "still running" not in r.stdout, (r.returncode, r.stdout, r.stderr)
    assert "nvsgrasp: terminated (SIGTERM)" in r.stderr.splitlines()[-1], r.stderr


# ---------------------------------------------------------------------------- run and sweep: the log file
@pytest.mark.parametrize("verbose", [False, True], ids=["default", "verbose"])
def test_prefect_lines_go_to_the_log_file_and_warnings_to_the_console_too(tmp_path, verbose):
    """`nvsgrasp run` without --verbose: a Prefect INFO line (and the project's) only in the log file,
    a WARNING there and on the console; with --verbose both on the console and no file. Prefect's
    own logging set up as the command has it (Prefect configures it lazily: logs_to_file makes sure)."""
    import io
    import logging
    import warnings

    from prefect.logging.configuration import ensure_logging_setup
    from prefect.logging.handlers import PrefectConsoleHandler
    from rich.console import Console

    from flows.cli.console import logs_to_file

    ensure_logging_setup()  # what logs_to_file does first: the handlers below are the ones it changes
    loggers = [logging.getLogger(), *(lg for lg in logging.Logger.manager.loggerDict.values()
                                      if isinstance(lg, logging.Logger))]
    consoles = list({id(h): h for lg in loggers for h in lg.handlers if isinstance(h, PrefectConsoleHandler)}.values())
    assert consoles, "Prefect set up no console handler"
    saved = [(h, h.console, h.level) for h in consoles]
    stream = io.StringIO()
    for h in consoles:
        h.console = Console(file=stream, width=300)
    path = tmp_path / "logs" / "run.log"
    path.parent.mkdir()
    prefect_level = logging.getLogger("prefect").level
    logging.getLogger("prefect").setLevel(logging.INFO)  # Prefect's default (tests/flows/conftest.py sets WARNING)
    try:
        with warnings.catch_warnings():  # the API handler's "no flow run id" outside a run
            warnings.simplefilter("ignore")
            restore = logs_to_file(str(path), verbose=verbose)
            try:
                task = {"task_run_name": "splat-0", "task_run_id": None}  # what Prefect's run logger adds
                logging.getLogger("prefect.task_runs").info("Finished in state Completed()", extra=task)
                logging.getLogger("prefect.task_runs").warning("Task run failed; retrying", extra=task)
                logging.getLogger("tasks").info("0000/splat: computed artifact 00ab")
            finally:
                restore()
            logging.getLogger("prefect.flow_runs").info("after the command", extra={"flow_run_name": "calm-fox"})
    finally:
        logging.getLogger("prefect").setLevel(prefect_level)
        for h, console, _level in saved:
            h.console = console
    shown = stream.getvalue()
    assert [h.level for h in consoles] == [level for _h, _c, level in saved]  # restored
    assert "Task run failed; retrying" in shown and "after the command" in shown
    if verbose:
        assert "Finished in state Completed()" in shown and not path.exists()
        return
    assert "Finished in state Completed()" not in shown and "computed artifact" not in shown
    lines = path.read_text().splitlines()
    assert len(lines) == 3, lines
    info, warning, ours = lines
    assert info.endswith("INFO    prefect.task_runs - Task run 'splat-0' - Finished in state Completed()"), info
    assert warning.endswith("WARNING prefect.task_runs - Task run 'splat-0' - Task run failed; retrying"), warning
    assert ours.endswith("INFO    tasks - 0000/splat: computed artifact 00ab"), ours
    assert info[:4].isdigit() and info[10] == "T" and info[23] == "Z"  # UTC time to the millisecond
    assert logging.getLogger("tasks").level == logging.NOTSET  # the project's loggers as they were


def test_the_log_file_lives_under_the_artifact_root_or_the_temp_folder(tmp_path):
    import re
    import tempfile

    from storage.runs import command_log_path

    path = command_log_path(str(tmp_path / "art"), "run")
    assert os.path.dirname(path) == str(tmp_path / "art" / "logs") and os.path.isdir(os.path.dirname(path))
    assert re.fullmatch(rf"run-\d{{8}}T\d{{6}}-{os.getpid()}\.log", os.path.basename(path)), path
    remote = command_log_path("memory://nvsgrasp-test-root", "sweep")
    assert os.path.dirname(remote) == os.path.join(tempfile.gettempdir(), "nvsgrasp-logs")
    assert os.path.basename(remote).startswith("sweep-")
    (tmp_path / "file").write_text("x")  # a root below a file: the run's own check reports it
    assert os.path.dirname(command_log_path(str(tmp_path / "file" / "art"), "run")).endswith("nvsgrasp-logs")


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_run_and_sweep_take_verbose(command):
    from flows.cli import build_parser

    assert build_parser().parse_args([command, "--verbose"]).verbose is True
    assert build_parser().parse_args([command]).verbose is False


def test_detect_help_shows_the_rgbd_form():
    r = nvsgrasp("detect", "--help")
    assert r.returncode == 0
    for option in ("--cloud", "--rgbd COLOR DEPTH", "--intrinsics", "--meta", "--depth-scale", "--mask", "--picture",
                   "--glb", "--cam-pose"):
        assert option in r.stdout, option


def test_detect_needs_exactly_one_input(tmp_path):
    out = str(tmp_path / "o.parquet")
    _one_line_error(nvsgrasp("detect", "--out", out), "exactly one of --cloud FILE.npy and --rgbd COLOR DEPTH")
    _one_line_error(nvsgrasp("detect", "--rgbd", str(tmp_path / "c.png"), str(tmp_path / "d.png"), "--out", out),
                    "--intrinsics", "--meta")
    _one_line_error(nvsgrasp("detect", "--rgbd", str(tmp_path / "c.png"), str(tmp_path / "d.png"), "--meta",
                             str(tmp_path / "m.mat"), "--out", out), f"--rgbd COLOR {tmp_path / 'c.png'}: file not found")
