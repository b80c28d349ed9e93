"""Shared fixtures of the detection tests: the real Contact-GraspNet weights, the package's bundled
sample clouds, and small ray-cast tabletop scenes."""

from __future__ import annotations

import os

import pytest

from nvsgrasp.detect import weights


@pytest.fixture(scope="session")
def cgn():
    """(reference module, fast evaluator) with the real weights; skipped if they are not fetched."""
    try:
        weights.weights_path()
    except weights.WeightsError as exc:
        if os.environ.get("CI"):  # set-up fetches the weights; in CI their absence is a failure
            pytest.fail(f"{exc}")
        pytest.skip(f"{exc}")
    from nvsgrasp.detect.contact_graspnet import load_model

    return load_model("cpu")


@pytest.fixture(scope="session")
def samples(cgn):
    """The three bundled samples: dicts of arrays (see nvsgrasp.detect.weights._convert_sample)."""
    return {p.stem: weights.load_sample(p) for p in weights.sample_paths()}


@pytest.fixture(scope="session")
def synthetic_scene(tmp_path_factory):
    """Scene 0 of a small synthetic GraspNet-layout dataset (the project's generator)."""
    from nvsgrasp.data.graspnet import load_scene
    from nvsgrasp.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, num_scenes=1, seed=0, width=640, height=360, num_views=10)
    return load_scene(root, 0)

