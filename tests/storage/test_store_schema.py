"""Manifests, run.json and report manifests are checked against their schemas (storage.schema) on read.

A manifest that does not validate makes its artifact corrupt (recomputed, with a warning naming the
manifest); a run.json that does not validate is an error naming the file, never a KeyError later.
"""

import json
import logging
import re

import pytest

import storage
from storage import ArtifactError, ArtifactStore, CorruptArtifactWarning
from storage.runs import current_report, list_runs, read_run, write_report_files, write_run
from storage.store import MANIFEST

KEY, KEY2 = "0123456789abcdef", "fedcba9876543210"
RUN = "1111111111111111"
SHA = "0" * 64


def _save(store, key=KEY):
    return store.save("views", "0000", key, {"views.parquet": b"hello" * 20}, {"duration_s": 0.5, "summary": {"n": 3}})


def _edit_manifest(path, change):
    doc = json.loads(path.read_text())
    doc.update(change)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("change, words", [
    ({"files": {"views.parquet": 100}}, "files"),
    ({"files": {"../../x": {"size": 1, "sha256": SHA}}}, "../../x"),
    ({"files": {}}, "files"),
    ({"files": {"views.parquet": {"size": "100", "sha256": SHA}}}, "size"),
    ({"files": {"views.parquet": {"size": 100}}}, "sha256"),
    ({"format": 99}, "format"),
    ({"created": "yesterday"}, "created"),
    ({"key": 7}, "key"),
    ({"duration_s": "slow"}, "duration_s"),
    ({"inputs": {"upstream": {"views": "nokey"}, "fingerprint": "f"}}, "nokey"),
])
def test_schema_invalid_manifest_is_corrupt_and_named(tmp_path, change, words):
    store = ArtifactStore(tmp_path)
    _save(store)
    _save(store, KEY2)
    mpath = tmp_path / "scenes" / "0000" / "views" / KEY / MANIFEST
    _edit_manifest(mpath, change)
    status = store.check("views", "0000", KEY)
    assert status.state == "corrupt", status
    assert str(mpath) in status.problem and words in status.problem
    with pytest.warns(CorruptArtifactWarning, match=re.escape(str(mpath))):
        storage.artifact_path(store, "views", "0000", KEY)
    with pytest.raises(ArtifactError, match=re.escape(str(mpath))):
        store.manifest(store.ref("views", "0000", KEY))
    with pytest.raises(ArtifactError, match=re.escape(str(mpath))):
        store.read_bytes(store.ref("views", "0000", KEY), "views.parquet")
    # the listing marks it corrupt and goes on with the others
    rows = {r["key"]: r for r in storage.list_artifacts(tmp_path)}
    assert rows[KEY]["status"] == "corrupt" and str(mpath) in rows[KEY]["problem"]
    assert rows[KEY2]["status"] == "valid"
    assert storage.show_artifact(tmp_path, "views", "0000", KEY)["status"] == "corrupt"
    # a new save replaces it
    _save(store)
    assert store.check("views", "0000", KEY).state == "valid"


def test_save_refuses_a_manifest_that_would_not_read_back(tmp_path):
    store = ArtifactStore(tmp_path)
    with pytest.raises(ValueError, match="duration_s"):
        store.save("views", "0000", KEY, {"views.parquet": b"x"}, {"duration_s": "slow"})
    assert store.check("views", "0000", KEY).state == "missing"
    store.save("views", "0000", KEY, {"views.parquet": b"x"}, {"note": "extra fields are kept"})
    assert store.manifest(store.ref("views", "0000", KEY))["note"] == "extra fields are kept"


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def test_run_stage_recomputes_over_a_malformed_manifest(tmp_path):
    from tasks.common import run_stage

    store = ArtifactStore(tmp_path)
    calls = []

    def compute():
        calls.append(1)
        return {"views.parquet": b"abc" * 10}, {"n": 1}

    ref = run_stage(store, "views", "0000", {"a": 1}, {}, compute, fingerprint="f" * 16)
    mpath = tmp_path / "scenes" / "0000" / "views" / ref.key / MANIFEST
    records = _Records()
    logging.getLogger("tasks").addHandler(records)  # run_stage's logger outside a flow
    try:
        for change in ({"files": {"views.parquet": 30}}, {"files": {"../../x": {"size": 1, "sha256": SHA}}}):
            _edit_manifest(mpath, change)
            again = run_stage(store, "views", "0000", {"a": 1}, {}, compute, fingerprint="f" * 16)
            assert again == ref and store.check("views", "0000", ref.key).state == "valid"
            assert len(records.lines) == 1 and str(mpath) in records.lines[0]
            records.lines.clear()
    finally:
        logging.getLogger("tasks").removeHandler(records)
    assert len(calls) == 3


def _run_doc(run_key=RUN, **change):
    doc = {"run_key": run_key, "created": "2026-01-01T00:00:00+00:00", "dataset": "d", "profile": "smoke",
           "config": {}, "report": None,
           "scenes": {"0000": {"status": "completed", "error": None,
                               "artifacts": {"views": {"key": KEY, "path": "/x"}}}}}
    doc.update(change)
    return doc


@pytest.mark.parametrize("text, words", [
    ("{}", "expected fields"),
    ("garbage{{{", "not valid JSON"),
    ("[1, 2]", "not a run.json"),
    (json.dumps(_run_doc(config=[])), "config"),
    (json.dumps(_run_doc(created="soon")), "created"),
    (json.dumps(_run_doc(run_key="2222222222222222")), "2222222222222222"),
    (json.dumps(_run_doc(scenes={"0000": {"status": "completed", "error": None, "artifacts": {"views": 3}}})),
     "views"),
    (json.dumps(_run_doc(scenes={"../x": {"status": "completed", "error": None, "artifacts": {}}})), "../x"),
])
def test_read_run_validates_and_names_the_file(tmp_path, text, words):
    store = ArtifactStore(tmp_path)
    path = tmp_path / "runs" / RUN / "run.json"
    path.parent.mkdir(parents=True)
    path.write_text(text)
    with pytest.raises(ArtifactError) as exc:
        read_run(store, RUN)
    assert str(exc.value).startswith(f"{path}: ") and words in str(exc.value)
    # listing the runs does not skip it silently
    with pytest.raises(ArtifactError, match=re.escape(str(path))):
        list_runs(store)


def test_run_folder_without_run_json_is_unreadable(tmp_path):
    store = ArtifactStore(tmp_path)
    (tmp_path / "runs" / RUN / "report").mkdir(parents=True)
    with pytest.raises(ArtifactError, match=re.escape(str(tmp_path / "runs" / RUN / "run.json")) + ": missing"):
        list_runs(store)


def test_valid_run_round_trips(tmp_path):
    store = ArtifactStore(tmp_path)
    write_run(store, _run_doc())
    assert read_run(store, RUN) == _run_doc()
    assert list_runs(store) == [_run_doc()]
    (tmp_path / "runs" / "notes").mkdir()  # not a run folder name: not a run, not an error
    assert list_runs(store) == [_run_doc()]


@pytest.mark.parametrize("files", [{"report.md": 3}, {"../../etc/passwd": {"size": 1, "sha256": SHA}}, []])
def test_malformed_report_manifest_means_not_current(tmp_path, files):
    store = ArtifactStore(tmp_path)
    write_report_files(store, RUN, {"report.md": b"# a"}, report_key="k")
    assert current_report(store, RUN, "k") == {"report.md": b"# a"}
    (tmp_path / "runs" / RUN / "report" / "manifest.json").write_text(json.dumps({"report_key": "k", "files": files}))
    assert current_report(store, RUN, "k") is None
