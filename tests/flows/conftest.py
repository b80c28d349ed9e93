"""Fixtures of the flow tests: one Prefect test server per session, one smoke dataset per session."""

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def prefect_api(tmp_path_factory):
    """A temporary Prefect server for the session, in a Prefect home of its own (seconds to start, so
    once): the one ``nvsgrasp run`` starts, which cannot outlive this process."""
    from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings

    from flows.prefect_server import prefect_api as serve

    home = tmp_path_factory.mktemp("prefect-home")
    with temporary_settings(updates={PREFECT_HOME: str(home)}, restore_defaults={PREFECT_API_URL}), serve() as url:
        yield url


@pytest.fixture(scope="session")
def smoke_dataset(tmp_path_factory) -> Path:
    """Two synthetic scenes at the smoke profile's image size (GraspNet layout)."""
    from nvsgrasp.config import build_config
    from nvsgrasp.data.synthetic import generate_dataset

    ds = build_config("smoke").dataset
    root = tmp_path_factory.mktemp("smoke-dataset")
    generate_dataset(root, num_scenes=2, seed=0, num_views=256, width=ds.synthetic_width, height=ds.synthetic_height)
    return root
