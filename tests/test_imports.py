"""Layer rules (DESIGN.md §2), checked by importing in a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys

import pytest

PURE_MODULES = ["nvsgrasp", "nvsgrasp.config", "nvsgrasp.geometry", "nvsgrasp.grasps", "nvsgrasp.views",
                "nvsgrasp.data.graspnet"]


def _loaded_after(stmt: str) -> set[str]:
    code = f"import sys; {stmt}; print('\\n'.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    return {m.split(".")[0] for m in out.split()}


@pytest.mark.parametrize("module", PURE_MODULES)
def test_nvsgrasp_pulls_in_no_orchestration(module):
    loaded = _loaded_after(f"import {module}")
    assert not loaded & {"prefect", "storage", "tasks", "flows"}, loaded & {"prefect", "storage", "tasks", "flows"}


def test_cli_help_is_light():
    loaded = _loaded_after("import flows.cli")
    assert "prefect" not in loaded and "torch" not in loaded
