"""Input preparation, multi-view detection and the CLI entry point on a ray-cast synthetic scene."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from detect_helpers import box_on_table, object_signed_distance

from nvsgrasp.config import DetectConfig
from nvsgrasp.detect import DETECTORS, detect_cloud, detect_views, get_detector, prepare_view_cloud
from nvsgrasp.geometry import backproject, is_rotation, transform_points

VIEWS = [0, 8]


def test_registry_and_unknown_name():
    assert set(DETECTORS) == {"contact_graspnet", "antipodal", "graspnet_baseline"}
    with pytest.raises(ValueError, match="unknown detector 'nope'; choose one of"):
        get_detector("nope")


def test_prepare_view_cloud_crops_and_samples(synthetic_scene):
    sc = synthetic_scene
    v = VIEWS[0]
    rgb, depth = sc.rgb(v), sc.depth(v)
    cfg = DetectConfig(detector="antipodal", num_points=5000, seed=1)
    pts, cols = prepare_view_cloud(rgb, depth, sc.K, sc.poses[v], cfg)
    assert pts.shape == (5000, 3) and pts.dtype == np.float32 and cols.shape == (5000, 3)
    assert np.all(pts[:, 2] > cfg.workspace_min_height_m)  # the table top is cut away
    assert np.all(np.abs(pts[:, :2]) <= cfg.workspace_half_extent_m)
    assert 0.0 <= cols.min() and cols.max() <= 1.0
    # Seeded: the same seed gives the same sample; points are real back-projected pixels.
    again, _ = prepare_view_cloud(rgb, depth, sc.K, sc.poses[v], cfg)
    np.testing.assert_array_equal(pts, again)
    full = transform_points(sc.poses[v], backproject(depth, sc.K)[0])
    assert np.isin(pts.view([("", pts.dtype)] * 3), full.astype(np.float32).view([("", np.float32)] * 3)).all()
    # Contact-GraspNet keeps the table top (it was trained with it in view).
    cg, _ = prepare_view_cloud(rgb, depth, sc.K, sc.poses[v], cfg.model_copy(update={"detector": "contact_graspnet"}))
    assert np.mean(np.abs(cg[:, 2]) < 0.003) > 0.3
    with pytest.raises(ValueError, match="rgb: expected shape"):
        prepare_view_cloud(rgb[:-1], depth, sc.K, sc.poses[v], cfg)
    with pytest.raises(ValueError, match="T_scene_cam: last row"):
        prepare_view_cloud(rgb, depth, sc.K, np.zeros((4, 4)), cfg)


@pytest.fixture(scope="module", params=["antipodal", "contact_graspnet"])
def detected(request, synthetic_scene):
    if request.param == "contact_graspnet":
        request.getfixturevalue("cgn")  # skips without the weights
    sc = synthetic_scene
    rgbs = np.stack([sc.rgb(v) for v in VIEWS])
    depths = np.stack([sc.depth(v) for v in VIEWS])
    cfg = DetectConfig(detector=request.param, device="cpu")
    gs = detect_views(rgbs, depths, sc.K, sc.poses[VIEWS], np.array(VIEWS), ["real", "novel"], cfg)
    return request.param, cfg, gs


def test_detect_views_provenance_and_validity(detected):
    name, cfg, gs = detected
    assert len(gs) > 20
    gs.validate(max_width_m=0.1)
    assert np.all(is_rotation(gs.rotation))
    assert set(gs.view_id.tolist()) == set(VIEWS)
    assert dict(zip(gs.view_id.tolist(), gs.view_kind.tolist())) == {VIEWS[0]: "real", VIEWS[1]: "novel"}
    assert set(gs.detector.tolist()) == {name}
    assert all(np.sum(gs.view_id == v) <= cfg.max_grasps_per_view for v in VIEWS)
    frame = gs.to_frame()
    assert frame.columns[0] == "score" and {"view_id", "view_kind", "detector"} <= set(frame.columns)


def test_grasp_centres_lie_on_the_objects(detected, synthetic_scene):
    # The closing-line centre (translation + depth·approach) must be inside an object or within
    # 1 cm of its surface, for most grasps: against the true meshes, not the observed cloud.
    name, _, gs = detected
    sd = object_signed_distance(synthetic_scene, gs.tip_centers)
    frac = float(np.mean(sd < 0.01))
    print(f"{name}: {len(gs)} grasps, {frac:.2f} centred on an object")
    assert frac >= 0.8


def test_detect_cloud_in_camera_frame_matches_scene_frame(synthetic_scene):
    sc = synthetic_scene
    v = VIEWS[1]
    pts_cam, _ = backproject(sc.depth(v), sc.K)
    pts_scene = transform_points(sc.poses[v], pts_cam)
    keep = pts_scene[:, 2] > 0.005
    cfg = DetectConfig(detector="antipodal", seed=4)
    a = detect_cloud(pts_cam[keep], cfg, T_scene_cam=sc.poses[v])
    b = detect_cloud(pts_scene[keep].astype(np.float32), cfg)
    assert len(a) > 0 and np.all(a.view_id == -1) and np.all(a.detector == "antipodal")
    np.testing.assert_allclose(a.translation, b.translation, atol=1e-4)
    with pytest.raises(ValueError, match=r"points: expected an \(N, 3\) array"):
        detect_cloud(np.zeros((10, 2)), cfg)
    with pytest.raises(ValueError, match="non-finite"):
        detect_cloud(np.full((10, 3), np.nan), cfg)


def test_contact_graspnet_is_translation_equivariant(cgn, synthetic_scene):
    # The network sees the mean-centred cloud, so moving the input moves the grasps with it.
    sc = synthetic_scene
    cfg = DetectConfig(device="cpu")
    pts, cols = prepare_view_cloud(sc.rgb(VIEWS[0]), sc.depth(VIEWS[0]), sc.K, sc.poses[VIEWS[0]], cfg)
    det = get_detector("contact_graspnet")
    a = det.detect(pts, cols, cfg)
    shift = np.array([0.25, -0.125, 0.0], np.float32)  # exact in float32, keeps the table at z = 0
    b = det.detect(pts + shift, cols, cfg)
    assert len(a) > 0 and abs(len(a) - len(b)) <= 0.1 * len(a)
    # Float rounding of the shifted input can flip a few near-tie FPS choices, so compare as sets.
    from scipy.spatial import cKDTree

    d, _ = cKDTree(a.translation).query(b.translation - shift)
    assert np.mean(d < 2e-3) >= 0.9


@pytest.mark.filterwarnings("ignore:contact_graspnet. input looks out of distribution")
def test_contact_graspnet_on_a_small_cloud(cgn):
    # Fewer points than the 2048 level-1 centres: duplicates fill up, the output stays well-formed.
    pts = box_on_table(700, 800)
    gs = get_detector("contact_graspnet").detect(pts, None, DetectConfig(device="cpu", num_points=1024))
    gs.validate()
    assert np.all(gs.tip_centers[:, 2] > 0)


def test_each_view_alone_gives_its_grasps_of_the_batch(detected, synthetic_scene):
    """The detect stage detects one image at a time (its per-view artifacts): each view's grasps must be
    what it gets in a call over all views (its own seed, nothing shared between views)."""
    from nvsgrasp.grasps import concat

    _, cfg, gs = detected
    sc = synthetic_scene
    alone = concat([detect_views(sc.rgb(v)[None], sc.depth(v)[None], sc.K, sc.poses[[v]], np.array([v]), [kind], cfg)
                    for v, kind in zip(VIEWS, ["real", "novel"])])
    pd.testing.assert_frame_equal(alone.to_frame(), gs.to_frame())


@pytest.mark.parametrize("widths", ["reestimated", "network"])
def test_a_stored_network_pass_gives_the_grasps_of_detect(cgn, synthetic_scene, widths):
    """The detect stage caches one network pass per image and derives each reading's grasps from it
    (tasks.stages.DETECT_NET): through its NPZ payload, the derived grasps must be bit for bit what
    the detector gives on the image, for either widths rule, and one pass must serve both rules."""
    from nvsgrasp.detect import grasps_from_network_pass, has_network_pass, view_network_pass
    from nvsgrasp.detect.base import view_seed, with_provenance
    from storage import codecs

    sc, v = synthetic_scene, VIEWS[0]
    cfg = DetectConfig(device="cpu", num_points=4096, contact_graspnet={"widths": widths})
    other = cfg.model_copy(update={"contact_graspnet": cfg.contact_graspnet.model_copy(
        update={"widths": "network" if widths == "reestimated" else "reestimated"})})
    assert has_network_pass(cfg) and not has_network_pass(DetectConfig(detector="antipodal"))
    vcfg = cfg.model_copy(update={"seed": view_seed(cfg.seed, v)})
    pts, cols = prepare_view_cloud(sc.rgb(v), sc.depth(v), sc.K, sc.poses[v], vcfg)
    direct = with_provenance(get_detector("contact_graspnet").detect(pts, cols, vcfg), v, "real", "contact_graspnet")
    npass = view_network_pass(sc.rgb(v), sc.depth(v), sc.K, sc.poses[v], v, other, None)  # made under the other rule
    stored = codecs.decode_arrays(codecs.encode_network_pass(npass)["network.npz"], "network.npz")
    derived = grasps_from_network_pass(stored, sc.rgb(v), sc.depth(v), sc.K, sc.poses[v], v, "real", cfg)
    assert len(direct) > 0
    for name in ("rotation", "translation", "width", "score", "depth", "view_id"):
        a, b = np.asarray(getattr(direct, name)), np.asarray(getattr(derived, name))
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    empty = view_network_pass(sc.rgb(v), np.zeros_like(sc.depth(v)), sc.K, sc.poses[v], v, cfg, None)
    assert len(grasps_from_network_pass(empty, sc.rgb(v), np.zeros_like(sc.depth(v)), sc.K, sc.poses[v], v, "real",
                                        cfg)) == 0


def test_a_view_under_the_local_region_regime_keeps_its_regions_through_the_stored_pass(cgn, synthetic_scene):
    """One rendered-size view of the synthetic scene under ``regions = "clusters"``: its pass holds
    several regions, and the grasps derived from the stored pass are those of the detector itself."""
    from nvsgrasp.detect import grasps_from_network_pass, view_network_pass
    from nvsgrasp.detect.base import view_seed, with_provenance
    from storage import codecs

    sc, v = synthetic_scene, VIEWS[0]
    # Clusters of at least 5,000 points: 4 regions of this view (10 by default; a forward pass each).
    cfg = DetectConfig(device="cpu", num_points=4096, contact_graspnet={"regions": "clusters", "region_min_points": 5000})
    vcfg = cfg.model_copy(update={"seed": view_seed(cfg.seed, v)})
    pts, cols = prepare_view_cloud(sc.rgb(v), sc.depth(v), sc.K, sc.poses[v], vcfg)
    direct = with_provenance(get_detector("contact_graspnet").detect(pts, cols, vcfg), v, "real", "contact_graspnet")
    npass = view_network_pass(sc.rgb(v), sc.depth(v), sc.K, sc.poses[v], v, cfg, None)
    assert len(npass["region_box"]) >= 2 and npass["mean"].shape == (len(npass["region_box"]), 3)
    stored = codecs.decode_arrays(codecs.encode_network_pass(npass)["network.npz"], "network.npz")
    derived = grasps_from_network_pass(stored, sc.rgb(v), sc.depth(v), sc.K, sc.poses[v], v, "real", cfg)
    assert len(direct) > 0
    for name in ("rotation", "translation", "width", "score"):
        assert np.asarray(getattr(direct, name)).tobytes() == np.asarray(getattr(derived, name)).tobytes(), name
