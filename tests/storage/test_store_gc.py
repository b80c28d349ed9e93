"""gc removes only what it can prove unused (docs/storage.md, "gc"): never on an unreadable run.json,
never what a run newer than the newest recorded one may be writing."""

import json
import os
import re
import uuid

import pytest

import storage
from storage import ArtifactError, ArtifactStore
from storage.runs import make_run_key, write_run

K1, K2, K3 = "1111111111111111", "2222222222222222", "3333333333333333"
PAST, FUTURE = "2000-01-01T00:00:00+00:00", "2099-01-01T00:00:00+00:00"


def _run(store, run_key, key, created):
    """A run.json whose scene 0000 used the views artifact ``key``."""
    write_run(store, {
        "run_key": run_key, "created": created, "dataset": "d", "profile": "smoke", "config": {},
        "scenes": {"0000": {"status": "completed", "error": None,
                            "artifacts": {"views": {"key": key, "path": store.ref("views", "0000", key).uri}}}},
        "report": None,
    })


def _root(tmp_path):
    store = ArtifactStore(tmp_path)
    for k in (K1, K2, K3):
        store.save("views", "0000", k, {"views.parquet": k.encode()})
    return store


def _snapshot(root):
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


@pytest.mark.parametrize("text", ["garbage{{{", "{}", None])
def test_unreadable_run_stops_gc_and_removes_nothing(tmp_path, text):
    store = _root(tmp_path)
    rk = make_run_key("d", ["0000"], "smoke", {})
    _run(store, rk, K1, FUTURE)
    bad = tmp_path / "runs" / "abcdefabcdefabcd" / "run.json"
    bad.parent.mkdir()
    if text is not None:
        bad.write_text(text)
    (tmp_path / "scenes" / "0000" / "views" / ".tmp-old").mkdir()
    before = _snapshot(tmp_path)
    for dry in (True, False):
        with pytest.raises(ArtifactError) as exc:
            storage.gc(tmp_path, dry_run=dry)
        msg = str(exc.value)
        assert msg.startswith(f"{bad}: ") and "nothing" in msg and "--ignore-unreadable-runs" in msg
        assert len(msg.splitlines()) == 1
    assert _snapshot(tmp_path) == before


def test_ignore_unreadable_runs_keeps_the_run_and_says_so(tmp_path):
    store = _root(tmp_path)
    rk = make_run_key("d", ["0000"], "smoke", {})
    _run(store, rk, K1, FUTURE)
    bad = tmp_path / "runs" / "abcdefabcdefabcd" / "run.json"
    bad.parent.mkdir()
    bad.write_text("garbage{{{")
    with pytest.warns(UserWarning, match=re.escape(str(bad))):
        removed = storage.gc(tmp_path, ignore_unreadable_runs=True)
    views = tmp_path / "scenes" / "0000" / "views"
    assert sorted(removed) == sorted([str(views / K2), str(views / K3)])
    assert bad.is_file()  # the unreadable run itself is never removed
    assert store.check("views", "0000", K1).state == "valid"


def test_only_unreadable_runs_and_the_flag_removes_no_artifact(tmp_path):
    _root(tmp_path)
    bad = tmp_path / "runs" / "abcdefabcdefabcd" / "run.json"
    bad.parent.mkdir(parents=True)
    bad.write_text("garbage{{{")
    with pytest.warns(UserWarning):
        assert storage.gc(tmp_path, ignore_unreadable_runs=True) == []
    assert len(storage.list_artifacts(tmp_path)) == 3


def test_no_runs_no_artifact_removed(tmp_path):
    _root(tmp_path)
    assert storage.gc(tmp_path) == []
    assert len(storage.list_artifacts(tmp_path)) == 3


def test_artifacts_newer_than_the_newest_run_are_kept(tmp_path):
    """A run in progress writes artifacts no run.json names yet; they are newer than every run."""
    store = _root(tmp_path)  # K1..K3 created now
    rk = make_run_key("d", ["0000"], "smoke", {})
    _run(store, rk, K1, PAST)
    views = tmp_path / "scenes" / "0000" / "views"
    (views / ".tmp-writing").mkdir()  # a writer of the run in progress
    (views / ".tmp-crashed").mkdir()  # a writer that died long before the run
    os.utime(views / ".tmp-crashed", (946_000_000, 946_000_000))  # 1999
    assert storage.gc(tmp_path, dry_run=True) == [str(views / ".tmp-crashed")]
    assert storage.gc(tmp_path) == [str(views / ".tmp-crashed")]
    assert {r["key"] for r in storage.list_artifacts(tmp_path)} == {K1, K2, K3}
    assert (views / ".tmp-writing").is_dir()


def test_corrupt_artifacts_go_only_when_older_than_the_newest_run(tmp_path):
    store = _root(tmp_path)
    rk = make_run_key("d", ["0000"], "smoke", {})
    views = tmp_path / "scenes" / "0000" / "views"
    (views / K2 / "manifest.json").write_text("{")
    (views / K3 / "manifest.json").write_text("{")
    for p in [views / K3, *(views / K3).iterdir()]:
        os.utime(p, (946_000_000, 946_000_000))
    _run(store, rk, K1, "2010-01-01T00:00:00+00:00")
    assert storage.gc(tmp_path) == [str(views / K3)]
    assert {r["key"] for r in storage.list_artifacts(tmp_path)} == {K1, K2}


def test_gc_keeps_what_recent_runs_use(tmp_path):
    store = _root(tmp_path)
    old = make_run_key("d", ["0000"], "smoke", {"v": 1})
    new = make_run_key("d", ["0000"], "smoke", {"v": 2})
    _run(store, old, K1, "2099-01-01T00:00:00+00:00")
    _run(store, new, K2, "2099-01-02T00:00:00+00:00")
    (tmp_path / "scenes" / "0000" / "views" / ".tmp-leftover").mkdir()
    dry = storage.gc(tmp_path, keep_runs=1, dry_run=True)
    assert sorted(dry) == sorted([str(tmp_path / "runs" / old), str(tmp_path / "scenes/0000/views" / K1),
                                  str(tmp_path / "scenes/0000/views" / K3),
                                  str(tmp_path / "scenes/0000/views/.tmp-leftover")])
    assert store.check("views", "0000", K1).state == "valid"  # dry run removed nothing
    assert sorted(storage.gc(tmp_path, keep_runs=1)) == sorted(dry)
    assert [r["key"] for r in storage.list_artifacts(tmp_path)] == [K2]
    assert storage.gc(tmp_path, keep_runs=1) == []
    # keep_runs=2 keeps both runs and what they use
    store2 = _root(tmp_path / "b")
    _run(store2, old, K1, "2099-01-01T00:00:00+00:00")
    _run(store2, new, K2, "2099-01-02T00:00:00+00:00")
    assert storage.gc(tmp_path / "b", keep_runs=2) == [str(tmp_path / "b/scenes/0000/views" / K3)]
    with pytest.raises(ValueError, match="keep_runs"):
        storage.gc(tmp_path, keep_runs=-1)


def test_run_json_schema_invalid_scene_entry_stops_gc(tmp_path):
    store = _root(tmp_path)
    rk = make_run_key("d", ["0000"], "smoke", {})
    _run(store, rk, K1, FUTURE)
    path = tmp_path / "runs" / rk / "run.json"
    doc = json.loads(path.read_text())
    doc["scenes"]["0000"]["artifacts"]["views"] = 5
    path.write_text(json.dumps(doc))
    with pytest.raises(ArtifactError, match=re.escape(str(path))):
        storage.gc(tmp_path)
    assert len(storage.list_artifacts(tmp_path)) == 3


def test_gc_on_a_memory_root():
    root = f"memory://gc-{uuid.uuid4().hex[:8]}"
    store = ArtifactStore(root)
    for k in (K1, K2):
        store.save("views", "0000", k, {"views.parquet": k.encode()})
    store.fs.pipe_file(f"{store.root_path}/scenes/0000/views/.tmp-x/views.parquet", b"partial")
    _run(store, make_run_key("d", ["0000"], "smoke", {}), K1, FUTURE)
    views = f"{store.root}/scenes/0000/views"
    assert sorted(storage.gc(root)) == sorted([f"{views}/{K2}", f"{views}/.tmp-x"])
    assert [r["key"] for r in storage.list_artifacts(root)] == [K1]


def test_gc_keeps_the_artifacts_of_a_runs_other_readings(tmp_path):
    """A run's alternative readings (run.json ``readings``) use artifacts of their own: gc keeps them."""
    store = _root(tmp_path)
    rk = make_run_key("d", ["0000"], "smoke", {"v": 1})
    write_run(store, {
        "run_key": rk, "created": "2099-01-01T00:00:00+00:00", "dataset": "d", "profile": "smoke", "config": {},
        "scenes": {"0000": {"status": "completed", "error": None,
                            "artifacts": {"views": {"key": K1, "path": store.ref("views", "0000", K1).uri}}}},
        "readings": [{"fc_mode": "graspnetapi", "widths": "reestimated", "overrides": {"evaluate": {"mode": "graspnetapi"}},
                      "scenes": {"0000": {"status": "completed", "error": None,
                                          "artifacts": {"views": {"key": K2, "path": store.ref("views", "0000", K2).uri}}}}}],
        "report": None,
    })
    assert storage.gc(tmp_path, keep_runs=1) == [str(tmp_path / "scenes/0000/views" / K3)]
    assert sorted(r["key"] for r in storage.list_artifacts(tmp_path)) == [K1, K2]


def test_gc_keeps_what_a_sweep_names_and_the_per_view_detections_of_kept_detections(tmp_path):
    """Artifacts named only by a sweep (storage.sweeps) stay, and so do the ``detect-view`` and
    ``detect-net`` artifacts a kept detect artifact lists in its manifest's ``view_keys`` and
    ``pass_keys``; unnamed ones go."""
    from storage.sweeps import write_sweep

    store = _root(tmp_path)  # views K1 (the run's), K2 (the sweep's), K3 (nobody's)
    K4, K5, K6 = "4444444444444444", "5555555555555555", "6666666666666666"
    store.save("detect-view", "0000", K4, {"grasps.parquet": b"a"})
    store.save("detect-view", "0000", K5, {"grasps.parquet": b"b"})
    K7, K8 = "7777777777777777", "8888888888888888"
    store.save("detect-net", "0000", K7, {"network.npz": b"d"})
    store.save("detect-net", "0000", K8, {"network.npz": b"e"})
    store.save("detect", "0000", K6, {"grasps.parquet": b"c"}, {"summary": {"view_keys": [K4], "pass_keys": [K7]}})
    _run(store, make_run_key("d", ["0000"], "smoke", {}), K1, FUTURE)
    arts = {"views": {"key": K2, "path": store.ref("views", "0000", K2).uri},
            "detect": {"key": K6, "path": store.ref("detect", "0000", K6).uri}}
    write_sweep(store, {
        "sweep_key": "abcabcabcabcabca", "created": PAST, "dataset": "d", "profile": "smoke", "config": {},
        "grid": {"num_real": [3], "num_novel": [2], "strategies": ["dataset"]}, "camera_move_s": 2.0,
        "branch": "nms", "plan": {}, "report": None,
        "points": [{"label": "M3-N2-dataset", "num_real": 3, "num_novel": 2, "strategy": "dataset",
                    "overrides": {}, "scenes": {"0000": {"status": "completed", "error": None, "artifacts": arts}}}],
    })
    removed = storage.gc(tmp_path)
    assert sorted(removed) == sorted([str(tmp_path / "scenes" / "0000" / "views" / K3),
                                      str(tmp_path / "scenes" / "0000" / "detect-view" / K5),
                                      str(tmp_path / "scenes" / "0000" / "detect-net" / K8)])
    assert store.check("views", "0000", K2).state == "valid" and store.check("detect-view", "0000", K4).state == "valid"
    assert store.check("detect-net", "0000", K7).state == "valid"


def _sweep(store, sweep_key, key):
    """A sweep.json whose only point used the views artifact ``key`` of scene 0000."""
    from storage.sweeps import write_sweep

    write_sweep(store, {
        "sweep_key": sweep_key, "created": PAST, "dataset": "d", "profile": "smoke", "config": {},
        "grid": {"num_real": [3], "num_novel": [2], "strategies": ["dataset"]}, "camera_move_s": 2.0,
        "branch": "nms", "plan": {}, "report": None,
        "points": [{"label": "M3-N2-dataset", "num_real": 3, "num_novel": 2, "strategy": "dataset",
                    "overrides": {}, "scenes": {"0000": {"status": "completed", "error": None, "artifacts": {
                        "views": {"key": key, "path": store.ref("views", "0000", key).uri}}}}}],
    })


@pytest.mark.parametrize("text", ['{"oops":', '{"a": 1}', None])
def test_unreadable_sweep_stops_gc_and_removes_nothing(tmp_path, text):
    """A sweep folder whose sweep.json cannot be read could name any artifact: gc stops as for a run."""
    store = _root(tmp_path)
    _run(store, make_run_key("d", ["0000"], "smoke", {}), K1, FUTURE)
    sk = "abcabcabcabcabca"
    _sweep(store, sk, K2)
    bad = tmp_path / "sweeps" / sk / "sweep.json"
    if text is None:
        bad.unlink()
    else:
        bad.write_text(text)
    before = _snapshot(tmp_path)
    for dry in (True, False):
        with pytest.raises(ArtifactError) as exc:
            storage.gc(tmp_path, dry_run=dry)
        msg = str(exc.value)
        assert msg.startswith(f"{bad}: ") and "nothing" in msg and "--ignore-unreadable-runs" in msg
        assert len(msg.splitlines()) == 1
    assert _snapshot(tmp_path) == before
    # the flag goes past it, with a warning naming the file, and keeps the sweep folder itself
    with pytest.warns(UserWarning, match=re.escape(str(bad.parent))):
        removed = storage.gc(tmp_path, ignore_unreadable_runs=True)
    views = tmp_path / "scenes" / "0000" / "views"
    assert sorted(removed) == sorted([str(views / K2), str(views / K3)])
    assert (tmp_path / "sweeps" / sk).is_dir()
