"""Image metrics on image pairs whose answers are known on paper."""

from __future__ import annotations

import math

import numpy as np
import pytest
import pytorch_msssim
import torch

from nvsgrasp.splat.metrics import image_metrics, ms_ssim, ms_ssim_levels, seen_mask


def _gray(h, w, v):
    return np.full((h, w, 3), v, dtype=np.float64)


def test_identical_images():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (54, 96, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 1.0, (54, 96)).astype(np.float32)
    m = image_metrics(rgb, depth, rgb, depth)
    assert m["psnr"] == math.inf
    assert m["ms_ssim"] == pytest.approx(1.0)
    assert m["depth_l1"] == 0.0
    assert m["lpips"] is None
    assert m["valid_fraction"] == 1.0


def test_psnr_of_a_known_offset_is_20_db():
    gt = _gray(20, 30, 0.5)
    pred = gt + 0.1  # MSE 0.01 in every channel -> 20·log10(1/0.1) = 20 dB
    depth = np.ones((20, 30))
    assert image_metrics(pred, depth, gt, depth)["psnr"] == pytest.approx(20.0)


def test_psnr_is_the_mean_of_channel_psnrs_and_masked_by_gt_depth():
    gt = _gray(10, 10, 0.0)
    pred = gt.copy()
    pred[..., 0] = 0.1  # channel 0: MSE 0.01 (20 dB) where evaluated
    pred[..., 1] = 0.01  # channel 1: MSE 1e-4 (40 dB)
    pred[..., 2] = 0.001  # channel 2: MSE 1e-6 (60 dB)
    depth_gt = np.ones((10, 10))
    assert image_metrics(pred, depth_gt, gt, depth_gt)["psnr"] == pytest.approx(40.0)
    # Half the pixels without GT depth: they count as zero error but stay in the denominator,
    # so every channel MSE halves (+10·log10(2) dB).
    depth_gt[:, 5:] = 0
    assert image_metrics(pred, depth_gt, gt, depth_gt)["psnr"] == pytest.approx(40.0 + 10 * math.log10(2))


def test_depth_l1_over_valid_gt_pixels():
    rgb = np.zeros((4, 4, 3), np.uint8)
    gt = np.full((4, 4), 1.0)
    gt[0] = 0.0  # 12 valid pixels
    pred = np.full((4, 4), 1.0)
    pred[1, :2] = 1.3  # two pixels 0.3 m off
    pred[0] = 5.0  # ignored: no GT depth
    pred[3, 3] = 0.0  # not rendered: error 1 m
    m = image_metrics(rgb, pred, rgb, gt)
    assert m["depth_l1"] == pytest.approx((0.3 * 2 + 1.0) / 12)


def test_ms_ssim_is_pytorch_msssim_on_large_images():
    rng = np.random.default_rng(1)
    gt = rng.uniform(size=(170, 200, 3))
    pred = np.clip(gt + rng.normal(0, 0.1, gt.shape), 0, 1)
    val, levels = ms_ssim(pred, gt)
    X = torch.tensor(pred).permute(2, 0, 1)[None]
    Y = torch.tensor(gt).permute(2, 0, 1)[None]
    assert levels == 5
    assert val == pytest.approx(float(pytorch_msssim.ms_ssim(X, Y, data_range=1.0)))
    assert 0 < val < 1


def test_ms_ssim_scales_on_small_images():
    assert ms_ssim_levels(180, 320) == 5
    assert ms_ssim_levels(161, 400) == 5
    assert ms_ssim_levels(160, 400) == 4
    assert ms_ssim_levels(54, 96) == 3
    assert ms_ssim_levels(11, 11) == 1
    assert ms_ssim_levels(10, 64) == 0
    rng = np.random.default_rng(2)
    gt = rng.uniform(size=(54, 96, 3))
    noisy = np.clip(gt + rng.normal(0, 0.2, gt.shape), 0, 1)
    v_noisy, levels = ms_ssim(noisy, gt)
    v_less, _ = ms_ssim(np.clip(gt + rng.normal(0, 0.05, gt.shape), 0, 1), gt)
    assert levels == 3 and 0 < v_noisy < v_less < 1
    # one scale = plain SSIM of the package
    g = rng.uniform(size=(12, 40, 3))
    p = np.clip(g + 0.1, 0, 1)
    one, levels = ms_ssim(p, g)
    X, Y = (torch.tensor(a).permute(2, 0, 1)[None] for a in (p, g))
    assert levels == 1 and one == pytest.approx(float(pytorch_msssim.ssim(X, Y, data_range=1.0)))
    assert image_metrics(_gray(8, 8, 0.5), np.ones((8, 8)), _gray(8, 8, 0.5), np.ones((8, 8)))["ms_ssim"] is None


def test_bad_shapes_are_named():
    rgb = np.zeros((4, 4, 3), np.uint8)
    with pytest.raises(ValueError, match="rgb_pred: expected"):
        image_metrics(np.zeros((4, 4)), np.ones((4, 4)), rgb, np.ones((4, 4)))
    with pytest.raises(ValueError, match="differ in shape"):
        image_metrics(np.zeros((4, 5, 3), np.uint8), np.ones((4, 4)), rgb, np.ones((4, 4)))
    with pytest.raises(ValueError, match="depth_gt: expected shape"):
        image_metrics(rgb, np.ones((4, 4)), rgb, np.ones((3, 4)))


def _plane_and_square_depth(cam_x: float, K: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth seen by a camera at (cam_x, 0, 0) looking down +z at a plane z = 1 with a square
    |x|, |y| ≤ 0.1 at z = 0.5 in front of it; also the plane X coordinate of each pixel (NaN on the square)."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    dx, dy = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    on_square = (np.abs(cam_x + 0.5 * dx) <= 0.1) & (np.abs(0.5 * dy) <= 0.1)
    depth = np.where(on_square, 0.5, 1.0).astype(np.float32)
    plane_x = np.where(on_square, np.nan, cam_x + dx)
    return depth, plane_x


def test_seen_mask_marks_disocclusions_and_the_unseen_frame_edge():
    size = 64
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 31.5], [0, 0, 1]])
    real_depth, _ = _plane_and_square_depth(0.0, K, size)
    novel_depth, plane_x = _plane_and_square_depth(0.1, K, size)
    real_pose = np.eye(4)
    novel_pose = np.eye(4)
    novel_pose[0, 3] = 0.1
    seen = seen_mask(novel_depth, novel_pose, K, real_depth[None], real_pose[None])
    v, _ = np.mgrid[0:size, 0:size]
    plane_y = (v - K[1, 2]) / K[1, 1]
    # Plane points hidden from the real camera by the square (|X|, |Y| ≤ 0.2), and those left of its frame.
    behind_square = (np.abs(plane_x) <= 0.2) & (np.abs(plane_y) <= 0.2)
    off_frame = plane_x > (size - 1 - K[0, 2]) / K[0, 0]
    expected = ~(behind_square | off_frame)
    expected[np.isnan(plane_x)] = True  # the square's own front face is seen
    margin = 0.012  # pixels within about one pixel of a boundary may fall either way
    near_edge = (np.abs(np.abs(plane_x) - 0.2) < margin) | (np.abs(np.abs(plane_y) - 0.2) < margin)
    near_edge |= np.abs(plane_x - (size - 1 - K[0, 2]) / K[0, 0]) < margin
    sure = ~near_edge
    assert (~expected & sure).sum() > 300  # the test has unseen pixels of both kinds to find
    np.testing.assert_array_equal(seen[sure], expected[sure])


def test_seen_metrics_narrow_the_mask():
    gt = _gray(10, 10, 0.5)
    pred = gt.copy()
    pred[:, :5] = 0.0  # the left half is wrong (e.g. nothing rendered where no real view looked)
    depth = np.ones((10, 10))
    d_pred = depth.copy()
    d_pred[:, :5] = 0.0
    seen = np.zeros((10, 10), bool)
    seen[:, 5:] = True
    m = image_metrics(pred, d_pred, gt, depth, seen=seen)
    assert m["psnr_seen"] == math.inf and m["depth_l1_seen"] == 0.0 and m["seen_fraction"] == 0.5
    # all pixels: MSE = 0.5 · 0.25 in every channel
    assert m["psnr"] == pytest.approx(-10 * math.log10(0.125)) and m["depth_l1"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="seen"):
        image_metrics(pred, d_pred, gt, depth, seen=seen[:5])


# ---------------------------------------------------------------------- holes (SplaTAM eval_nvs) and LPIPS
def test_hole_fraction_counts_gt_pixels_the_render_leaves_empty_over_all_pixels():
    gt = _gray(10, 20, 0.5)
    depth = np.ones((10, 20))
    depth[:, :4] = 0.0  # no GT depth: never a hole, rendered or not
    d_pred = np.ones((10, 20))
    d_pred[:, :6] = 0.0  # the render is empty in the first 6 columns: columns 4 and 5 are holes
    m = image_metrics(gt, d_pred, gt, depth)
    assert m["hole_fraction"] == pytest.approx(2 * 10 / 200)  # all H·W pixels in the denominator
    # The render's own validity mask, when given, decides instead of its depth.
    valid = np.ones((10, 20), bool)
    valid[0, 10] = False
    assert image_metrics(gt, d_pred, gt, depth, valid_pred=valid)["hole_fraction"] == pytest.approx(1 / 200)
    assert image_metrics(gt, depth, gt, depth)["hole_fraction"] == 0.0
    with pytest.raises(ValueError, match="valid_pred"):
        image_metrics(gt, d_pred, gt, depth, valid_pred=valid[:5])


def test_lpips_is_called_with_the_masked_images_clamped_to_unit_range():
    rng = np.random.default_rng(1)
    pred = rng.uniform(-0.2, 1.2, (8, 8, 3))
    gt = rng.uniform(0, 1, (8, 8, 3))
    depth = np.ones((8, 8))
    depth[:2] = 0.0
    seen = []

    def fake_lpips(a, b):
        seen.append((a, b))
        return 0.25

    assert image_metrics(pred, depth, gt, depth, lpips=fake_lpips)["lpips"] == 0.25
    a, b = seen[0]
    assert (a[:2] == 0).all() and (b[:2] == 0).all()  # SplaTAM: LPIPS of the depth-masked images
    np.testing.assert_array_equal(a[2:], np.clip(pred[2:], 0, 1))
    np.testing.assert_array_equal(b[2:], gt[2:])


def _scoring_case():
    """4 views of 40x50 px: a real view, novel views with 0.1 % and 0.15 % holes, a novel view without GT."""
    import pandas as pd

    h, w = 40, 50  # 2000 px: 0.1 % = 2 holes
    views = pd.DataFrame({"view_id": [1, 2, 3, 4], "kind": ["real", "novel", "novel", "novel"],
                          "has_gt": [True, True, True, False]})
    rgb = np.full((4, h, w, 3), 128, np.uint8)
    depth = np.ones((4, h, w), np.float32)
    valid = np.ones((4, h, w), bool)
    valid[1].reshape(-1)[:2] = False  # 2 holes = 0.1 %: eval_nvs keeps it (it skips > 0.1 %)
    valid[2].reshape(-1)[:3] = False  # 3 holes = 0.15 %: skipped
    depth[~valid] = 0.0
    poses = np.stack([np.eye(4)] * 4)
    K = np.array([[50.0, 0, 24.5], [0, 50.0, 19.5], [0, 0, 1]])
    return rgb, depth, valid, poses, K, views, (lambda v: np.full((h, w, 3), 128, np.uint8)), (
        lambda v: np.ones((h, w), np.float32))


def test_score_renders_marks_the_novel_views_eval_nvs_keeps():
    from nvsgrasp.splat.scoring import score_renders

    rgb, depth, valid, poses, K, views, gt_rgb, gt_depth = _scoring_case()
    s = score_renders(rgb, depth, poses, K, views, gt_rgb, gt_depth, valid=valid, lpips_note="no AlexNet weights at /x")
    m = s.metrics.set_index("view_id")
    assert list(m.index) == [1, 2, 3]  # view 4 has no dataset image
    np.testing.assert_allclose(m["hole_fraction"], [0.0, 0.001, 0.0015])
    assert m["nvs_eval"].tolist() == [False, True, False] and m["nvs_eval"].dtype == bool  # real views: False
    assert m["lpips"].isna().all() and set(m["lpips_note"]) == {"no AlexNet weights at /x"}
    assert s.summary["n_novel_scored"] == 2 and s.summary["n_novel_eval_nvs"] == 1
    assert s.summary["mean_hole_fraction_novel_eval_nvs"] == pytest.approx(0.001)
    assert not any(k.startswith("mean_lpips") for k in s.summary)  # NaN means stay out of the manifest
    # A stricter rule keeps no novel view; with an LPIPS function every view has a value and no note.
    strict = score_renders(rgb, depth, poses, K, views, gt_rgb, gt_depth, valid=valid, nvs_max_hole_fraction=0.0)
    assert not strict.metrics["nvs_eval"].any()
    scored = score_renders(rgb, depth, poses, K, views, gt_rgb, gt_depth, valid=valid, lpips=lambda a, b: 0.5)
    assert (scored.metrics["lpips"] == 0.5).all() and (scored.metrics["lpips_note"] == "").all()
    assert scored.summary["mean_lpips_real"] == 0.5


def test_report_leads_with_the_real_views_in_splatams_units_and_counts_the_survivors():
    from nvsgrasp import report as rp
    from nvsgrasp.splat.scoring import score_renders

    rgb, depth, valid, poses, K, views, gt_rgb, gt_depth = _scoring_case()
    metrics = score_renders(rgb, depth, poses, K, views, gt_rgb, gt_depth, valid=valid,
                            lpips_note="no AlexNet weights at /x/alexnet-owt-7be5be79.pth").metrics
    metrics.loc[metrics["kind"] == "real", "depth_l1"] = 0.0016  # 0.16 cm, the expected depth's
    metrics.loc[metrics["kind"] == "real", "depth_l1_acc"] = 0.0012  # 0.12 cm, SplaTAM's accumulated depth
    results = [rp.SceneResult("0000", {}, metrics), rp.SceneResult("0001", {}, metrics)]
    per_scene, recon = rp.reconstruction_table(results)
    by = recon.set_index("kind")
    assert list(recon["kind"]) == ["all", "novel", "novel_eval_nvs", "real"]
    assert per_scene.groupby("scene").size().tolist() == [4, 4]
    assert by.loc["novel_eval_nvs", "n_views"] == 2 and by.loc["novel", "n_views"] == 4
    assert by.loc["novel", "hole_fraction"] == pytest.approx(0.00125)
    md = "\n".join(rp.reconstruction_markdown(results, recon))
    lead = md[md.index("| views |"):]
    assert lead.index("paper") < lead.index("real views") < lead.index("novel views, all") < lead.index("`eval_nvs` keeps")
    assert "| 30.608 | 0.984 | 0.053 | 0.105 |" in md
    # SplaTAM's depth L1 scores the accumulated depth (0.12 cm); the expected depth's (0.16 cm) beside it
    assert "| real views (SplaTAM `eval`: the mapped frames) | 2 | inf | 1.000 | – | 0.120 | 0.160 |" in md
    assert "2 of 4 novel views survive `eval_nvs`'s hole rule" in md
    assert md.count("LPIPS not computed: no AlexNet weights at /x/alexnet-owt-7be5be79.pth.") == 1
    assert md.index("`eval_nvs` keeps") < md.index("Seen pixels (this project's own extra")
    # Older metrics tables (no hole columns) still make a table, without the eval_nvs row.
    old = metrics.drop(columns=["depth_l1_acc", "hole_fraction", "nvs_eval", "lpips_note"])
    _, recon_old = rp.reconstruction_table([rp.SceneResult("0000", {}, old)])
    assert "novel_eval_nvs" not in set(recon_old["kind"]) and recon_old["hole_fraction"].isna().all()
    rep = rp.build_report(results, {}, ["raw"])
    assert rep.markdown.count("## Reconstruction (paper Sec. IV-A)") == 1 and "2 of 4 novel views survive" in rep.markdown


def test_depth_l1_acc_scores_the_accumulated_depth_as_splatam_does():
    """SplaTAM scores Σwz (not divided by the silhouette): half-opaque depth 1 m against GT 1 m is 0.5 m off."""
    rgb = np.zeros((20, 20, 3), np.uint8)
    gt = np.ones((20, 20))
    gt[:, :10] = 0  # no GT depth on the left half: not scored
    alpha = np.full((20, 20), 0.5)
    expected = np.ones((20, 20))  # Σwz / Σw
    m = image_metrics(rgb, expected, rgb, gt, depth_acc=expected * alpha)
    assert m["depth_l1"] == pytest.approx(0.0) and m["depth_l1_acc"] == pytest.approx(0.5)
    assert "depth_l1_acc" not in image_metrics(rgb, expected, rgb, gt)
    with pytest.raises(ValueError, match="depth_acc: expected shape"):
        image_metrics(rgb, expected, rgb, gt, depth_acc=np.ones((3, 3)))
