"""Atomic writes and detection of partial or corrupt artifacts (docs/storage.md)."""

import json
import os
import warnings

import pytest

from storage import ArtifactError, ArtifactStore, CorruptArtifactWarning, artifact_path
from storage.store import MANIFEST

KEY = "0123456789abcdef"


def _save(store, payload=b"hello world" * 100, name="views.parquet"):
    return store.save("views", "0000", KEY, {name: payload, "extra.npz": b"\x00" * 10},
                      {"duration_s": 0.5, "summary": {"n": 3}})


def test_save_layout_and_manifest(tmp_path):
    store = ArtifactStore(tmp_path)
    ref = _save(store)
    adir = tmp_path / "scenes" / "0000" / "views" / KEY
    assert ref.uri == str(adir)
    assert sorted(os.listdir(adir)) == ["extra.npz", MANIFEST, "views.parquet"]
    doc = json.loads((adir / MANIFEST).read_text())
    assert doc["stage"] == "views" and doc["scene"] == "0000" and doc["key"] == KEY
    assert doc["files"]["views.parquet"]["size"] == 1100 and len(doc["files"]["views.parquet"]["sha256"]) == 64
    assert doc["summary"] == {"n": 3} and doc["duration_s"] == 0.5 and "created" in doc
    assert store.read_bytes(ref, "views.parquet") == b"hello world" * 100
    # nothing temporary is left in the stage folder
    assert os.listdir(adir.parent) == [KEY]


def test_missing_is_not_corrupt(tmp_path):
    store = ArtifactStore(tmp_path)
    assert store.check("views", "0000", KEY).state == "missing"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no CorruptArtifactWarning: a missing artifact is only missing
        with pytest.raises(ArtifactError, match="no such artifact"):
            artifact_path(store, "views", "0000", KEY)


def _corrupt_truncate(adir):
    p = adir / "views.parquet"
    p.write_bytes(p.read_bytes()[:-7])


def _corrupt_flip(adir):
    p = adir / "views.parquet"
    b = bytearray(p.read_bytes())
    b[3] ^= 0xFF
    p.write_bytes(bytes(b))


def _corrupt_no_manifest(adir):
    (adir / MANIFEST).unlink()


def _corrupt_bad_manifest(adir):
    (adir / MANIFEST).write_text('{"stage": "views", ')


def _corrupt_missing_payload(adir):
    (adir / "extra.npz").unlink()


@pytest.mark.parametrize("damage,words", [
    (_corrupt_truncate, "truncated"), (_corrupt_flip, "sha256"), (_corrupt_no_manifest, "partial write"),
    (_corrupt_bad_manifest, "not valid JSON"), (_corrupt_missing_payload, "payload file missing"),
])
def test_damage_is_detected_warned_and_repaired(tmp_path, damage, words):
    store = ArtifactStore(tmp_path)
    _save(store)
    adir = tmp_path / "scenes" / "0000" / "views" / KEY
    damage(adir)
    status = store.check("views", "0000", KEY)
    assert status.state == "corrupt" and words in status.problem
    with pytest.warns(CorruptArtifactWarning, match=words):
        assert artifact_path(store, "views", "0000", KEY) == str(adir)
    # a new save replaces the damaged artifact
    ref = _save(store)
    assert store.check("views", "0000", KEY).state == "valid"
    assert store.read_bytes(ref, "views.parquet") == b"hello world" * 100
    assert os.listdir(adir.parent) == [KEY]


def test_read_bytes_never_returns_corrupt_data(tmp_path):
    store = ArtifactStore(tmp_path)
    ref = _save(store)
    _corrupt_flip(tmp_path / "scenes" / "0000" / "views" / KEY)
    with pytest.raises(ArtifactError, match=r"views\.parquet: sha256 does not match"):
        store.read_bytes(ref, "views.parquet")
    with pytest.raises(ArtifactError, match="not a payload"):
        store.read_bytes(ref, "other.parquet")


def test_crash_before_rename_leaves_no_artifact(tmp_path, monkeypatch):
    """A writer that dies after writing payloads but before the rename leaves only a temp folder."""
    store = ArtifactStore(tmp_path)

    def die(src, dst):
        raise KeyboardInterrupt("simulated crash")

    monkeypatch.setattr(os, "rename", die)
    with pytest.raises(KeyboardInterrupt):
        _save(store)
    monkeypatch.undo()
    assert store.check("views", "0000", KEY).state == "missing"


def test_manifest_mismatch_is_corrupt(tmp_path):
    """A manifest copied from another artifact does not make this one valid."""
    store = ArtifactStore(tmp_path)
    _save(store)
    adir = tmp_path / "scenes" / "0000" / "views" / KEY
    doc = json.loads((adir / MANIFEST).read_text())
    doc["key"] = "fedcba9876543210"
    (adir / MANIFEST).write_text(json.dumps(doc))
    assert "describes" in store.check("views", "0000", KEY).problem
