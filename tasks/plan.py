"""What a set of work items needs before it starts: every artifact's key, and which are cached.

An item is one scene under one pipeline config (a sweep's grid point, flows.sweep). Every artifact
key chains from load's fingerprint through the stages' key configs (tasks.keys.stage_key) and
the upstream keys (tasks.common.run_stage), so the keys of a whole grid are known before anything
runs, except that they assume the dataset's files are what load fingerprints now. The per-view
detections (tasks.stages.DETECT_VIEW) are not in the plan: the coverage strategy's views are known
only after the fit; the flow counts them after the run.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime

from nvsgrasp.config import PipelineConfig
from storage import ArtifactError, ArtifactStore, artifact_key
from storage.schema import parse_timestamp
from tasks import graph
from tasks.common import SceneInput

#: The plan's rows: artifact kinds a user counts, and the stages that make each.
PLAN_KINDS: dict[str, tuple[str, ...]] = {
    "fits": ("splat",), "view selections": ("views",), "renders": ("render",), "detections": ("detect",),
    "post-processings": ("post",), "evaluations": ("eval",),
}


@dataclass(frozen=True)
class Planned:
    """One artifact an item needs: its scene, artifact name (``eval-nms``) and key."""

    scene: str
    name: str
    key: str

    @property
    def stage(self) -> str:
        return self.name.split("-", 1)[0]


def item_keys(scene: str, si: SceneInput, cfg: PipelineConfig, branches: Sequence[str],
              fingerprint: str) -> dict[str, str]:
    """Artifact name -> key of every node of one item (``fingerprint``: load's, of the scene's input files)."""
    from tasks.keys import stage_key

    keys: dict[str, str] = {}
    for node in graph.nodes(branches):
        up = {u_stage: keys[u_name] for u_stage, u_name in zip(node.stage.upstream, node.upstream())}
        keys[node.name] = artifact_key(node.name, node.stage.version, stage_key(node.stage.name, cfg, node.branch), up,
                                       fingerprint if node.stage.reads_dataset else None)
    return keys


def fingerprint_of(si: SceneInput, follow_outside_links: bool = False) -> str:
    """load's fingerprint of the scene's input files (tasks.stages.open_scene)."""
    from tasks.stages import open_scene

    return open_scene(si, follow_outside_links).fingerprint


def plan_counts(store: ArtifactStore, planned: Iterable[Planned]) -> dict[str, dict[str, int]]:
    """Per kind of :data:`PLAN_KINDS`: ``{"needed": distinct artifacts, "cached": of them valid in the store}``."""
    distinct = set(planned)
    out: dict[str, dict[str, int]] = {}
    for kind, stages in PLAN_KINDS.items():
        mine = [p for p in distinct if p.stage in stages]
        cached = sum(store.check(p.name, p.scene, p.key, verify_hash=False).state == "valid" for p in mine)
        out[kind] = {"needed": len(mine), "cached": cached}
    return out


def plan_text(counts: dict[str, dict[str, int]]) -> str:
    """One line per kind: ``fits: 4 needed, 4 cached, 0 to compute``."""
    return "\n".join(f"  {kind}: {c['needed']} needed, {c['cached']} cached, {c['needed'] - c['cached']} to compute"
                     for kind, c in counts.items())


def computed_since(store: ArtifactStore, planned: Iterable[Planned], since: datetime) -> dict[str, int]:
    """Per kind of :data:`PLAN_KINDS`: how many of the planned artifacts were written at or after ``since``
    (their manifest's ``created``, in milliseconds)."""
    out = {kind: 0 for kind in PLAN_KINDS}
    for p in set(planned):
        kind = next((k for k, stages in PLAN_KINDS.items() if p.stage in stages), None)
        if kind is None or store.check(p.name, p.scene, p.key, verify_hash=False).state != "valid":
            continue
        try:
            created = parse_timestamp(store.manifest(store.ref(p.name, p.scene, p.key))["created"])
        except ArtifactError:
            continue
        out[kind] += created >= since
    return out
