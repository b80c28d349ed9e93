"""nvsgrasp.report on hand-made tables whose answers are known on paper."""

import numpy as np
import pandas as pd
import pytest

from nvsgrasp import report as rp
from nvsgrasp.grasps import GraspSet

PNG = b"\x89PNG\r\n\x1a\n"


def _summary(fc_real, fc_all, cov_real, cov_all, n_obj=4):
    return pd.DataFrame({
        "set": ["real", "nvs", "real+nvs"], "n_grasps": [10, 12, 22], "n_fc": [fc_real, fc_all - fc_real, fc_all],
        "n_fc_collision_free": [fc_real - 1, 0, fc_all - 2], "n_objects": [n_obj] * 3,
        "n_covered": [cov_real, 1, cov_all], "coverage": [cov_real / n_obj, 1 / n_obj, cov_all / n_obj],
    })


def _results():
    m = pd.DataFrame({"view_id": [1, 2, 3], "kind": ["real", "novel", "novel"], "psnr": [30.0, 20.0, 22.0],
                      "ms_ssim": [0.9, 0.7, 0.8], "lpips": [np.nan] * 3, "depth_l1": [0.01, 0.03, 0.05],
                      "psnr_seen": [31.0, 27.0, 29.0], "depth_l1_seen": [0.01, 0.002, 0.004],
                      "seen_fraction": [1.0, 0.9, 0.8]})
    return [
        rp.SceneResult("0000", {"raw": _summary(5, 9, 2, 3), "nms": _summary(3, 4, 2, 2)}, m),
        rp.SceneResult("0001", {"raw": _summary(1, 8, 1, 4), "nms": _summary(1, 1, 1, 1)}),
    ]


def test_counts_and_contributions():
    counts = rp.counts_table(_results())
    assert len(counts) == 2 * 2 * 3
    assert list(counts["set"][:3]) == ["real", "nvs", "real+nvs"]
    c = rp.contributions_table(counts).set_index(["scene", "branch"])
    assert c.loc[("0000", "raw"), "fc_gain"] == 4 and c.loc[("0000", "raw"), "covered_gain"] == 1
    assert c.loc[("0001", "raw"), "fc_gain"] == 7 and c.loc[("0001", "raw"), "covered_gain"] == 3
    assert c.loc[("0001", "nms"), "fc_gain"] == 0
    # collision-free gain: (fc_all - 2) - (fc_real - 1)
    assert c.loc[("0000", "raw"), "fc_collision_free_gain"] == (9 - 2) - (5 - 1)
    assert c["fc_gain"].dtype == np.int64


def test_counts_reject_incomplete_summary():
    bad = rp.SceneResult("0003", {"raw": _summary(1, 2, 1, 1).drop(columns=["n_covered"])})
    with pytest.raises(ValueError, match=r"scene 0003, branch raw: eval summary lacks column\(s\) \['n_covered'\]"):
        rp.counts_table([bad])


def test_reconstruction_means():
    per_scene, overall = rp.reconstruction_table(_results())
    o = overall.set_index("kind")
    assert o.loc["novel", "n_views"] == 2 and o.loc["novel", "psnr"] == pytest.approx(21.0)
    assert o.loc["all", "depth_l1"] == pytest.approx(0.03)
    assert o.loc["novel", "psnr_seen"] == pytest.approx(28.0) and o.loc["novel", "seen_fraction"] == pytest.approx(0.85)
    assert o.loc["real", "ms_ssim"] == pytest.approx(0.9) and np.isnan(o.loc["all", "lpips"])
    assert set(per_scene["scene"]) == {"0000"}


def test_report_markdown_names_failures_and_figures():
    rep = rp.build_report(_results(), {"0002": "splat: DatasetError: /x/rgb/0128.png: cannot read PNG"},
                          ["raw", "nms"], meta={"run": "abc"})
    assert sorted(rep.figures) == ["fig3_fc_gain_nms.png", "fig3_fc_gain_raw.png", "fig4_covered_gain_nms.png",
                                   "fig4_covered_gain_raw.png"]
    assert all(png.startswith(PNG) for png in rep.figures.values())
    md = rep.markdown
    assert "## Failed scenes" in md and "`0002`: splat: DatasetError: /x/rgb/0128.png" in md
    assert "](fig3_fc_gain_raw.png)" in md and "- run: `abc`" in md
    # mean FC gain of raw over the two scenes: (4 + 7) / 2
    assert "| raw | 5.500 |" in md


def test_empty_report_still_builds():
    rep = rp.build_report([], {"0000": "load: boom"}, ["raw"])
    assert rep.tables["counts"].empty and "no finished scenes" in rep.markdown
    assert rep.tables["counts"]["n_fc"].dtype == np.int64 and rep.tables["reconstruction"]["psnr"].dtype == np.float64
    assert rep.figures["fig3_fc_gain_raw.png"].startswith(PNG)


def test_visual_checks_are_pngs():
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    T = np.eye(4)  # camera at the origin looking along +z
    g = GraspSet.create(np.stack([np.eye(3)] * 2), [[0, 0, 0.5], [0.05, 0, 0.5]], width=0.04)
    rgb = np.zeros((48, 64, 3), np.uint8)
    assert rp.grasps_png(rgb, K, T, g, np.array([True, False])).startswith(PNG)
    depth = np.ones((2, 48, 64), np.float32)
    four = rp.render_check_png([3, 4], np.stack([rgb] * 2), np.stack([rgb] * 2), depth, depth)
    assert four.startswith(PNG)
    seen = np.zeros((2, 48, 64), bool)
    seen[:, :, :32] = True
    five = rp.render_check_png([3, 4], np.stack([rgb] * 2), np.stack([rgb] * 2), depth, depth, seen=seen)
    # PNG IHDR: the height is the big-endian int at bytes 20..24; the "unseen" row makes it taller
    assert five.startswith(PNG) and int.from_bytes(five[20:24], "big") > int.from_bytes(four[20:24], "big")
    with pytest.raises(ValueError, match="at least one view"):
        rp.render_check_png([], rgb[None][:0], rgb[None][:0], depth[:0], depth[:0])


def test_markdown_table():
    df = pd.DataFrame({"a": [1, 2], "b": [0.5, np.nan]})
    assert rp.markdown_table(df) == "| a | b |\n|---|---|\n| 1 | 0.500 |\n| 2 | – |\n"
