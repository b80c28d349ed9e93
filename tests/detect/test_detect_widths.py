"""``detect.contact_graspnet.widths``: the network's own widths and centres against the re-estimated
ones, on one synthetic view with the real pretrained network (docs/detect.md, Widths)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nvsgrasp.config import ConfigError, ContactGraspNetConfig, DetectConfig, build_config
from nvsgrasp.detect import get_detector, prepare_view_cloud
from nvsgrasp.detect.base import sample_points
from nvsgrasp.detect.contact_graspnet import SA_CENTRES, WIDTH_CLAMP_M
from tasks.keys import detect_key

VIEW = 0


def _cfg(widths: str | None = None) -> DetectConfig:
    if widths is None:
        return DetectConfig(device="cpu")
    return DetectConfig(device="cpu", contact_graspnet=ContactGraspNetConfig(widths=widths))


@pytest.fixture(scope="module")
def view(cgn, synthetic_scene):
    """(cloud, raw network prediction, input mean) of one view, sampled as ``detect`` samples it."""
    sc = synthetic_scene
    cfg = _cfg()
    pts, _ = prepare_view_cloud(sc.rgb(VIEW), sc.depth(VIEW), sc.K, sc.poses[VIEW], cfg)
    rng = np.random.default_rng(cfg.seed)
    x = pts[sample_points(len(pts), max(cfg.num_points, SA_CENTRES[0]), rng, min_points=SA_CENTRES[0])]
    mean = x.astype(np.float64).mean(0)
    raw = cgn[1](torch.from_numpy((x - mean).astype(np.float32)), rng=rng)
    return pts, raw, mean


@pytest.fixture(scope="module")
def both(view):
    """The view's grasps with each reading, from the same raw prediction."""
    pts, raw, mean = view
    det = get_detector("contact_graspnet")
    return {w: det.grasps_from_raw(raw, mean, pts, _cfg(w)) for w in ("reestimated", "network")}


def _prediction_of(gs, raw) -> np.ndarray:
    """Index of each grasp's level-1 prediction (matched by its score, unique among the kept ones)."""
    score = torch.sigmoid(raw.score_logit).cpu().numpy().astype(np.float64)
    kept = np.flatnonzero(score >= 0.5)
    assert len(np.unique(score[kept])) == len(kept)
    pos = {float(s): i for s, i in zip(score[kept], kept)}
    return np.array([pos[float(s)] for s in gs.score], dtype=np.int64)


def _common(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``a`` and of ``b`` that come from the same prediction (same score)."""
    _, ia, ib = np.intersect1d(a.score, b.score, return_indices=True)
    return ia, ib


def test_default_reading_is_reestimated_and_detect_agrees(view, both, synthetic_scene):
    assert ContactGraspNetConfig().widths == "reestimated"
    assert detect_key(DetectConfig())["contact_graspnet"]["widths"] == "reestimated"
    pts, _, _ = view
    det = get_detector("contact_graspnet")
    for w in (None, "reestimated", "network"):  # detect() = the raw prediction read this way
        ref = both["reestimated" if w is None else w]
        gs = det.detect(pts, None, _cfg(w))
        for field in ("score", "width", "rotation", "translation"):
            np.testing.assert_array_equal(getattr(gs, field), getattr(ref, field))
    # The re-estimated opening is at least the two margins (docs/detect.md, Width and centre re-estimation).
    assert np.all(both["reestimated"].width >= 2 * _cfg().width_margin_m - 1e-12)


def test_network_widths_are_the_width_head_clipped(view, both):
    _, raw, _ = view
    gs = both["network"]
    assert len(gs) > 20
    i = _prediction_of(gs, raw)
    w_raw = raw.width_raw.cpu().numpy().astype(np.float64)[i]
    expected = np.maximum(np.clip(w_raw, -2 * WIDTH_CLAMP_M, WIDTH_CLAMP_M), 0.0)
    np.testing.assert_allclose(gs.width, expected, rtol=0, atol=1e-12)
    assert gs.width.min() >= 0.0 and gs.width.max() <= min(WIDTH_CLAMP_M, _cfg().max_width_m)
    gs.validate(max_width_m=_cfg().max_width_m)
    # Same grasps (same prediction, same rotation), different openings.
    ia, ib = _common(gs, both["reestimated"])
    assert len(ia) > 20
    np.testing.assert_array_equal(gs.rotation[ia], both["reestimated"].rotation[ib])
    dw = np.abs(gs.width[ia] - both["reestimated"].width[ib])
    print(f"{len(ia)} common grasps: mean |dwidth| {dw.mean() * 1000:.1f} mm, "
          f"median widths network {np.median(gs.width) * 1000:.1f} mm, "
          f"re-estimated {np.median(both['reestimated'].width) * 1000:.1f} mm")
    assert dw.mean() > 0.003 and np.mean(dw > 1e-6) > 0.5


def test_network_centres_follow_contact_and_width(view, both):
    _, raw, mean = view
    gs = both["network"]
    i = _prediction_of(gs, raw)
    c = raw.contact.cpu().numpy().astype(np.float64)[i] + mean
    z1 = raw.z1.cpu().numpy().astype(np.float64)[i]
    b = z1 / np.linalg.norm(z1, axis=1, keepdims=True)  # the network's own closing axis (sign included)
    w = np.clip(raw.width_raw.cpu().numpy().astype(np.float64)[i], -2 * WIDTH_CLAMP_M, WIDTH_CLAMP_M)
    # Closing-line centre = contact + w/2 along the network's closing axis: one finger on the contact.
    np.testing.assert_allclose(gs.tip_centers, c + (w / 2)[:, None] * b, rtol=0, atol=1e-9)
    pos = w > 0
    np.testing.assert_allclose(gs.tip_centers[pos] - (gs.width[pos] / 2)[:, None] * b[pos], c[pos], atol=1e-9)
    # The output closing axis is ± the network's (canonical sign), so the jaws close along the same line.
    np.testing.assert_allclose(np.abs(np.sum(gs.closing * b, axis=1)), 1.0, atol=1e-9)
    # The re-estimated centres of the same grasps differ.
    ia, ib = _common(gs, both["reestimated"])
    assert np.mean(np.linalg.norm(gs.tip_centers[ia] - both["reestimated"].tip_centers[ib], axis=1)) > 0.002


def test_network_widths_respect_max_width(view):
    pts, raw, mean = view
    det = get_detector("contact_graspnet")
    full = det.grasps_from_raw(raw, mean, pts, _cfg("network"))
    cap = float(np.median(full.width))
    capped = det.grasps_from_raw(raw, mean, pts, _cfg("network").model_copy(update={"max_width_m": cap}))
    assert 0 < len(capped) < len(full) and capped.width.max() <= cap
    np.testing.assert_array_equal(np.sort(capped.score), np.sort(full.score[full.width <= cap]))


def test_widths_option_is_validated():
    with pytest.raises(ConfigError, match=r"detect\.contact_graspnet\.widths") as exc:
        build_config(sets=["detect.contact_graspnet.widths=bogus"])
    assert "bogus" in str(exc.value)
    cfg = build_config(sets=["detect.contact_graspnet.widths=network"])
    assert cfg.detect.contact_graspnet.widths == "network"
    assert detect_key(cfg.detect) != detect_key(build_config().detect)  # a new detect artifact key
