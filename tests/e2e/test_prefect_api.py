"""How `nvsgrasp run` gets its Prefect API, and the one line it prints when it cannot."""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flows.prefect_server import DEFAULT_STARTUP_TIMEOUT_S, PrefectServerError, startup_timeout

ROOT = Path(__file__).resolve().parents[2]
NVSGRASP = [sys.executable, "-m", "flows.cli"]


def _run(tmp_path, *args, **env_over):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(tmp_path / "home"), **env_over)
    t0 = time.monotonic()
    r = subprocess.run([*NVSGRASP, "run", "--profile", "smoke", "--artifacts", str(tmp_path / "art"), *args],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300, check=False)
    return r, time.monotonic() - t0


def _one_error_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    errors = [ln for ln in lines if ln.startswith("nvsgrasp: error: ")]
    assert len(errors) == 1, r.stderr
    return errors[0]


def test_startup_timeout_default_and_user_setting(monkeypatch):
    monkeypatch.delenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", raising=False)
    assert startup_timeout() == DEFAULT_STARTUP_TIMEOUT_S
    monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "45")
    assert startup_timeout() == 45
    for bad in ("soon", "0", "-3"):
        monkeypatch.setenv("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", bad)
        with pytest.raises(PrefectServerError, match="PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"):
            startup_timeout()


def test_a_server_that_does_not_come_up_is_one_line_with_what_to_do(tmp_path):
    r, _ = _run(tmp_path, "--num-scenes", "1", PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="1")
    line = _one_error_line(r)
    assert "did not answer within 1 s" in line and "make serve" in line and "PREFECT_API_URL" in line, line
    assert not list((tmp_path / "home").glob("nvsgrasp-server-*.log")) or "log " in line


def test_a_dead_prefect_api_url_is_one_line(tmp_path):
    r, _ = _run(tmp_path, "--num-scenes", "1", PREFECT_API_URL="http://127.0.0.1:9/api")
    line = _one_error_line(r)
    assert "PREFECT_API_URL=http://127.0.0.1:9/api" in line and "no Prefect server answers" in line, line


@pytest.mark.parametrize("args, expect", [
    (["--dataset", "/no/such/dataset"], "dataset '/no/such/dataset': no such folder"),
    (["--num-scenes", "0"], "num_scenes must be >= 1"),
    (["--scenes", "0,x"], "--scenes '0,x'"),
])
def test_bad_inputs_fail_before_prefect_starts(tmp_path, args, expect):
    # A dead PREFECT_API_URL: had the command talked to Prefect first, it would report that instead.
    r, _seconds = _run(tmp_path, *args, PREFECT_API_URL="http://127.0.0.1:9/api")
    line = _one_error_line(r)
    assert expect in line, line
    assert not (tmp_path / "home").exists() or not list((tmp_path / "home").glob("nvsgrasp-server-*"))


@pytest.mark.parametrize("command", ["run", "sweep"])
def test_bad_inputs_fail_before_prefect_is_imported(tmp_path, command):
    """The checks run before the flow modules load: a typo costs a fraction of a second, not Prefect's import."""
    code = ("import sys\n"
            "from flows.cli import main\n"
            f"rc = main([{command!r}, '--num-scenes', '0', '--artifacts', {str(tmp_path / 'art')!r}])\n"
            "print(rc, sorted(m for m in ('prefect', 'torch', 'flows.nvs_grasp', 'flows.sweep') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, check=False)
    assert "num_scenes must be >= 1" in r.stderr, r.stdout + r.stderr
    assert r.stdout.strip().splitlines()[-1] == "2 []", r.stdout + r.stderr


def test_unknown_scene_ids_fail_before_prefect_starts(tmp_path):
    from nvsgrasp.data.synthetic import generate_dataset

    generate_dataset(tmp_path / "ds", num_scenes=1, seed=0, num_views=256, width=64, height=36)
    r, _ = _run(tmp_path, "--dataset", str(tmp_path / "ds"), "--scenes", "0,999",
                PREFECT_API_URL="http://127.0.0.1:9/api")
    assert "scenes [999]: not in dataset" in _one_error_line(r)


def test_an_artifact_root_that_is_a_file_fails_before_prefect_starts(tmp_path):
    (tmp_path / "afile").write_text("x")
    r, _ = _run_with_root(tmp_path, str(tmp_path / "afile"))
    assert f"{tmp_path / 'afile'}: not a directory" in _one_error_line(r)


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv"), reason="needs root and setpriv")
def test_an_unwritable_artifact_root_fails_before_prefect_starts(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    # as root, without the capabilities that let root write anywhere
    r, _ = _run_with_root(tmp_path, str(ro / "art"), prefix=["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner"])
    assert f"{ro}: not writable (Permission denied)" in _one_error_line(r)


def _run_with_root(tmp_path, root, prefix=()):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_HOME=str(tmp_path / "home"), PREFECT_API_URL="http://127.0.0.1:9/api")
    t0 = time.monotonic()
    r = subprocess.run([*prefix, *NVSGRASP, "run", "--profile", "smoke", "--artifacts", root], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300, check=False)
    return r, time.monotonic() - t0


def test_a_database_made_by_setup_becomes_the_template_once(tmp_path, monkeypatch):
    """scripts/setup.sh keeps the database it migrated in a new home as the template (keep_as_template);
    a template already there is never replaced, and a file that is no migrated database is not kept."""
    import sqlite3

    from flows.prefect_server import DB_CACHE_ENV, _db_template, keep_as_template

    monkeypatch.setenv(DB_CACHE_ENV, str(tmp_path / "cache"))

    def db(path: Path, version: str) -> Path:
        with sqlite3.connect(path) as c:
            c.execute("create table alembic_version (version_num text)")
            c.execute("insert into alembic_version values (?)", (version,))
        return path

    assert not keep_as_template(tmp_path / "missing.db") and not _db_template().exists()
    assert keep_as_template(db(tmp_path / "first.db", "a"))
    assert keep_as_template(db(tmp_path / "second.db", "b"))  # one is there already: kept as it is
    with sqlite3.connect(_db_template()) as c:
        assert c.execute("select version_num from alembic_version").fetchall() == [("a",)]
