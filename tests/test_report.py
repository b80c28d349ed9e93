"""nvsgrasp.report on hand-made tables whose answers are known on paper."""

import base64
import io
import re

import numpy as np
import pandas as pd
import pytest
from PIL import Image

import nvsgrasp.report.markdown
from nvsgrasp import report as rp
from nvsgrasp.grasps import GraspSet

PNG = b"\x89PNG\r\n\x1a\n"


def _summary(fc_real, fc_all, cov_real, cov_all, n_obj=4, fc_novel=None, cov_novel=1):
    """An eval summary; in real+nvs, ``fc_novel`` FC grasps come from novel views (default: the raw
    branch's fc_all − fc_real) and ``cov_novel`` objects are covered only by them."""
    fc_novel = fc_all - fc_real if fc_novel is None else fc_novel
    return pd.DataFrame({
        "set": ["real", "nvs", "real+nvs"], "n_grasps": [10, 12, 22], "n_fc": [fc_real, fc_all - fc_real, fc_all],
        "n_fc_collision_free": [fc_real - 1, 0, fc_all - 2], "n_objects": [n_obj] * 3,
        "n_covered": [cov_real, 1, cov_all], "coverage": [cov_real / n_obj, 1 / n_obj, cov_all / n_obj],
        "n_covered_collision_free": [cov_real, 0, cov_all - 1],
        "n_fc_novel": [0, fc_all - fc_real, fc_novel], "n_covered_novel_only": [0, 1, cov_novel],
        "n_fc_collision_free_novel": [0, 0, max(fc_novel - 1, 0)], "n_covered_collision_free_novel_only": [0, 0, 0],
    })


def _results():
    m = pd.DataFrame({"view_id": [1, 2, 3], "kind": ["real", "novel", "novel"], "psnr": [30.0, 20.0, 22.0],
                      "ms_ssim": [0.9, 0.7, 0.8], "lpips": [np.nan] * 3, "depth_l1": [0.01, 0.03, 0.05],
                      "psnr_seen": [31.0, 27.0, 29.0], "depth_l1_seen": [0.01, 0.002, 0.004],
                      "seen_fraction": [1.0, 0.9, 0.8]})
    return [
        rp.SceneResult("0000", {"raw": _summary(5, 9, 2, 3), "nms": _summary(3, 4, 2, 2, fc_novel=2, cov_novel=0)}, m),
        rp.SceneResult("0001", {"raw": _summary(1, 8, 1, 4, cov_novel=3), "nms": _summary(1, 1, 1, 1, fc_novel=1,
                                                                                         cov_novel=0)}),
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
    # by provenance: in nms, scene 0001 has no more FC grasps (difference 0) but one of its FC grasps is
    # from a novel view (it displaced a real one): the two readings differ
    assert c.loc[("0001", "nms"), "fc_novel"] == 1 and c.loc[("0001", "raw"), "covered_novel_only"] == 3
    assert c.loc[("0000", "nms"), "fc_novel"] == 2 and c.loc[("0000", "nms"), "fc_gain"] == 1
    assert c.loc[("0000", "raw"), "covered_collision_free_gain"] == (3 - 1) - 2


def test_sensitivity_table_crosses_every_reading():
    from nvsgrasp.readings import INCONCLUSIVE, NOT_TESTABLE, SENSITIVITY_COLUMNS, sensitivity_table

    base = rp.contributions_table(rp.counts_table(_results()))
    # another reading of the stage-computed choices in which nms adds nothing in either scene
    other = base.copy()
    other.loc[other["branch"] == "nms", ["fc_gain", "covered_gain", "fc_novel", "covered_novel_only"]] = 0
    sens = sensitivity_table({("strict", "reestimated"): base, ("graspnetapi", "reestimated"): other}, ["raw", "nms"])
    assert list(sens.columns) == SENSITIVITY_COLUMNS and len(sens) == 2 * 2 * 4  # no newly-covered columns given
    assert set(sens["real_source"]) == {"render"}  # a 2-tuple key is a reading with G_real from renders
    row = sens.set_index(["fc_mode", "branch", "collisions", "contribution"]).sort_index()
    r = row.loc[("strict", "nms", False, "difference")]
    assert (r.fc_added_mean, r.fc_added_median, r.fc_added_positive) == (0.5, 0.5, 0.5)  # gains 1 and 0
    assert (r.objects_added_mean, r.objects_added_positive) == (0.0, 0.0) and not r.holds
    assert r.testable and r.verdict == INCONCLUSIVE and r.scenes_needed == 5  # 2 scenes cannot reach 5 %
    p = row.loc[("strict", "nms", False, "provenance")]
    assert (p.fc_added_mean, p.fc_added_positive) == (1.5, 1.0) and p.objects_added_mean == 0 and not p.holds
    raw = row.loc[("strict", "raw", False, "difference")]  # +5.5 FC, +2 objects on average, but ≥ 0 by construction
    assert (raw.fc_added_mean, raw.objects_added_mean) == (5.5, 2.0)
    assert not raw.testable and raw.verdict == NOT_TESTABLE and not raw.holds
    assert (sens["verdict"] == NOT_TESTABLE).sum() == 2 * (2 * 2 + 2)  # raw by difference, provenance: both readings
    md = "\n".join(rp.sensitivity_markdown(sens, ["raw", "nms"]))
    assert "Testable readings: 4; hold: 0, do not hold: 0, inconclusive: 4." in md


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
    # one figure per quantity (both readings), its branches as panels
    assert sorted(rep.figures) == sorted(f"{fig}.png" for fig in (
        "fig3_fc_gain", "fig3_fc_novel", "fig4_covered_gain", "fig4_covered_novel_only"))
    assert all(png.startswith(PNG) for png in rep.figures.values())
    assert Image.open(io.BytesIO(rep.figures["fig3_fc_gain.png"])).width > \
        Image.open(io.BytesIO(rp.histogram_png([1, 2], "t", "x"))).width  # two panels side by side
    md = rep.markdown
    assert "## Failed scenes" in md and "`0002`: splat: DatasetError: /x/rgb/0128.png" in md
    assert "](fig3_fc_gain.png)" in md and "- run: `abc`" in md
    # mean FC gain of raw over the two scenes: (4 + 7) / 2
    assert "| raw | 5.500 |" in md


def test_report_tables_are_at_most_eight_columns_wide():
    md = rp.build_report(_oracle_results(), {}, ["raw", "nms"], meta={"run": "abc"},
                         scene_figures={"0000": ["scenes/0000/grasps_nms.png"]}).markdown
    widths = [line.count("|") - 1 for line in md.splitlines() if line.startswith("|")]
    assert widths and max(widths) <= 8, max(widths)
    for table in ("contributions", "counts", "upper_bound"):  # the full tables are linked
        assert f"]({table}.parquet)" in md


def test_empty_report_still_builds():
    rep = rp.build_report([], {"0000": "load: boom"}, ["raw"])
    assert rep.tables["counts"].empty and "no finished scenes" in rep.markdown
    assert rep.tables["counts"]["n_fc"].dtype == np.int64 and rep.tables["reconstruction"]["psnr"].dtype == np.float64
    assert rep.figures["fig3_fc_gain.png"].startswith(PNG)
    assert rep.markdown.splitlines()[2].startswith("**No scene finished")


def test_visual_checks_are_pngs():
    rgb = np.zeros((48, 64, 3), np.uint8)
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


def _decode(png: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def test_grasp_sets_png_draws_grippers_in_outcome_colours():
    K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])
    T = np.eye(4)  # camera at the origin looking along +z; grasps approach along +z (x axis = +z)
    R = np.column_stack([[0.0, 0, 1], [1.0, 0, 0], [0.0, 1, 0]])
    g = GraspSet.create(np.stack([R] * 3), [[-0.05, 0, 0.5], [0, 0, 0.5], [0.05, 0, 0.5]], width=0.04,
                        score=[3.0, 2.0, 1.0])
    fc = np.array([True, True, False])
    coll = np.array([False, True, None], dtype=object)
    rgb = np.full((48, 64, 3), 90, np.uint8)
    panels = [rp.GraspPanel("real views", g.subset([0]), fc[:1], coll[:1], n_covered=1, n_objects=2),
              rp.GraspPanel("novel views", g.subset([1, 2]), fc[1:], coll[1:]),
              rp.GraspPanel("real + novel views", g, fc, coll)]
    img = _decode(rp.grasp_sets_png(rgb, K, T, panels, title="t"))
    assert img.shape[1] > 3 * img.shape[0] / 2  # three panels side by side
    for c in ((44, 160, 44), (255, 127, 14), (214, 39, 40)):  # the legend's patches, exact colours
        assert (img == c).all(axis=2).sum() > 20, c
    with pytest.raises(ValueError, match="at least one panel"):
        rp.grasp_sets_png(rgb, K, T, [])


def test_spread_by_object_takes_objects_in_turn():
    score = np.array([9.0, 8.0, 7.0, 1.0, 0.5, 6.0])
    owner = np.array([0, 0, 0, 1, 2, 0])
    # best of each object first (0: 9.0, 1: 1.0, 2: 0.5, by score), then the second best of each, ...
    assert rp.spread_by_object(score, owner, 4).tolist() == [0, 3, 4, 1]
    assert sorted(rp.spread_by_object(score, owner, 10).tolist()) == list(range(6))
    assert rp.spread_by_object(np.zeros(0), np.zeros(0, int), 5).tolist() == []


def test_grasp_panels_split_the_sets():
    g = GraspSet.create(np.stack([np.eye(3)] * 4), np.zeros((4, 3)),
                        extra={"set": np.array(["real", "nvs", "real+nvs", "real+nvs"], dtype=object)})
    table = pd.DataFrame({"fc": [True, False, True, False], "owner_object_id": [0, -1, 0, -1],
                          "collision": pd.array([False, pd.NA, False, True], dtype="boolean")})
    panels = rp.grasp_panels(g, table, _summary(1, 1, 1, 1))
    assert [p.label for p in panels] == ["real views", "novel views", "real + novel views"]
    assert [len(p.grasps) for p in panels] == [1, 1, 2]
    assert panels[2].fc.tolist() == [True, False] and panels[0].n_covered == 1 and panels[0].n_objects == 4


def test_report_opens_with_the_answer_before_any_table():
    md = rp.build_report(_results(), {}, ["raw", "nms"], meta={"run": "abc"}).markdown
    body = [line for line in md.splitlines() if line.strip()]
    assert body[0] == "# nvsgrasp report"
    # one sentence: over how many scenes, the verdict, the base reading's gains with their intervals
    assert body[1].startswith("**Over 2 scenes, the paper's conclusion that novel views add force-closure grasps "
                              "and covered objects is inconclusive** under the base reading (nms branch): real+nvs "
                              "has +0.5 force-closure grasps per scene more than real (95 % interval +0.0 to +1.0")
    assert body[1].count(". ") == 0 and body[1].endswith(").")
    # then the compact table: branch x FC gain, objects gained (nms: +0.5, +0; raw: +5.5, +2)
    assert body[2].startswith("| branch | FC grasps added / scene [95 %] | objects added / scene [95 %] |")
    rows = {r.split("|")[1].strip(): r for r in body[4:6]}
    assert "| +5.5 [+4.0, +7.0] | +2.00 [+1.00, +3.00] | 2 of 2 scenes | – (≥ 0 always) |" in rows["raw"]
    assert "| +0.5 [+0.0, +1.0] | +0.00 [+0.00, +0.00] | 0 of 2 scenes | ? inconclusive |" in rows["nms"]
    assert body[6].startswith("The base reading: strict FC, re-estimated widths") and "needs at least 5" in body[6]
    assert md.index("|") > md.index(body[1])


def test_the_sensitivity_legend_names_only_the_readings_the_run_has():
    md = rp.build_report(_results(), {}, ["raw", "nms"]).markdown  # the base reading alone (a smoke run)
    legend = next(line for line in md.splitlines() if line.startswith("Readings in this table:"))
    assert "strict FC" in legend and "graspnetAPI" not in legend and "the network's widths" not in legend
    assert "camera" not in legend and "nms30" not in legend


def test_inline_pictures_embeds_the_shown_pictures_within_the_budget():
    wide = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (300, 1500, 3), dtype=np.uint8)).save(wide, "PNG")
    small = rp.histogram_png([1, 2, 2], "t", "x")
    files = {"fig3_fc_gain.png": small, "scenes/0000/grasps_nms.png": wide.getvalue(),
             "scenes/0000/render_vs_dataset.png": small}
    md = rp.build_report(_results(), {}, ["raw"], scene_figures={"0000": ["scenes/0000/grasps_nms.png",
                                                                          "scenes/0000/render_vs_dataset.png"]}).markdown
    assert "![grasps nms](scenes/0000/grasps_nms.png)" in md  # report.md keeps relative links
    ui = rp.inline_pictures(md + "\n[a link](scenes/0000/grasps_nms.png) [not ours](other.png)", files)
    linked = set(re.findall(r"\]\(([^()\s]+\.png)\)", md))
    assert {"fig3_fc_gain.png", "scenes/0000/grasps_nms.png", "scenes/0000/render_vs_dataset.png"} <= linked
    assert not set(re.findall(r"\]\(([^()\s]+\.png)\)", ui)) & set(files)  # no relative link to ours is left
    assert "[not ours](other.png)" in ui
    assert "a link (`scenes/0000/grasps_nms.png` in the run's report folder)" in ui  # a link is named, not embedded
    uris = re.findall(r"!\[[^\]]*\]\(data:image/png;base64,([A-Za-z0-9+/=]+)\)", ui)
    assert len(uris) == sum(md.count(f"]({n})") for n in files)  # every image of ours, not the link
    widths = {Image.open(io.BytesIO(base64.b64decode(u))).width for u in uris}
    assert max(widths) <= 800 and 800 in widths  # the wide picture became an 800 px thumbnail
    assert rp.thumbnail_png(b"not a png") == b"not a png"
    # under a small budget the later pictures are named instead of embedded
    tight = rp.inline_pictures(md, files, budget=len(md.encode()) + 2 * len(rp.data_uri(small)) + 10)
    assert tight.count("data:image/png;base64,") < len(uris)
    assert "not embedded, to keep this page under" in tight


def test_alternative_readings_and_their_order():
    from nvsgrasp.config import build_config
    from nvsgrasp.readings import alternative_readings, base_reading, prerequisites

    cfg = build_config("paper")
    assert (base_reading(cfg).fc_mode, base_reading(cfg).widths) == ("strict", "reestimated")
    alt = alternative_readings(cfg)
    assert [r.name for r in alt] == ["graspnetapi", "paper", "network widths", "graspnetapi, network widths",
                                     "paper, network widths", "G_real from the camera"]
    assert alt[3].overrides == {"evaluate": {"mode": "graspnetapi",
                                             "graspnetapi_friction_coefficients": [0.2, 0.4, 0.6, 0.8, 1.0, 1.2]},
                                "detect": {"contact_graspnet": {"widths": "network"}, "oracle": False}}
    # the combined reading waits for both single ones, which share its evaluations' and detections' inputs
    assert prerequisites(alt[3], alt) == [alt[0], alt[2]] and prerequisites(alt[0], alt) == []
    # the analytic detector has no network widths: the other FC modes and the camera's images
    assert [r.name for r in alternative_readings(build_config("paper", sets=["detect.detector=antipodal"]))] == [
        "graspnetapi", "paper", "G_real from the camera"]
    # a run.json's config as plain data, older than the readings fields, reads as the default reading
    assert base_reading({"detect": {"detector": "contact_graspnet"}, "evaluate": {}}).name == ""


# ---------------------------------------------------------------------- the real-view upper bound
def _oracle_summary(fc, cov, n_obj=4):
    """An eval summary with the five sets real, nvs, real+nvs, oracle, real+oracle: ``fc`` and ``cov``
    their FC grasps and covered objects, in that order (collision-free = the same; no novel provenance
    beyond nvs and real+nvs)."""
    sets = ["real", "nvs", "real+nvs", "oracle", "real+oracle"]
    novel = [0, fc[1], fc[2] - fc[0], 0, 0]
    return pd.DataFrame({
        "set": sets, "n_grasps": [10] * 5, "n_fc": fc, "n_fc_collision_free": fc, "n_objects": [n_obj] * 5,
        "n_covered": cov, "coverage": [c / n_obj for c in cov], "n_covered_collision_free": cov,
        "n_fc_novel": novel, "n_covered_novel_only": [0] * 5, "n_fc_collision_free_novel": novel,
        "n_covered_collision_free_novel_only": [0] * 5,
    })


def _oracle_results():
    # 0000 raw: nvs adds 4 FC / 1 object, a real camera there 8 / 2 -> 50 %, 50 %
    # 0000 nms: the oracle adds nothing -> NaN; 0001 raw: nvs adds more than the oracle (7 vs 3, 3 vs 1)
    # 0001 nms: nvs costs 1 FC grasp (NMS), the oracle adds 2 -> -50 %
    return [
        rp.SceneResult("0000", {"raw": _oracle_summary([5, 4, 9, 6, 13], [2, 1, 3, 2, 4]),
                                "nms": _oracle_summary([3, 2, 4, 1, 3], [2, 1, 2, 1, 2])}),
        rp.SceneResult("0001", {"raw": _oracle_summary([1, 7, 8, 3, 4], [1, 3, 4, 1, 2]),
                                "nms": _oracle_summary([3, 1, 2, 2, 5], [1, 1, 1, 1, 1])}),
    ]


def test_counts_order_the_oracle_sets_after_the_papers_three():
    shuffled = [rp.SceneResult(r.scene, {b: s.iloc[::-1] for b, s in r.summaries.items()})
                for r in reversed(_oracle_results())]  # every summary's rows in reverse: real+oracle first
    counts = rp.counts_table(shuffled)
    assert list(counts["set"][:5]) == ["real", "nvs", "real+nvs", "oracle", "real+oracle"]
    assert list(counts["scene"][:5]) == ["0000"] * 5 and list(counts["branch"][:5]) == ["nms"] * 5


def test_contributions_ignore_the_oracle_sets():
    with_oracle = rp.contributions_table(rp.counts_table(_oracle_results()))
    plain = [rp.SceneResult(r.scene, {b: s[s["set"].isin(["real", "nvs", "real+nvs"])].reset_index(drop=True)
                                      for b, s in r.summaries.items()}) for r in _oracle_results()]
    pd.testing.assert_frame_equal(with_oracle, rp.contributions_table(rp.counts_table(plain)))


def test_upper_bound_table_known_answers_and_nan_rule():
    u = rp.upper_bound_table(rp.counts_table(_oracle_results()))
    assert list(u.columns) == rp.UPPER_BOUND_COLUMNS and len(u) == 4
    u = u.set_index(["scene", "branch"])
    r = u.loc[("0000", "raw")]
    assert (r.fc_gain_nvs, r.fc_gain_oracle, r.fc_recovered) == (4, 8, 0.5)
    assert (r.n_fc_real, r.n_fc_real_nvs, r.n_fc_real_oracle) == (5, 9, 13)
    assert (r.covered_gain_nvs, r.covered_gain_oracle, r.covered_recovered) == (1, 2, 0.5)
    n = u.loc[("0000", "nms")]
    assert n.fc_gain_oracle == 0 and np.isnan(n.fc_recovered) and np.isnan(n.covered_recovered)
    assert u.loc[("0001", "raw"), "fc_recovered"] == pytest.approx(7 / 3)  # not clipped at 1
    assert u.loc[("0001", "raw"), "covered_recovered"] == pytest.approx(3.0)
    assert u.loc[("0001", "nms"), "fc_recovered"] == pytest.approx(-0.5)  # gain -1 against +2
    assert np.isnan(u.loc[("0001", "nms"), "covered_recovered"])  # oracle adds no object
    assert u["fc_gain_oracle"].dtype == np.int64 and u["fc_recovered"].dtype == np.float64
    assert rp.recovered_fraction(3, -1) != rp.recovered_fraction(3, -1)  # NaN below 0 too


def test_upper_bound_means_are_ratios_of_mean_gains():
    u = rp.upper_bound_table(rp.counts_table(_oracle_results()))
    m = rp.upper_bound_means(u, ["raw", "nms"]).set_index("branch")
    assert list(m.index) == ["raw", "nms"] and list(m.columns) == rp.UPPER_BOUND_MEAN_COLUMNS[1:]
    assert (m.loc["raw", "fc_gain_nvs"], m.loc["raw", "fc_gain_oracle"]) == (5.5, 5.5)
    assert m.loc["raw", "fc_recovered"] == 1.0 and m.loc["raw", "covered_recovered"] == pytest.approx(2.0 / 1.5)
    assert m.loc["nms", "fc_recovered"] == pytest.approx(0.0 / 1.0)  # gains (1, -1) against (0, 2)
    assert np.isnan(m.loc["nms", "covered_recovered"]) and m.loc["nms", "n_scenes"] == 2


def test_upper_bound_needs_the_papers_sets_and_is_empty_without_oracle():
    assert rp.upper_bound_table(rp.counts_table(_results())).empty
    assert list(rp.upper_bound_table(rp.counts_table([])).columns) == rp.UPPER_BOUND_COLUMNS
    s = _oracle_summary([1, 1, 1, 1, 1], [1, 1, 1, 1, 1])
    bad = rp.counts_table([rp.SceneResult("0007", {"raw": s[s["set"] != "real+nvs"]})])
    with pytest.raises(ValueError, match=r"scene 0007, branch raw: counts have set 'real\+oracle' but no 'real\+nvs'"):
        rp.upper_bound_table(bad)


def test_report_has_the_upper_bound_section_only_with_oracle_sets():
    rep = rp.build_report(_oracle_results(), {}, ["raw", "nms"])
    md = rep.markdown
    assert "## The real-view upper bound" in md
    assert md.index("## Novel-view contributions") < md.index("## The real-view upper bound") < md.index(
        "## How much the answer depends")
    assert ("With the raw branch, over 2 scenes, the novel views recover 100 % of the FC grasps a real camera at "
            "the same poses adds (+5.5 against +5.5 per scene on average), and 133 % of the covered objects") in md
    assert ("With the nms branch, over 2 scenes, the novel views recover 0 % of the FC grasps a real camera at the "
            "same poses adds (+0.0 against +1.0 per scene on average), and an undefined share of the covered "
            "objects a real camera at the same poses adds, as on average it adds none (+0.00 against +0.00).") in md
    pd.testing.assert_frame_equal(rep.tables["upper_bound"], rp.upper_bound_table(rp.counts_table(_oracle_results())))
    assert rep.markdown.split("\n")[2].startswith("**Over 2 scenes, the paper's conclusion")
    plain = rp.build_report(_results(), {}, ["raw", "nms"])
    assert "upper bound" not in plain.markdown and plain.tables["upper_bound"].empty
    assert set(plain.tables) == {"counts", "contributions", "reconstruction", "reconstruction_per_scene",
                                 "sensitivity", "upper_bound", "per_view_yield"}


def test_grasp_panels_show_the_papers_sets_when_oracle_sets_exist():
    sets = np.array(["real", "nvs", "real+nvs", "real+nvs", "oracle", "real+oracle", "real+oracle"], dtype=object)
    g = GraspSet.create(np.stack([np.eye(3)] * 7), np.zeros((7, 3)), extra={"set": sets})
    table = pd.DataFrame({"fc": [True, False, True, False, True, True, True], "owner_object_id": [0, -1, 0, -1, 1, 0, 1],
                          "collision": pd.array([False] * 7, dtype="boolean")})
    panels = rp.grasp_panels(g, table, _oracle_summary([1, 0, 1, 1, 2], [1, 0, 1, 1, 2]))
    assert [p.label for p in panels] == ["real views", "novel views", "real + novel views"]
    assert [len(p.grasps) for p in panels] == [1, 1, 2] and panels[2].n_covered == 1
    png = rp.grasp_sets_png(np.zeros((48, 64, 3), np.uint8), np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]),
                            np.array([[1.0, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.5], [0, 0, 0, 1]]), panels)
    assert png.startswith(PNG)


def test_report_size_is_bounded_at_200_scenes():
    """A synthetic 200-scene summary (no pipeline; bench/bench_report_size.py prints its sizes): report.md
    and its Prefect UI copy stay under 5 MB, the gallery shows the most and least improved scenes by
    name and the other scenes are named by path."""
    from bench.bench_report_size import BRANCHES, synthetic_run

    results, figures, pictures, gains = synthetic_run(200)
    rep = rp.build_report(results, {}, list(BRANCHES), meta={"run": "abc"}, scene_figures=figures)
    pictures.update(rep.figures)
    md = rep.markdown
    ui = rp.inline_pictures(md, pictures)
    assert len(md.encode()) < 5_000_000 and len(ui.encode()) < 5_000_000, (len(md), len(ui))
    best, worst = f"{int(np.argmax(gains)):04d}", f"{int(np.argmin(gains)):04d}"
    headings = [line for line in md.splitlines() if line.startswith("### Scene ")]
    assert len(headings) == 2 * nvsgrasp.report.markdown.GALLERY_EACH_END
    assert headings[0].startswith(f"### Scene {best} (most improved: {int(gains.max()):+d} FC grasps")
    assert headings[-1].startswith(f"### Scene {worst} (least improved: {int(gains.min()):+d} FC grasps")
    assert md.count("](scenes/") == len(headings) * 6  # the gallery's 5 pictures and .glb link each, no more
    rest = next(line for line in md.splitlines() if line.startswith("The pictures of the other 196 scene(s)"))
    gallery = {h.split()[2] for h in headings}
    assert "`scenes/<scene>/`" in rest and all(f"{i:04d}" in rest for i in range(200) if f"{i:04d}" not in gallery)
    per_scene = md[md.index("## Per scene"):md.index("## Visual checks")]
    assert per_scene.count("\n| 0") == 200  # one row per scene (at most MAX_SCENE_ROWS)
    assert ui.count("data:image/png;base64,") <= len(rep.figures) + len(headings) * 5
