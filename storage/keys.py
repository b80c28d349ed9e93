"""Artifact keys and the validation of every name that becomes part of a path (docs/storage.md).

A key is the first 16 hex digits of a sha256 over a canonical JSON document holding the stage
name, the stage version, the stage's own configuration (plain data), the upstream artifact keys
and the scene's input fingerprint. Everything that decides a stage's output is in that document,
so equal keys mean "the same computation"; nothing else (time, run, host) goes in.

Scene ids, stage names, keys and run keys are checked against strict patterns before they are
joined into a path, so a hostile or mistyped value (``../../etc``, ``a/b``, ``""``) is rejected
with a message naming the parameter instead of escaping the artifact root.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping
from typing import Any

#: Length of keys and run keys in hex digits (64 bits: collisions are not a practical concern).
KEY_LENGTH = 16

_KEY_RE = re.compile(rf"^[0-9a-f]{{{KEY_LENGTH}}}$")
# Scene ids are folder names: letters, digits, '_', '-', '.', not starting with '.', at most 64 chars.
_SCENE_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
# Stage names: lowercase words joined by '-' (load, views, post-nms, eval-cluster, ...).
_STAGE_RE = re.compile(r"^[a-z][a-z0-9]*(-[a-z0-9]+)*$")
# Payload file names: one path component with an extension, no leading dot.
_FILE_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")


class InvalidName(ValueError):
    """A scene id, stage, key or file name that may not become part of an artifact path."""


def _canonical(value: Any) -> Any:
    """Plain JSON data with a stable form: dict keys sorted by json.dumps, tuples as lists, floats checked."""
    if isinstance(value, Mapping):
        return {str(k): _canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot hash a non-finite float ({value}) into an artifact key")
        return value
    if value is None or isinstance(value, (str, int, bool)):
        return value
    raise TypeError(f"cannot hash a {type(value).__name__} into an artifact key; pass plain data (config_to_dict)")


def canonical_json(value: Any) -> str:
    """The exact text hashed for keys: sorted keys, no whitespace, tuples as lists."""
    return json.dumps(_canonical(value), sort_keys=True, separators=(",", ":"), ensure_ascii=True)


def artifact_key(
    stage: str,
    stage_version: int | str,
    config: Mapping[str, Any],
    upstream: Mapping[str, str],
    fingerprint: str | None = None,
) -> str:
    """Key of one stage's artifact for one scene.

    Args:
        stage: stage name (``splat``, ``post-nms``, ...).
        stage_version: bumped by hand when the stage's algorithm or payload changes.
        config: the stage's own configuration as plain data (``config_to_dict(cfg.splat)``).
        upstream: upstream stage name -> key of the artifact this one was computed from.
        fingerprint: the scene's input fingerprint (``Scene.fingerprint``): given to the stage that reads
            the dataset's scene description (``load``); the others chain to it through ``upstream``.

    Returns:
        16 lowercase hex digits.
    """
    validate_stage(stage)
    for name, key in upstream.items():
        validate_stage(name)
        validate_key(key, f"upstream[{name!r}]")
    doc = {
        "stage": stage,
        "stage_version": stage_version,
        "config": config,
        "upstream": dict(upstream),
    }
    if fingerprint is not None:
        doc["fingerprint"] = fingerprint
    return hashlib.sha256(canonical_json(doc).encode()).hexdigest()[:KEY_LENGTH]


def hash_key(value: Any) -> str:
    """16 hex digits of sha256 over ``canonical_json(value)`` (run keys, dataset parameter hashes)."""
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()[:KEY_LENGTH]


def validate_key(key: str, what: str = "key") -> str:
    """Return ``key`` if it is 16 lowercase hex digits; else raise InvalidName naming ``what``."""
    if not isinstance(key, str) or not _KEY_RE.match(key):
        raise InvalidName(f"{what} {key!r}: expected {KEY_LENGTH} lowercase hex digits")
    return key


def validate_scene_id(scene: str) -> str:
    """Return ``scene`` if it is a safe folder name (letters, digits, ``_.-``, no leading dot, ≤ 64)."""
    if not isinstance(scene, str) or not _SCENE_RE.match(scene):
        raise InvalidName(
            f"scene id {scene!r}: expected 1-64 characters of letters, digits, '_', '-', '.', not starting with '.'"
        )
    return scene


def validate_stage(stage: str) -> str:
    """Return ``stage`` if it is lowercase words joined by '-' (``post-nms``)."""
    if not isinstance(stage, str) or not _STAGE_RE.match(stage) or len(stage) > 32:
        raise InvalidName(f"stage {stage!r}: expected lowercase words joined by '-', e.g. 'post-nms'")
    return stage


def validate_file_name(name: str) -> str:
    """Return ``name`` if it is a single safe path component (payload and report file names)."""
    if not isinstance(name, str) or not _FILE_RE.match(name):
        raise InvalidName(f"file name {name!r}: expected one path component of letters, digits, '_', '-', '.'")
    return name


def scene_dir_name(scene_id: int | str) -> str:
    """The artifact folder name of a dataset scene: integers as 4 digits (``42`` -> ``0042``)."""
    if isinstance(scene_id, bool):
        raise InvalidName(f"scene id {scene_id!r}: expected an integer or a string")
    if isinstance(scene_id, int):
        if scene_id < 0:
            raise InvalidName(f"scene id {scene_id}: must be >= 0")
        return f"{scene_id:04d}"
    return validate_scene_id(scene_id)
