"""The nvsgrasp command line: --help everywhere, one-line errors with exit status 2."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

COMMANDS = ["synth", "run", "detect", "artifacts", "report", "weights"]


def nvsgrasp(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], capture_output=True, text=True, cwd=cwd)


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
