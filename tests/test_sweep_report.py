"""nvsgrasp.sweep on hand-made points and costs tables whose answers are worked out on paper."""

import io

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from nvsgrasp import sweep as sw
from nvsgrasp.report import Report

PNG = b"\x89PNG\r\n\x1a\n"
GRID = sw.Grid((1, 3), (0, 4), ("dataset", "synthesized"))
SCENES = ("a", "b", "c")


def _rows(scene, m, n, strategy, branch, fc, cov, sets=None):
    """Count rows of one (scene, point, branch): ``fc`` / ``cov`` map set -> n_fc / n_covered."""
    return [{"scene": scene, "num_real": m, "num_novel": n, "strategy": strategy, "branch": branch, "set": s,
             "n_fc": fc[s], "n_grasps": 3 * fc[s] + 1, "n_covered": cov[s], "n_objects": 5}
            for s in (sets or fc)]


def _default(scene, m, n, strategy, branch):
    """Every point unless overridden: real 10 FC / 2 objects; the novel views add n FC grasps and one
    object (N > 0); the dataset's images at the same poses add 2n FC grasps and two objects."""
    if n == 0:
        return {"real": 10}, {"real": 2}
    fc = {"real": 10, "nvs": n, "real+nvs": 10 + n}
    cov = {"real": 2, "nvs": 1, "real+nvs": 3}
    if strategy == "dataset":
        fc |= {"oracle": 2 * n, "real+oracle": 10 + 2 * n}
        cov |= {"oracle": 2, "real+oracle": 4}
    return fc, cov


#: nms, M = 1, N = 4, dataset: (real, real+nvs, real+oracle) FC and covered, per scene.
SPECIAL = {"a": ((10, 14, 18), (2, 3, 4)),   # added 4 / 1, oracle 8 / 2: recovered 0.5 / 0.5
           "b": ((5, 6, 9), (1, 1, 1)),      # added 1 / 0, oracle 4 / 0: recovered 0.25 / NaN
           "c": ((8, 7, 8), (3, 3, 3))}      # added −1 / 0, oracle 0 / 0: recovered NaN / NaN


def _tables():
    rows, costs = [], []
    for scene in SCENES:
        for p in GRID.points():
            if (scene, p.label) == ("c", "M3-N4-synthesized"):  # failed, no counts
                costs.append({"scene": scene, "num_real": 3, "num_novel": 4, "strategy": "synthesized",
                              "n_novel_views": None, **dict.fromkeys(sw.SECONDS_COLUMNS, np.nan),
                              "status": "failed", "error": "CUDA out of memory\nTraceback (most recent call last)"})
                continue
            # scene c's N = 0 rows name a strategy (the config's default): they are the shared run
            strategy = "dataset" if (scene == "c" and p.num_novel == 0) else p.strategy
            for branch in ("raw", "nms"):
                fc, cov = _default(scene, p.num_real, p.num_novel, p.strategy, branch)
                if (branch, p.label) == ("nms", "M1-N4-dataset"):
                    (f0, f1, f2), (c0, c1, c2) = SPECIAL[scene]
                    fc = {"real": f0, "nvs": f1 - f0 + 2, "real+nvs": f1, "oracle": 3, "real+oracle": f2}
                    cov = {"real": c0, "nvs": 1, "real+nvs": c1, "oracle": 1, "real+oracle": c2}
                if p.num_novel == 0 and scene == "b":  # b gives real+nvs at N = 0 too, equal to real
                    fc, cov = fc | {"real+nvs": fc["real"]}, cov | {"real+nvs": cov["real"]}
                rows += _rows(scene, p.num_real, p.num_novel, strategy, branch, fc, cov)
            costs.append({"scene": scene, "num_real": p.num_real, "num_novel": p.num_novel, "strategy": strategy,
                          "n_novel_views": p.num_novel, "fit_s": 30.0, "views_s": 2.0, "render_s": float(p.num_novel),
                          "detect_novel_s": float(p.num_novel), "detect_oracle_s": 0.5 * p.num_novel,
                          "status": "completed", "error": None})
    costs = pd.DataFrame(costs)
    # b's M3-N4-dataset failed after its counts were written: listed, left out of the curves
    hit = (costs["scene"] == "b") & (costs["num_real"] == 3) & (costs["num_novel"] == 4) & \
        (costs["strategy"] == "dataset")
    costs.loc[hit, ["status", "error"]] = ["failed", "eval crashed"]
    return pd.DataFrame(rows), costs


@pytest.fixture(scope="module")
def tables():
    return _tables()


@pytest.fixture(scope="module")
def derived(tables):
    return sw.derived_table(*tables)


@pytest.fixture(scope="module")
def curves(derived):
    return sw.curves_table(derived, GRID)


@pytest.fixture(scope="module")
def report(tables):
    return sw.build_sweep_report(*tables, GRID.to_dict(), meta={"dataset": "synthetic"})  # as the flow passes it


def _row(df, **eq):
    for k, v in eq.items():
        df = df[df[k] == v]
    assert len(df) == 1, eq
    return df.iloc[0]


def _curve(curves, quantity, m, strategy, n, branch="nms"):
    return _row(curves, branch=branch, quantity=quantity, num_real=m, strategy=strategy, num_novel=n)


# ---------------------------------------------------------------------- grid
def test_grid_defaults_aliases_and_round_trip():
    full = sw.Grid.full()
    assert (full.num_real, full.num_novel) == ((1, 2, 3, 5), (0, 2, 4, 8, 16, 32))
    assert full.strategies == ("dataset", "synthesized", "random", "coverage") == sw.STRATEGIES
    demo = sw.Grid.demo()
    assert (demo.num_real, demo.num_novel, demo.strategies) == ((1, 3), (0, 4, 16), sw.STRATEGIES)
    assert sw.Grid.parse(None) == full and sw.Grid.parse({}) == full
    g = sw.Grid.parse({"M": [3, 1], "N": [16, 0, 4], "strategies": ["coverage", "dataset"]})
    assert (g.num_real, g.num_novel, g.strategies) == ((1, 3), (0, 4, 16), ("coverage", "dataset"))
    assert sw.Grid.parse({"num_real": [2], "num_novel": [8]}) == sw.Grid((2,), (8,), sw.STRATEGIES)
    assert sw.Grid.parse(g.to_dict()) == g and sw.Grid.parse(g) is g
    assert sw.Grid.parse("demo") == demo and sw.Grid.parse("full") == full
    assert sw.Grid.parse({"M": 3, "strategies": "random"}) == sw.Grid((3,), full.num_novel, ("random",))


@pytest.mark.parametrize(("obj", "match"), [
    ({"num_views": [1]}, "unknown key 'num_views'"),
    ({"M": [1], "num_real": [2]}, "'M' and 'num_real' both give num_real"),
    ({"num_novel": []}, "'num_novel': the list is empty"),
    ({"strategies": []}, "'strategies': the list is empty"),
    ({"N": [0, 2.5]}, "'N': 2.5 is not an integer"),
    ({"M": ["3"]}, "'M': '3' is not an integer"),
    ({"M": [True]}, "'M': True is not an integer"),
    ({"N": [4, -2]}, "'N': -2 is negative"),
    ({"num_real": [0, 1]}, "'num_real': 0 is below 1"),
    ({"M": [1, 3, 1]}, "'M': 1 appears more than once"),
    ({"strategies": ["dataset", "nearest"]}, "'strategies': unknown strategy 'nearest'"),
    ({"strategies": ["random", "random"]}, "'strategies': 'random' appears more than once"),
    ({"strategies": [3]}, "'strategies': 3 is not a strategy name"),
    ({"N": "4"}, "'N': expected a list of integers"),
    ([1, 2], "expected a mapping"),
    ("paper", "unknown grid name 'paper'"),
])
def test_grid_parse_errors_name_the_key(obj, match):
    with pytest.raises(ValueError, match=match):
        sw.Grid.parse(obj)


def test_grid_points_labels_and_overrides():
    pts = sw.Grid.demo().points()
    assert len(pts) == 2 * (1 + 2 * 4)  # per M: N = 0 once, then 2 N × 4 strategies
    assert [p.label for p in pts[:6]] == ["M1-N0", "M1-N4-dataset", "M1-N4-synthesized", "M1-N4-random",
                                          "M1-N4-coverage", "M1-N16-dataset"]
    zero = [p for p in pts if p.num_novel == 0]
    assert [(p.num_real, p.strategy) for p in zero] == [(1, "none"), (3, "none")]
    p = sw.GridPoint(3, 16, "coverage")
    assert p.label == "M3-N16-coverage"
    assert p.overrides() == {"views": {"num_real": 3, "num_novel": 16, "novel_strategy": "coverage"}}
    assert sw.GridPoint(3, 0, "none").overrides() == {"views": {"num_real": 3, "num_novel": 0}}
    with pytest.raises(ValueError, match="N = 0 goes with strategy 'none'"):
        sw.GridPoint(3, 0, "dataset")
    with pytest.raises(ValueError, match="N = 0 goes with strategy 'none'"):
        sw.GridPoint(3, 4, "none")
    with pytest.raises(ValueError, match="unknown strategy 'nbv'"):
        sw.GridPoint(3, 4, "nbv")


def test_expand_replicates_the_n0_rows_to_every_strategy():
    t = pd.DataFrame({"num_novel": [0, 4, 0], "strategy": ["none", "dataset", "none"], "v": [1, 2, 3]})
    out = GRID.expand(t)
    assert len(out) == 1 + 2 * 2
    assert "none" not in set(out["strategy"])
    n0 = out[out["num_novel"] == 0]
    assert sorted(zip(n0["strategy"], n0["v"])) == [("dataset", 1), ("dataset", 3), ("synthesized", 1),
                                                    ("synthesized", 3)]
    assert _row(out, num_novel=4)["v"] == 2


# ---------------------------------------------------------------------- input tables
def test_validation_names_what_is_wrong(tables):
    points, costs = tables
    with pytest.raises(ValueError, match=r"points table lacks column\(s\) \['n_covered'\]"):
        sw.validate_points(points.drop(columns="n_covered"))
    with pytest.raises(ValueError, match=r"costs table lacks column\(s\) \['render_s', 'status'\]"):
        sw.validate_costs(costs.drop(columns=["render_s", "status"]))
    with pytest.raises(ValueError, match="unknown set 'all'"):
        sw.validate_points(points.assign(set="all"))
    with pytest.raises(ValueError, match="column 'n_fc': 2.5 is not an integer"):
        sw.validate_points(points.assign(n_fc=2.5))
    with pytest.raises(ValueError, match="column 'n_fc': missing value"):
        sw.validate_points(points.assign(n_fc=np.nan))
    with pytest.raises(ValueError, match="points table: more than one row for scene='a'"):
        sw.validate_points(pd.concat([points, points.head(1)]))
    with pytest.raises(ValueError, match="strategy 'none' with num_novel = 4"):
        sw.validate_points(points.assign(strategy="none"))
    with pytest.raises(ValueError, match="outside the grid"):
        sw.validate_points(points, sw.Grid((1,), (0, 4), ("dataset", "synthesized")))
    with pytest.raises(ValueError, match="column 'status': 'done'"):
        sw.validate_costs(costs.assign(status="done"))
    with pytest.raises(ValueError, match="column 'n_novel_views': missing value"):
        sw.validate_costs(costs.assign(n_novel_views=None, status="completed"))
    with pytest.raises(ValueError, match="negative seconds"):
        sw.validate_costs(costs.assign(fit_s=-1.0))
    ok = sw.validate_points(points, GRID)
    assert set(ok.loc[ok["num_novel"] == 0, "strategy"]) == {"none"}  # c's "dataset" N = 0 rows normalised
    assert ok["n_fc"].dtype == "int64"


# ---------------------------------------------------------------------- derived
def test_derived_quantities_by_hand(derived):
    a, b, c = (_row(derived, scene=s, branch="nms", num_real=1, num_novel=4, strategy="dataset") for s in SCENES)
    assert (a["added_fc"], a["added_objects"], a["oracle_added_fc"], a["oracle_added_objects"]) == (4, 1, 8, 2)
    assert (a["recovered_fc"], a["recovered_objects"]) == (0.5, 0.5)
    assert a["nvs_compute_s"] == 30 + 2 + 4 + 4
    assert (a["s_per_added_fc"], a["s_per_added_object"]) == (10.0, 40.0)
    assert (a["camera_s"], a["camera_s_per_oracle_added_fc"], a["camera_s_per_oracle_added_object"]) == (8, 1, 4)
    # the real camera's whole cost: 4 moves x 2 s + detection on its 4 images (0.5 s x N = 2 s)
    assert (a["real_s"], a["real_s_per_oracle_added_fc"]) == (10.0, 10.0 / 8)
    # b: the oracle adds no object, so nothing to recover there; no object added, no seconds per object
    assert (b["added_fc"], b["oracle_added_fc"], b["recovered_fc"]) == (1, 4, 0.25)
    assert np.isnan(b["recovered_objects"]) and np.isnan(b["s_per_added_object"])
    assert np.isnan(b["camera_s_per_oracle_added_object"]) and b["camera_s_per_oracle_added_fc"] == 2.0
    # c: novel views cost a grasp (−1), the oracle adds nothing: every ratio is NaN
    assert (c["added_fc"], c["oracle_added_fc"]) == (-1, 0)
    for q in ("recovered_fc", "recovered_objects", "s_per_added_fc", "camera_s_per_oracle_added_fc"):
        assert np.isnan(c[q]), q
    assert set(derived["status"]) == {"completed", "failed"}
    assert _row(derived, scene="b", branch="nms", num_real=3, num_novel=4, strategy="dataset")["status"] == "failed"


def test_derived_without_oracle_and_at_n0(derived):
    s = _row(derived, scene="a", branch="raw", num_real=3, num_novel=4, strategy="synthesized")
    assert (s["added_fc"], s["added_objects"]) == (4, 1)
    for q in ("oracle_added_fc", "oracle_added_objects", "recovered_fc", "camera_s_per_oracle_added_fc"):
        assert np.isnan(s[q]), q
    assert s["camera_s"] == 8.0 and s["s_per_added_fc"] == (30 + 2 + 4 + 4) / 4
    for scene in SCENES:  # a and c give only the real set at N = 0, b also real+nvs: nothing added either way
        z = _row(derived, scene=scene, branch="nms", num_real=1, num_novel=0)
        assert z["strategy"] == "none"
        assert (z["added_fc"], z["added_objects"], z["oracle_added_fc"], z["camera_s"]) == (0, 0, 0, 0)
        assert np.isnan(z["recovered_fc"]) and np.isnan(z["s_per_added_fc"])
    with pytest.raises(ValueError, match="camera_move_s"):
        sw.derived_table(*_tables(), camera_move_s=-1.0)


def test_camera_move_seconds_scale_the_camera_columns(tables):
    d = sw.derived_table(*tables, camera_move_s=3.0)
    a = _row(d, scene="a", branch="nms", num_real=1, num_novel=4, strategy="dataset")
    assert (a["camera_s"], a["camera_s_per_oracle_added_fc"]) == (12.0, 1.5)


# ---------------------------------------------------------------------- curves and tables
def test_curves_medians_and_quartiles(curves):
    r = _curve(curves, "added_fc", 1, "dataset", 4)  # over [4, 1, −1]
    assert (r["median"], r["q25"], r["q75"], r["n_scenes"]) == (1.0, 0.0, 2.5, 3)
    r = _curve(curves, "recovered_fc", 1, "dataset", 4)  # over [0.5, 0.25]; c's is NaN
    assert (r["median"], r["q25"], r["q75"], r["n_scenes"]) == (0.375, 0.3125, 0.4375, 2)
    r = _curve(curves, "recovered_objects", 1, "dataset", 4)  # a's alone
    assert (r["median"], r["n_scenes"]) == (0.5, 1)
    r = _curve(curves, "s_per_added_fc", 1, "dataset", 4)  # over [10, 40]
    assert (r["median"], r["q25"], r["q75"], r["n_scenes"]) == (25.0, 17.5, 32.5, 2)
    # no oracle for synthesized: no row for its oracle quantities at N > 0
    assert _row_count(curves, "oracle_added_fc", "synthesized", 4) == 0


def _row_count(curves, quantity, strategy, n):
    return int(((curves["quantity"] == quantity) & (curves["strategy"] == strategy) & (curves["num_novel"] == n)).sum())


def test_curves_replicate_n0_and_leave_failed_points_out(curves):
    assert "none" not in set(curves["strategy"])
    for strategy in GRID.strategies:
        r = _curve(curves, "added_fc", 1, strategy, 0)
        assert (r["median"], r["n_scenes"]) == (0.0, 3)
    assert _curve(curves, "added_fc", 3, "dataset", 4)["n_scenes"] == 2  # b's failed after counting
    assert _curve(curves, "added_fc", 3, "synthesized", 4)["n_scenes"] == 2  # c's failed, no counts
    assert _curve(curves, "added_fc", 3, "dataset", 4, branch="raw")["median"] == 4.0


def test_upper_bound_and_cost_tables(report):
    ub = report.tables["upper_bound"]
    assert set(ub["branch"]) == {"raw", "nms"} and (ub["num_novel"] > 0).all()
    r = _row(ub, branch="nms", strategy="dataset", num_real=1, num_novel=4)
    assert (r["nvs_added_fc"], r["oracle_added_fc"], r["recovered_fc"], r["n_scenes"]) == (1.0, 4.0, 0.375, 3)
    assert (r["nvs_added_objects"], r["oracle_added_objects"], r["recovered_objects"]) == (0.0, 0.0, 0.5)
    r = _row(ub, branch="nms", strategy="synthesized", num_real=1, num_novel=4)
    assert r["nvs_added_fc"] == 4.0 and np.isnan(r["oracle_added_fc"]) and np.isnan(r["recovered_fc"])
    cost = report.tables["cost"]
    r = _row(cost, branch="nms", strategy="dataset", num_real=1, num_novel=4)
    assert (r["nvs_compute_s"], r["s_per_added_fc"], r["camera_s"], r["camera_s_per_oracle_added_fc"]) == \
        (40.0, 25.0, 8.0, 1.5)
    assert (r["fit_s"], r["detect_oracle_s"], r["n_novel_views"], r["n_scenes"]) == (30.0, 2.0, 4.0, 3)


def test_failed_points_are_listed(report):
    f = report.tables["failed"]
    assert sorted(zip(f["scene"], f["point"], f["status"])) == [("b", "M3-N4-dataset", "failed"),
                                                                ("c", "M3-N4-synthesized", "failed")]
    assert _row(f, scene="c")["error"] == "CUDA out of memory"
    points, costs = _tables()
    keep = ~((points["scene"] == "a") & (points["num_real"] == 1) & (points["num_novel"] == 0))
    keep_c = ~((costs["scene"] == "a") & (costs["num_real"] == 1) & (costs["num_novel"] == 0))
    f = sw.failed_table(sw.validate_points(points[keep]), sw.validate_costs(costs[keep_c]), GRID)
    assert _row(f, scene="a")[["point", "status"]].tolist() == ["M1-N0", "missing"]


# ---------------------------------------------------------------------- figures and report
def _is_png(data: bytes) -> bool:
    Image.open(io.BytesIO(data)).verify()
    return data.startswith(PNG)


def test_report_figures_tables_and_markdown(report, tables):
    assert isinstance(report, Report)
    assert set(report.figures) == set(sw.FIGURES)
    assert all(_is_png(v) for v in report.figures.values())
    assert set(report.tables) == {"points", "costs", "derived", "curves", "upper_bound", "cost", "failed"}
    for t in report.tables.values():  # the flow writes them as Parquet
        t.to_parquet(io.BytesIO(), index=False)
    md = report.markdown
    for name in sw.FIGURES:
        assert f"]({name})" in md, name
    # headline at M = 3, N = 4 (nearest the paper's 3 / 16), nms: dataset over a and c (b failed)
    assert "Over 3 scenes with the nms branch, at M = 3 real views and N = 4 novel views" in md
    assert "dataset +4 FC grasps and +1 objects (2 of 3 scenes; 50 % and 50 % of what real images" in md
    assert "; synthesized +4 FC grasps and +1 objects (2 of 3 scenes)." in md
    assert "## Real-view upper bound (nms)" in md and "## Cost (nms)" in md
    assert "| c | M3-N4-synthesized | failed | CUDA out of memory |" in md and "Traceback" not in md
    assert "This sweep covers 3 scenes at 6 grid points each (2 scene-points failed or missing" in md
    assert "- dataset: `synthetic`" in md


def test_figures_never_fail_on_nan_empty_or_a_single_value(tables):
    points, costs = tables
    empty = sw.curves_table(sw.derived_table(points.head(0), costs.head(0)), GRID)
    assert empty.empty
    one = sw.Grid((3,), (4,), ("dataset",))
    nan_costs = costs.assign(**dict.fromkeys(sw.SECONDS_COLUMNS, np.nan))
    sel = (points["num_real"] == 3) & (points["num_novel"] == 4) & (points["strategy"] == "dataset")
    single = sw.curves_table(sw.derived_table(points[sel], nan_costs), one)
    assert len(single) and np.isnan(single["median"]).sum() == 0  # NaN quantities have no row
    figs = sw.sweep_figures(single, one, "nms")
    assert set(figs) == set(sw.FIGURES)
    assert all(_is_png(v) for v in figs.values())
    r = sw.build_sweep_report(points.head(0), costs.head(0), GRID, branch="cluster")  # empty curves
    assert set(r.figures) == set(sw.FIGURES)
    assert all(_is_png(v) for v in r.figures.values())
    assert "No completed sweep point with novel views" in r.markdown
    assert "No counts for branch 'cluster'" in r.markdown
    assert "No scene has a completed point" in r.markdown
