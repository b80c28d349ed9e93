"""The verdict of the sensitivity table: paired tests over scenes on hand-made gains with known answers."""

import math

import numpy as np
import pandas as pd
import pytest

from nvsgrasp import report as rp
from nvsgrasp.readings import (
    DOES_NOT_HOLD,
    HOLDS,
    INCONCLUSIVE,
    NOT_TESTABLE,
    PAPER_FRICTION_COEFFICIENTS,
    Reading,
    alternative_readings,
    base_reading,
    fc_mode_of,
    is_testable,
    prerequisites,
    sensitivity_table,
)
from nvsgrasp.stats import MIN_SCENES, bootstrap_mean_interval, scenes_needed, sign_test_greater


def _contrib(fc_gains, obj_gains, branch="nms"):
    """A contributions table of one branch with the given per-scene gains (every reading column filled)."""
    n = len(fc_gains)
    fc, obj = np.asarray(fc_gains, np.int64), np.asarray(obj_gains, np.int64)
    return pd.DataFrame({
        "scene": [f"{i:04d}" for i in range(n)], "branch": [branch] * n,
        "fc_gain": fc, "covered_gain": obj, "fc_collision_free_gain": fc, "covered_collision_free_gain": obj,
        "fc_novel": np.abs(fc), "covered_novel_only": np.abs(obj), "fc_collision_free_novel": np.abs(fc),
        "covered_collision_free_novel_only": np.abs(obj), "covered_new": np.abs(obj),
        "covered_collision_free_new": np.abs(obj)})


def _row(sens, contribution="difference", collisions=False):
    m = (sens["contribution"] == contribution) & (sens["collisions"] == collisions)
    return sens[m].iloc[0]


def test_sign_test_and_scenes_needed():
    assert scenes_needed(0.05) == MIN_SCENES == 5  # 0.5^4 = 0.0625 >= 0.05 > 0.5^5 = 0.031
    assert sign_test_greater([1, 2, 3, 4, 5]) == (pytest.approx(1 / 32), 5, 5)
    assert sign_test_greater([1, 2, 3, 4]) == (pytest.approx(1 / 16), 4, 4)
    p, n, k = sign_test_greater([3, 0, 0, -1, 2, 5])  # ties dropped: 4 non-zero, 3 positive
    assert (n, k) == (4, 3) and p == pytest.approx((math.comb(4, 3) + 1) / 16)
    assert sign_test_greater([0, 0, 0]) == (1.0, 0, 0)


def test_bootstrap_interval_is_seeded_and_brackets_the_mean():
    v = [1, 4, 2, 8, 5, 7, 3, 6]
    lo, hi = bootstrap_mean_interval(v)
    assert (lo, hi) == bootstrap_mean_interval(v)  # the same values give the same interval
    assert lo < np.mean(v) < hi and lo > 1 and hi < 8
    assert bootstrap_mean_interval([3]) == (3.0, 3.0)
    assert all(math.isnan(x) for x in bootstrap_mean_interval([]))


def test_a_gain_in_every_scene_holds():
    sens = sensitivity_table({("strict", "reestimated", "render"): _contrib([3, 5, 2, 4, 6, 3], [1, 1, 2, 1, 1, 1])},
                             ["nms"])
    r = _row(sens)
    assert r.testable and r.n_scenes == 6
    assert r.fc_added_ci_low > 0 and r.objects_added_ci_low > 0
    assert r.fc_added_p == pytest.approx(1 / 64) and r.objects_added_p == pytest.approx(1 / 64)
    assert r.verdict == HOLDS and r.holds


def test_mixed_gains_do_not_hold():
    # as many scenes lose as gain: the interval reaches below 0 and the sign test is far from 5 %
    sens = sensitivity_table({("strict", "reestimated", "render"): _contrib([3, -2, 4, -3, 1, -1, 2, -4],
                                                                            [1, -1, 1, 0, -1, 1, 0, -1])}, ["nms"])
    r = _row(sens)
    assert r.fc_added_ci_low < 0 < r.fc_added_ci_high and r.fc_added_p > 0.05
    assert r.verdict == DOES_NOT_HOLD and not r.holds


def test_all_fc_positive_but_no_object_added_does_not_hold():
    sens = sensitivity_table({("strict", "reestimated", "render"): _contrib([3, 5, 2, 4, 6], [0, 0, 0, 0, 0])},
                             ["nms"])
    r = _row(sens)
    assert r.fc_added_ci_low > 0 and r.objects_added_ci_low == 0 and r.objects_added_p == 1.0
    assert r.verdict == DOES_NOT_HOLD


def test_too_few_scenes_are_inconclusive_even_when_all_gain():
    sens = sensitivity_table({("strict", "reestimated", "render"): _contrib([5, 6, 7, 8], [1, 2, 1, 1])}, ["nms"])
    r = _row(sens)
    assert r.fc_added_ci_low > 0 and r.fc_added_p == pytest.approx(1 / 16)  # the best 4 scenes can give
    assert r.verdict == INCONCLUSIVE and r.scenes_needed == 5


def test_rows_non_negative_by_construction_are_not_testable():
    assert not is_testable("raw", "difference") and is_testable("nms", "difference") and is_testable("cluster", "difference")
    assert not is_testable("nms", "provenance") and not is_testable("nms", "newly covered")
    sens = sensitivity_table({("strict", "reestimated", "render"): _contrib([3, 5, 2, 4, 6], [1, 1, 2, 1, 1],
                                                                            branch="raw")}, ["raw"])
    assert set(sens["verdict"]) == {NOT_TESTABLE} and not sens["holds"].any()
    nms = sensitivity_table({("strict", "reestimated", "render"): _contrib([3, 5, 2, 4, 6], [1, 1, 2, 1, 1])}, ["nms"])
    assert set(nms.loc[nms["contribution"] != "difference", "verdict"]) == {NOT_TESTABLE}
    assert set(nms["contribution"]) == {"difference", "provenance", "newly covered"}


def test_headline_states_the_verdict_and_the_base_interval():
    sens = sensitivity_table({("strict", "reestimated", "render"): _contrib([3, 5, 2, 4, 6, 3], [1, 1, 2, 1, 1, 1])},
                             ["nms"])
    text = rp.verdict_sentence(sens, "nms")
    assert text.startswith("**Over 6 scenes, the paper's conclusion that novel views add force-closure grasps and "
                           "covered objects holds** under the base reading (nms branch): real+nvs has +3.8 "
                           "force-closure grasps per scene more than real (95 % interval +")
    assert text.count(". ") == 0  # one sentence
    details = rp.verdict_details(sens, "nms")
    assert "the conclusion holds under 2, does not hold under 0 and is inconclusive under 0" in details
    few = sensitivity_table({("strict", "reestimated", "render"): _contrib([5, 6, 7], [1, 2, 1])}, ["nms"])
    assert "covered objects is inconclusive** under the base reading" in rp.verdict_sentence(few, "nms")
    details = rp.verdict_details(few, "nms")
    assert "inconclusive under 2;" in details
    assert "With 3 scenes the paired test cannot reach 5 %: it needs at least 5." in details


def test_the_paper_fc_reading_and_g_real_from_the_camera():
    from nvsgrasp.config import build_config

    assert fc_mode_of({"mode": "graspnetapi"}) == "graspnetapi"
    assert fc_mode_of({"mode": "graspnetapi", "graspnetapi_friction_coefficients": list(PAPER_FRICTION_COEFFICIENTS)}) \
        == "paper"
    assert fc_mode_of({}) == "strict"
    cfg = build_config("demo")
    alts = alternative_readings(cfg)
    assert {r.key for r in alts} == {("graspnetapi", "reestimated", "render"), ("paper", "reestimated", "render"),
                                     ("strict", "network", "render"), ("graspnetapi", "network", "render"),
                                     ("paper", "network", "render"), ("strict", "reestimated", "dataset")}
    paper = next(r for r in alts if r.key == ("paper", "reestimated", "render"))
    pcfg = build_config("demo", paper.overrides)
    assert tuple(pcfg.evaluate.graspnetapi_friction_coefficients) == PAPER_FRICTION_COEFFICIENTS
    assert base_reading(pcfg).key == paper.key
    camera = next(r for r in alts if r.real_source == "dataset")
    assert build_config("demo", camera.overrides).detect.real_source == "dataset" and camera.name == "G_real from the camera"
    # graspnetapi with network widths waits for the readings it is made of (their evaluations and detections)
    both = next(r for r in alts if r.key == ("graspnetapi", "network", "render"))
    assert {r.key for r in prerequisites(both, alts)} == {("graspnetapi", "reestimated", "render"),
                                                         ("strict", "network", "render")}
    assert prerequisites(camera, alts) == [] and prerequisites(paper, alts) == []
    assert Reading("strict", "reestimated").name == ""
