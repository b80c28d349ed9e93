"""A full artifact root (issue: tracebacks, no run.json, a half-written report): on a real, small tmpfs.

Each case runs a Python script in a user + mount namespace (``unshare``) with a tmpfs of a few hundred
KiB mounted at a folder of its own, so the disk really fills (ENOSPC from the kernel); the script
writes what it saw as JSON outside the tmpfs, which vanishes with the namespace.
"""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tmpfs_ok(tmp_path_factory) -> None:
    """Skip (with the reason) where user namespaces or tmpfs mounts are not allowed."""
    if shutil.which("unshare") is None:
        pytest.skip("needs unshare(1) (util-linux) to mount a small tmpfs")
    probe = tmp_path_factory.mktemp("probe")
    r = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
                        f"mount -t tmpfs -o size=64k tmpfs {probe}"], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs in a user namespace here: {r.stderr.strip()}")


def on_tmpfs(tmp_path: Path, size: str, code: str, env: dict | None = None, timeout: int = 240) -> dict:
    """Run ``code`` (it gets ``MNT``, the tmpfs, and ``OUT``, a JSON file to fill) and return OUT's content."""
    mnt, out, script = tmp_path / "mnt", tmp_path / "out.json", tmp_path / "script.py"
    mnt.mkdir()
    script.write_text(f"MNT = {str(mnt)!r}\nOUT = {str(out)!r}\n" + textwrap.dedent(code))
    r = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c",
                        f'mount -t tmpfs -o size={size} tmpfs "$1" && exec "$2" "$3"',
                        "sh", str(mnt), sys.executable, str(script)],
                       capture_output=True, text=True, cwd=REPO, timeout=timeout, check=False,
                       env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})})
    assert r.returncode == 0 and out.exists(), f"script failed:\n{r.stdout}\n{r.stderr}"
    return json.loads(out.read_text())


LISTING = """
import json, os
def listing(top):
    return sorted(os.path.relpath(os.path.join(d, n), top) for d, dirs, files in os.walk(top) for n in dirs + files)
"""


def test_a_full_disk_keeps_the_previous_report_and_leaves_no_partial_folder(tmpfs_ok, tmp_path):
    got = on_tmpfs(tmp_path, "256k", LISTING + """
from storage.store import ArtifactStore
from storage.runs import write_files_in
store = ArtifactStore(MNT + "/root")
write_files_in(store, store.root + "/runs/k/report", {"report.md": b"old report"}, "r1")
try:
    write_files_in(store, store.root + "/runs/k/report",
                   {"report.md": b"new report", "fig.png": os.urandom(600_000)}, "r2")
    err = None
except Exception as exc:
    err = [type(exc).__name__, str(exc)]
json.dump({"err": err, "files": listing(MNT + "/root"),
           "report": open(MNT + "/root/runs/k/report/report.md").read()}, open(OUT, "w"))
""")
    assert got["err"] is not None and got["err"][0] == "DiskFull", got
    assert "runs/k/report: no space left on device" in got["err"][1] and "previous report" in got["err"][1]
    assert got["report"] == "old report"  # the previous report, whole
    assert not [f for f in got["files"] if ".partial" in f or ".old" in f], got["files"]


def test_a_full_disk_writing_an_artifact_names_the_root_and_leaves_nothing_behind(tmpfs_ok, tmp_path):
    got = on_tmpfs(tmp_path, "256k", LISTING + """
from storage.store import ArtifactStore
store = ArtifactStore(MNT + "/root")
try:
    store.save("splat", "0000", "00000000000000ab", {"model.npz": os.urandom(600_000)})
    err = None
except Exception as exc:
    err = [type(exc).__name__, str(exc), getattr(exc, "needed", None)]
json.dump({"err": err, "files": listing(MNT + "/root"), "state": store.check("splat", "0000", "00000000000000ab").state},
          open(OUT, "w"))
""")
    assert got["err"] is not None and got["err"][0] == "DiskFull", got
    _name, msg, needed = got["err"]
    assert msg.startswith(f"artifacts {tmp_path / 'mnt' / 'root'}: no space left on device writing 0000/splat/00000000000000ab")
    assert needed >= 600_000
    assert got["state"] == "missing"
    assert got["files"] == ["scenes", "scenes/0000", "scenes/0000/splat"], got["files"]


@pytest.mark.e2e  # a flow run end to end on a real Prefect server (not in `make check`)
def test_a_run_on_a_full_disk_stops_with_one_line_and_writes_run_json(tmpfs_ok, tmp_path, prefect_api, smoke_dataset):
    """The CLI on a root that fills during the first scene: exit 2, one ``nvsgrasp: error:`` line naming
    the root and the space, no traceback, run.json (the scene failed, report null), no report folder."""
    got = on_tmpfs(tmp_path, "200k", LISTING + f"""
import subprocess, sys
r = subprocess.run([sys.executable, "-m", "flows.cli", "run", "--dataset", {str(smoke_dataset)!r}, "--scenes", "0",
                    "--profile", "smoke", "--quiet", "--artifacts", MNT + "/root"], capture_output=True, text=True, check=False)
runs = [f for f in listing(MNT + "/root") if f.endswith("run.json")]
doc = json.load(open(os.path.join(MNT, "root", runs[0]))) if runs else None
json.dump({{"rc": r.returncode, "stderr": r.stderr, "files": listing(MNT + "/root"), "run": doc}}, open(OUT, "w"))
""", env={"PREFECT_API_URL": prefect_api})
    root = tmp_path / "mnt" / "root"
    assert got["rc"] == 2, got["stderr"]
    assert "Traceback" not in got["stderr"], got["stderr"]
    errors = [ln for ln in got["stderr"].splitlines() if ln.startswith("nvsgrasp: error:")]
    assert len(errors) == 1, got["stderr"]
    assert errors[0].startswith(f"nvsgrasp: error: artifacts {root}: no space left on device (") and " free)" in errors[0]
    assert "more" in errors[0] and "run.json (what finished): " in errors[0]
    assert got["run"] is not None, got["files"]
    assert got["run"]["report"] is None
    assert got["run"]["scenes"]["0000"]["status"] == "failed"
    assert "no space left on device" in got["run"]["scenes"]["0000"]["error"]
    assert not [f for f in got["files"] if f.split("/")[-1].startswith(("report", ".report"))], got["files"]
