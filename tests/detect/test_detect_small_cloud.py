"""A cloud too small for Contact-GraspNet gives no grasps and a warning, not copies of one grasp."""

from __future__ import annotations

import numpy as np
import pytest
from detect_helpers import box_on_table

from nvsgrasp.config import DetectConfig
from nvsgrasp.detect import detect_cloud, get_detector


@pytest.mark.parametrize("n_distinct, copies", [(1, 1), (1, 2048), (50, 41)])
def test_too_few_distinct_points_give_no_grasps(cgn, n_distinct, copies):
    from nvsgrasp.detect.contact_graspnet import MIN_DISTINCT_POINTS

    assert n_distinct < MIN_DISTINCT_POINTS
    rng = np.random.default_rng(0)
    pts = np.repeat(rng.uniform(-0.05, 0.05, (n_distinct, 3)).astype(np.float32), copies, axis=0)
    with pytest.warns(UserWarning, match=rf"{n_distinct} distinct point"):
        gs = get_detector("contact_graspnet").detect(pts, None, DetectConfig(device="cpu"))
    assert len(gs) == 0
    with pytest.warns(UserWarning, match="distinct point"):
        assert len(detect_cloud(pts, DetectConfig(device="cpu"))) == 0


@pytest.mark.filterwarnings("ignore:contact_graspnet. input looks out of distribution")
def test_duplicated_points_do_not_give_duplicate_grasps(cgn):
    # 512 points: duplicates fill the 2048 level-1 centres, and a duplicated centre repeats its grasp.
    pts = box_on_table(256, 256)
    gs = get_detector("contact_graspnet").detect(pts, None, DetectConfig(device="cpu"))
    rows = np.c_[gs.translation, gs.rotation.reshape(len(gs), -1), gs.width]
    assert len(gs) > 0 and len(np.unique(rows, axis=0)) == len(gs)
