"""Fixtures of the flow tests: one Prefect test server per session, one smoke dataset per session."""

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

SMOKE = dict(width=96, height=54)  # nvsgrasp.config.PROFILES["smoke"]


@pytest.fixture(scope="session")
def prefect_api():
    """A temporary Prefect server for the session (prefect.md §3: 9-13 s to start, so once)."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield PREFECT_API_URL.value()


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory) -> Path:
    """Two synthetic scenes at the smoke profile's image size (GraspNet layout)."""
    from nvsgrasp.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("smoke-dataset")
    generate_dataset(root, num_scenes=2, seed=0, num_views=256, **SMOKE)
    return root
