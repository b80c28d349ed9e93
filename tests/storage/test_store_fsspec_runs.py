"""fsspec URL roots, run.json, and the ls/show/path functions behind `nvsgrasp artifacts` (gc: test_store_gc.py)."""

import uuid

import fsspec
import pytest

import storage
from storage import ArtifactError, ArtifactStore
from storage.runs import current_report, make_run_key, read_run, validate_run, write_report_files, write_run

K1, K2, K3 = "1111111111111111", "2222222222222222", "3333333333333333"


def _run_doc(store, run_key, key, created):
    return {
        "run_key": run_key, "created": created, "dataset": "synthetic", "profile": "smoke", "config": {},
        "scenes": {"0000": {"status": "completed", "error": None,
                            "artifacts": {"views": {"key": key, "path": store.ref("views", "0000", key).uri}}}},
        "report": None,
    }


def test_memory_root_round_trip_and_corruption():
    root = f"memory://nvs-{uuid.uuid4().hex[:8]}"
    store = ArtifactStore(root)
    assert store.root.startswith("memory://")
    ref = store.save("views", "0000", K1, {"views.parquet": b"abc" * 50})
    assert ref.uri.startswith("memory://") and ref.uri.endswith(f"/scenes/0000/views/{K1}")
    assert store.check("views", "0000", K1).state == "valid"
    assert store.read_bytes(ref, "views.parquet") == b"abc" * 50
    fs = fsspec.filesystem("memory")
    fs.pipe_file(f"{ref.uri}/views.parquet", b"abc")  # truncated behind the store's back
    assert store.check("views", "0000", K1).state == "corrupt"
    with pytest.warns(storage.CorruptArtifactWarning, match="truncated"):
        assert storage.artifact_path(store, "views", "0000", K1) == ref.uri
    assert store.save("views", "0000", K1, {"views.parquet": b"abc" * 50}) == ref
    assert store.check("views", "0000", K1).state == "valid"
    rows = storage.list_artifacts(root)
    assert [(r["scene"], r["stage"], r["key"], r["status"]) for r in rows] == [("0000", "views", K1, "valid")]
    assert storage.artifact_path(root, "views", "0000", "latest", "views.parquet") == f"{ref.uri}/views.parquet"


def test_run_json_schema(tmp_path):
    store = ArtifactStore(tmp_path)
    rk = make_run_key("synthetic", ["0000"], "smoke", {"a": 1})
    assert rk == make_run_key("synthetic", ["0000"], "smoke", {"a": 1}) != make_run_key("synthetic", ["0001"], "smoke", {"a": 1})
    doc = _run_doc(store, rk, K1, "2026-01-01T00:00:00+00:00")
    path = write_run(store, doc)
    assert path == str(tmp_path / "runs" / rk / "run.json")
    assert read_run(store, rk) == doc
    bad = {**doc, "extra": 1}
    with pytest.raises(ValueError, match="expected fields"):
        validate_run(bad)
    failed = {**doc, "scenes": {"0000": {"status": "failed", "error": None, "artifacts": {}}}}
    with pytest.raises(ValueError, match="needs its error"):
        validate_run(failed)
    with pytest.raises(storage.InvalidName):
        write_report_files(store, rk, {"../x.png": b""})
    out = write_report_files(store, rk, {"report.md": b"# hi", "scenes/0000/grasps.png": b"png"})
    assert (tmp_path / "runs" / rk / "report" / "scenes" / "0000" / "grasps.png").read_bytes() == b"png"
    assert out["report.md"].endswith("report/report.md")


def test_show_and_path_latest(tmp_path):
    store = ArtifactStore(tmp_path)
    store.save("detect", "0003", K1, {"grasps.parquet": b"1"})
    store.save("detect", "0003", K2, {"grasps.parquet": b"2"})
    shown = storage.show_artifact(tmp_path, "detect", "0003", "latest")
    assert shown["key"] == K2 and shown["status"] == "valid" and shown["files"]["grasps.parquet"]["size"] == 1
    assert storage.artifact_path(tmp_path, "detect", "0003", K1) == str(tmp_path / "scenes" / "0003" / "detect" / K1)
    with pytest.raises(ArtifactError, match="no valid detect artifact for scene 0004"):
        storage.show_artifact(tmp_path, "detect", "0004", "latest")
    with pytest.raises(ArtifactError, match="no such artifact"):
        storage.show_artifact(tmp_path, "detect", "0003", K3)


@pytest.mark.parametrize("root_kind", ["local", "memory"])
def test_report_is_current_only_when_key_and_files_match(tmp_path, root_kind):
    root = str(tmp_path) if root_kind == "local" else f"memory://rep-{uuid.uuid4().hex[:8]}"
    store = ArtifactStore(root)
    rk = K1
    write_report_files(store, rk, {"report.md": b"# a", "scenes/0000/x.png": b"png"}, report_key="k1")
    assert current_report(store, rk, "k1") == {"report.md": b"# a", "scenes/0000/x.png": b"png"}
    assert current_report(store, rk, "k2") is None
    # a new report replaces the old one entirely: the stale PNG goes
    write_report_files(store, rk, {"report.md": b"# b"}, report_key="k2")
    assert current_report(store, rk, "k2") == {"report.md": b"# b"}
    assert not store.fs.exists(store.uri_of(f"{store.root_path}/runs/{rk}/report/scenes/0000/x.png"))
    # a damaged report file makes the report stale
    md = store.fs.unstrip_protocol(f"{store.root_path}/runs/{rk}/report/report.md") if not store.local \
        else str(tmp_path / "runs" / rk / "report" / "report.md")
    store.fs.pipe_file(md, b"# tampered")
    assert current_report(store, rk, "k2") is None
