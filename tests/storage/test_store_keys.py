"""Artifact keys and path-safety validation (docs/storage.md)."""

import subprocess
import sys

import pytest

from storage import ArtifactStore, InvalidName, artifact_key
from storage.keys import canonical_json, scene_dir_name

BASE = {"stage": "splat", "stage_version": 1, "config": {"iterations": 300, "lr": 1.0},
        "upstream": {"views": "0123456789abcdef"}, "fingerprint": "fedcba9876543210"}


def test_key_is_16_hex_and_deterministic():
    k = artifact_key(**BASE)
    assert len(k) == 16 and all(c in "0123456789abcdef" for c in k)
    assert artifact_key(**BASE) == k
    # dict order does not matter, tuples hash as lists
    assert artifact_key(**{**BASE, "config": {"lr": 1.0, "iterations": 300}}) == k
    assert canonical_json({"a": (1, 2)}) == canonical_json({"a": [1, 2]})


@pytest.mark.parametrize("change", [
    {"stage": "render"}, {"stage_version": 2}, {"config": {"iterations": 301, "lr": 1.0}},
    {"upstream": {"views": "0123456789abcdee"}}, {"fingerprint": "fedcba9876543211"},
])
def test_every_input_changes_the_key(change):
    assert artifact_key(**{**BASE, **change}) != artifact_key(**BASE)


def test_key_rejects_unhashable_config():
    with pytest.raises(TypeError, match="plain data"):
        artifact_key(**{**BASE, "config": {"x": object()}})
    with pytest.raises(ValueError, match="non-finite"):
        artifact_key(**{**BASE, "config": {"x": float("nan")}})
    with pytest.raises(InvalidName, match="upstream"):
        artifact_key(**{**BASE, "upstream": {"views": "../../etc"}})


@pytest.mark.parametrize("scene", ["..", ".", "../x", "a/b", "", ".hidden", "a\\b", "x" * 65, "a b"])
def test_scene_ids_that_escape_are_rejected(tmp_path, scene):
    store = ArtifactStore(tmp_path)
    with pytest.raises(InvalidName, match="scene id"):
        store.artifact_dir("views", scene, "0123456789abcdef")


@pytest.mark.parametrize("key", ["..", "0123456789ABCDEF", "0123", "0123456789abcdef/..", "/etc/passwd"])
def test_bad_keys_are_rejected(tmp_path, key):
    with pytest.raises(InvalidName, match="expected 16 lowercase hex"):
        ArtifactStore(tmp_path).artifact_dir("views", "0000", key)


@pytest.mark.parametrize("stage", ["../views", "Views", "post_nms", "", "a/b"])
def test_bad_stages_are_rejected(tmp_path, stage):
    with pytest.raises(InvalidName, match="stage"):
        ArtifactStore(tmp_path).artifact_dir(stage, "0000", "0123456789abcdef")


def test_payload_names_cannot_escape(tmp_path):
    store = ArtifactStore(tmp_path)
    with pytest.raises(InvalidName, match="file name"):
        store.save("views", "0000", "0123456789abcdef", {"../evil.parquet": b"x"})
    assert not (tmp_path / "evil.parquet").exists()


def test_scene_dir_name():
    assert scene_dir_name(42) == "0042"
    assert scene_dir_name("scene_a") == "scene_a"
    with pytest.raises(InvalidName):
        scene_dir_name(-1)


def test_storage_imports_neither_prefect_nor_torch():
    code = "import sys, storage, storage.codecs, storage.runs; " \
           "bad = [m for m in ('prefect', 'torch', 'tasks', 'flows') if m in sys.modules]; print(bad)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
