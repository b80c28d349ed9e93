"""Memory bounds of detection: every all-pairs step sees at most a configured number of points or
pairs, whatever the input's size, and says so when it subsamples.

The clouds here are small enough to run in seconds; the 5 M-point figures are in bench/bench_memory.py.
"""

from __future__ import annotations

import tracemalloc
import warnings

import numpy as np
import pytest
import trimesh

from nvsgrasp.config import AntipodalConfig, ContactGraspNetConfig, DetectConfig
from nvsgrasp.detect import CloudSubsampledWarning, detect_cloud, get_detector
from nvsgrasp.detect.antipodal import estimate_normals
from nvsgrasp.detect.contact_graspnet import reestimate_width_centre, surface_components


def _patches(n: int, seed: int = 0) -> np.ndarray:
    """Two 25 cm x 25 cm patches at z = 0, 10 cm apart along x, n/2 random points each (float64)."""
    rng = np.random.default_rng(seed)
    half = n // 2
    a = np.c_[rng.uniform(-0.30, -0.05, half), rng.uniform(-0.125, 0.125, half), np.zeros(half)]
    b = np.c_[rng.uniform(0.05, 0.30, n - half), rng.uniform(-0.125, 0.125, n - half), np.zeros(n - half)]
    return np.concatenate([a, b])


def _box_on_plane(n_plane: int, n_box: int, seed: int = 0) -> np.ndarray:
    """A 30 cm x 30 cm plane at z = 0 and a 4 x 6 x 10 cm box standing on it (float32)."""
    rng = np.random.default_rng(seed)
    plane = np.c_[rng.uniform(-0.15, 0.15, (n_plane, 2)), np.zeros(n_plane)]
    box = trimesh.creation.box(extents=(0.04, 0.06, 0.10))
    box.apply_translation((0.0, 0.0, 0.05))
    pts, _ = trimesh.sample.sample_surface(box, n_box, seed=seed)
    return np.concatenate([plane, pts]).astype(np.float32)


def _subsample_warnings(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, CloudSubsampledWarning)]


def test_surface_components_subsamples_above_the_bound():
    cloud = _patches(200_000)
    stats: dict = {}
    with pytest.warns(
        CloudSubsampledWarning,
        match=r"^cloud of 200,000 points subsampled to 20,000 for surface_components \(detect\.contact_graspnet\.reestimate_max_points\)$",
    ):
        labels = surface_components(cloud, 0.01, max_points=20_000, stats=stats)
    assert stats["points"] == 20_000  # the pair search saw only the subsample
    assert labels.shape == (200_000,)
    # Every point is labelled, and the two patches are still two components.
    left = cloud[:, 0] < 0
    assert len(np.unique(labels[left])) == 1 and len(np.unique(labels[~left])) == 1
    assert labels[left][0] != labels[~left][0]


def test_surface_components_batches_its_pairs_without_changing_the_labels():
    # 10 k points in a 10 cm square (~1.6 M linked pairs) beside a sparse far patch.
    rng = np.random.default_rng(1)
    dense = np.c_[rng.uniform(0, 0.1, (10_000, 2)), np.zeros(10_000)]
    far = _patches(2_000, seed=2) + [0.0, 0.5, 0.0]
    cloud = np.concatenate([dense, far])
    whole: dict = {}
    ref = surface_components(cloud, 0.01, batch_pairs=10**9, stats=whole)
    assert whole["batches"] == 1
    batched: dict = {}
    tracemalloc.start()
    try:
        labels = surface_components(cloud, 0.01, batch_pairs=50_000, stats=batched)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(labels, ref)  # the same partition, the same numbering
    assert batched["pairs"] == whole["pairs"] > 1_000_000
    assert batched["batches"] > 10
    # No batch holds more than the budget (or one point's own neighbours, if that is more).
    assert batched["max_batch_pairs"] <= max(50_000, batched["max_point_pairs"])
    # All the pairs at once, as index pairs, would take 16 bytes each; the batched search never
    # holds more than a small fraction of that in numpy arrays.
    assert peak < 0.25 * 16 * whole["pairs"], f"peak traced memory {peak / 2**20:.1f} MiB"


def test_surface_components_keeps_its_pairs_near_the_pair_bound():
    # Pairs grow with the square of the density: a point bound alone does not bound them.
    rng = np.random.default_rng(3)
    dense = np.c_[rng.uniform(0, 0.1, (12_000, 2)), np.zeros(12_000)]  # ~2 M pairs within 1 cm
    stats: dict = {}
    with pytest.warns(
        CloudSubsampledWarning,
        match=r"^cloud of 12,000 points subsampled to [\d,]+ for surface_components, ~2 M pairs within 1 cm "
        r"\(detect\.contact_graspnet\.reestimate_max_pairs\)$",
    ):
        labels = surface_components(dense, 0.01, max_pairs=200_000, stats=stats)
    assert stats["points"] < 12_000 and stats["pairs"] <= 1.2 * 200_000
    assert labels.shape == (12_000,) and len(np.unique(labels)) == 1  # still one surface


def test_reestimation_subsamples_its_cloud_and_still_measures_the_box():
    box = trimesh.creation.box(extents=(0.04, 0.06, 0.10))
    box.apply_translation((0.0, 0.0, 0.05))
    cloud, _ = trimesh.sample.sample_surface(box, 60_000, seed=0)
    c = cloud[np.argmin(np.linalg.norm(cloud - [-0.02, 0, 0.05], axis=1))]
    stats: dict = {}
    with pytest.warns(CloudSubsampledWarning, match=r"^cloud of 60,000 points subsampled to 5,000 for "):
        width, centre, ok = reestimate_width_centre(
            c[None], np.array([[0, 0, -1.0]]), np.array([[1.0, 0, 0]]), cloud, margin_m=0.01,
            max_points=5_000, stats=stats,
        )
    assert stats["points"] == 5_000
    assert ok[0] and width[0] == pytest.approx(0.04 + 0.02, abs=0.004)
    assert centre[0, 0] == pytest.approx(0.0, abs=0.004)


def test_detect_cloud_caps_its_input_and_says_so():
    cloud = _box_on_plane(80_000, 40_000)
    cfg = DetectConfig(detector="antipodal", max_input_points=30_000)
    with pytest.warns(
        CloudSubsampledWarning,
        match=r"^cloud of 120,000 points subsampled to 30,000 for the detector input \(detect\.max_input_points\)$",
    ):
        gs = detect_cloud(cloud, cfg)
    assert len(gs) > 0
    # Below every bound nothing is subsampled and nothing is said.
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        detect_cloud(cloud[::4], DetectConfig(detector="antipodal"))
    assert _subsample_warnings(rec) == []


def test_antipodal_caps_the_voxelised_cloud():
    cloud = _box_on_plane(40_000, 20_000)  # ~6 000 voxels of 4 mm
    pts, _ = estimate_normals(cloud, 0.004, 0.012)
    assert len(pts) > 3_000
    with pytest.warns(CloudSubsampledWarning, match=r"subsampled to 1,500 for antipodal normals \(detect\.antipodal\.max_points\)$"):
        few, few_n = estimate_normals(cloud, 0.004, 0.012, max_points=1_500)
    assert len(few) == len(few_n) == 1_500
    cfg = DetectConfig(detector="antipodal", antipodal=AntipodalConfig(max_points=1_500))
    with pytest.warns(CloudSubsampledWarning, match=r"\(detect\.antipodal\.max_points\)$"):
        get_detector("antipodal").detect(cloud, None, cfg)


@pytest.mark.filterwarnings("ignore:contact_graspnet. input looks out of distribution")
def test_contact_graspnet_caps_the_reestimation_cloud(cgn):
    cloud = _box_on_plane(60_000, 30_000)
    cfg = DetectConfig(device="cpu", contact_graspnet=ContactGraspNetConfig(reestimate_max_points=20_000))
    with pytest.warns(
        CloudSubsampledWarning,
        match=r"^cloud of 90,000 points subsampled to 20,000 for contact_graspnet width re-estimation "
        r"\(detect\.contact_graspnet\.reestimate_max_points\)$",
    ):
        detect_cloud(cloud, cfg)
