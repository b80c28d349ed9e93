"""Helpers shared by the flow tests (imported by name; tests/flows is on sys.path)."""

import json
from pathlib import Path


def manifests(root: Path) -> dict[tuple[str, str, str], str]:
    """(scene, stage, key) -> created, for every artifact manifest under ``root``."""
    out = {}
    for m in Path(root).glob("scenes/*/*/*/manifest.json"):
        doc = json.loads(m.read_text())
        if m.parent.name == doc["key"]:  # not a writer's .tmp-<key>-... folder (a run killed before its rename)
            out[(doc["scene"], doc["stage"], doc["key"])] = doc["created"]
    return out
