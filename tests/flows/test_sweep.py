"""The sweep flow in-process on the smoke dataset (one scene): the plan printed before the start, one
fit per M shared by every N and strategy, each image detected once, a rerun that computes nothing,
an extended grid that computes only the new points, and a failing point that stops no other.

Every run is the real stage graph (smoke profile: the pretrained detector, 160x90 images) against a
Prefect test server; the first sweep runs once per module and each test works on a copy of its root.
"""

import shutil
from pathlib import Path

import pandas as pd
import pytest
from flow_helpers import manifests

from flows.progress import RunObserver
from storage import ArtifactStore, codecs
from tasks.stages import DETECT_VIEW

# A flow run end to end on a real Prefect server: in `make test`, not in `make check`.
pytestmark = pytest.mark.e2e

GRID = {"num_real": [1], "num_novel": [0, 2], "strategies": ["dataset", "coverage"]}


def _sweep(dataset, root, grid=GRID, **kw):
    from flows.sweep import run_sweep

    return run_sweep(dataset=str(dataset), scenes=[0], profile="smoke", grid=grid, artifacts=str(root), **kw)


def _images(root) -> set[tuple]:
    """Every (kind, view id, pose) the detector is shown across the sweep's views artifacts: each rendered
    view, and the dataset image of each novel view that has one (oracle). The splat is one per M here."""
    store = ArtifactStore(root)
    out = set()
    for sc, st, key in store.iter_artifacts(stage="views"):
        views = codecs.read_views(store, store.ref(st, sc, key))
        for r in views.itertuples():
            out.add((r.kind, int(r.view_id), tuple(r.pose)))
            if r.kind == "novel" and r.has_gt:
                out.add(("oracle", int(r.view_id), tuple(r.pose)))
    return out


def _count(root, stage) -> int:
    return sum(1 for _ in ArtifactStore(root).iter_artifacts(stage=stage))


@pytest.fixture(scope="module")
def first(prefect_api, smoke_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep") / "artifacts"
    result = _sweep(smoke_dataset, root)
    return {"root": root, "result": result, "manifests": manifests(root)}


def _copy(first, tmp_path):
    root = tmp_path / "artifacts"
    shutil.copytree(first["root"], root)
    return root


def test_first_sweep_fits_once_and_detects_each_image_once(first):
    res, root = first["result"], first["root"]
    labels = [p["label"] for p in res["points"]]
    assert len(labels) == 3, labels  # N = 0 once, then N = 2 for each strategy
    assert all(e["status"] == "completed" for p in res["points"] for e in p["scenes"].values()), res["points"]
    assert res["plan"]["fits"] == {"needed": 1, "cached": 0}
    assert res["plan"]["evaluations"]["needed"] == 3 * 4  # 3 points x 4 branches
    assert res["computed"]["fits"] == 1 and _count(root, "splat") == 1
    images = _images(root)
    assert any(k == "oracle" for k, *_ in images)
    assert _count(root, DETECT_VIEW) == len(images) == res["computed"]["per-view detections"]
    report = pd.read_parquet(f"{res['report_dir']}/upper_bound.parquet")
    assert set(report["strategy"]) >= {"dataset", "coverage"}
    md = Path(res["report_md"]).read_text()
    for fig in ("fc_added_vs_n.png", "objects_added_vs_n.png", "recovered_vs_n.png", "cost_vs_n.png"):
        assert fig in md
        assert Path(res["report_dir"], fig).read_bytes()[:4] == b"\x89PNG"


def test_plan_keys_are_the_keys_the_run_writes(first):
    """The plan (tasks.plan.item_keys) predicts every artifact key the run wrote."""
    from flows.scheduler import all_branches
    from nvsgrasp.config import build_config, merge_overrides
    from tasks.common import SceneInput
    from tasks.plan import fingerprint_of, item_keys

    res = first["result"]
    point = next(p for p in res["points"] if p["strategy"] == "coverage")
    cfg = build_config("smoke", merge_overrides(point["overrides"], {"run": {"readings": False}}))
    si = SceneInput(res["dataset"], 0, cfg.dataset.camera)
    keys = item_keys("0000", si, cfg, all_branches(), fingerprint_of(si))
    assert keys == {st: a["key"] for st, a in point["scenes"]["0000"]["artifacts"].items()}


class _Notes(RunObserver):
    def __init__(self):
        self.notes = []

    def note(self, text):
        self.notes.append(text)


def test_rerun_of_a_finished_sweep_computes_nothing(first, tmp_path):
    root = _copy(first, tmp_path)
    before = manifests(root)
    seen = _Notes()
    res = _sweep(first["result"]["dataset"], root, observer=seen)
    assert all(c["needed"] == c["cached"] for c in res["plan"].values()), res["plan"]
    assert set(res["computed"].values()) == {0}, res["computed"]
    assert manifests(root) == before  # no artifact rewritten
    assert "fits: 1 needed, 1 cached, 0 to compute" in seen.notes[0]  # told before the start


def test_extended_grid_computes_only_the_new_points(first, tmp_path):
    root = _copy(first, tmp_path)
    before_images = _images(root)
    before = manifests(root)
    grid = {**GRID, "num_novel": [0, 2, 3]}
    res = _sweep(first["result"]["dataset"], root, grid=grid)
    assert res["plan"]["fits"] == {"needed": 1, "cached": 1}
    new = {k: v for k, v in manifests(root).items() if k not in before}
    stages = pd.Series([st for _, st, _ in new]).value_counts().to_dict()
    assert "splat" not in stages and "real" not in stages and "load" not in stages
    assert stages["render"] == stages["detect"] == stages["views"] == 2  # N = 3 under each strategy
    assert sum(v for k, v in stages.items() if k.startswith("eval-")) == 2 * 4
    assert res["computed"]["evaluations"] == 2 * 4 and res["computed"]["fits"] == 0
    new_images = _images(root) - before_images
    assert 0 < len(new_images) == stages[DETECT_VIEW] == res["computed"]["per-view detections"]
    assert all(before[k] == v for k, v in manifests(root).items() if k in before)


def test_a_failing_point_stops_no_other(first, tmp_path):
    """views.real_center = 0 puts M = 3's real views at ids -1..1: that point fails in ``real``, M = 1 goes on."""
    root = _copy(first, tmp_path)
    res = _sweep(first["result"]["dataset"], root, grid={"num_real": [1, 3], "num_novel": [2], "strategies": ["dataset"]},
                 config={"views": {"real_center": 0}})
    status = {p["label"]: p["scenes"]["0000"] for p in res["points"]}
    bad = [e for lab, e in status.items() if lab.startswith("M3")]
    good = [e for lab, e in status.items() if lab.startswith("M1")]
    assert bad and all(e["status"] == "failed" and "views.real_center" in e["error"] for e in bad)
    assert good and all(e["status"] == "completed" for e in good)
    costs = pd.read_parquet(f"{res['report_dir']}/costs.parquet")
    assert set(costs["status"]) == {"completed", "failed"}
