"""The pipeline's shape, declared once: every stage, its version, task, upstream stages and config.

Per scene the stages form a small graph (docs/architecture.md shows it):

    load → real → splat → views → render → detect → post-<branch> → eval-<branch>   (one pair per branch)

``real`` picks the M real views, the splat is fitted from them alone, and ``views`` adds the N
novel viewpoints after the fit (the ``coverage`` strategy chooses them from the splat's rendered
depth): so one fit serves every N and strategy with the same real views (the sweep flow relies on it).

A :class:`Stage` names the stages it reads (``upstream``), the section of
:class:`~nvsgrasp.config.PipelineConfig` it is configured by, whether it runs once per
post-processing branch, and its version (bump it when its algorithm or payload changes: old
artifacts then stop matching). The graph is data only: each stage's Prefect task is
``tasks.stages.TASKS[name]``, called with ``artifacts``, ``scene``, ``cfg`` (its config section),
``<upstream>_ref`` per upstream stage, ``si`` if ``reads_dataset``, ``branch`` if ``per_branch``
and ``torch_threads`` if ``torch`` (:func:`task_parameters`). The flow's scheduler, the artifact keys (tasks.common.run_stage),
run.json, the command line, the benchmarks and the tests read this module; none repeats it.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Stage:
    """One stage of the per-scene graph.

    Attributes:
        name: stage name; a per-branch stage's artifacts are named ``<name>-<branch>``.
        version: part of every artifact key of the stage.
        upstream: the stages whose artifacts it reads (a per-branch upstream of a per-branch stage is
            the same branch's).
        config: the PipelineConfig section it is configured by.
        per_branch: one node per post-processing branch.
        reads_dataset: it opens the dataset's scene description (gets ``si``): only ``load``; the
            others take the scene's facts from load's artifact (and read images or meshes by the
            paths recorded there).
        torch: it runs torch code (gets ``run.torch_threads``).
        extra_config: further PipelineConfig sections it reads, passed as ``<section>_cfg``.
    """

    name: str
    version: int
    upstream: tuple[str, ...]
    config: str
    per_branch: bool = False
    reads_dataset: bool = False
    torch: bool = False
    extra_config: tuple[str, ...] = ()


STAGES: tuple[Stage, ...] = (
    Stage("load", 1, (), "dataset", reads_dataset=True),
    Stage("real", 1, ("load",), "views"),
    Stage("splat", 3, ("load", "real"), "splat", torch=True),
    Stage("views", 3, ("load", "real", "splat"), "views", torch=True, extra_config=("splat",)),
    Stage("render", 7, ("load", "views", "splat"), "splat", torch=True),
    Stage("detect", 4, ("load", "views", "render"), "detect", torch=True),
    Stage("post", 3, ("detect",), "postprocess", per_branch=True),
    Stage("eval", 4, ("load", "post"), "evaluate", per_branch=True),
)
BY_NAME: dict[str, Stage] = {s.name: s for s in STAGES}


@dataclass(frozen=True)
class Node:
    """One artifact a scene gets: a stage, and the branch for per-branch stages."""

    stage: Stage
    branch: str | None = None

    @property
    def name(self) -> str:
        """The artifact's stage name in the store and in run.json: ``splat``, ``post-nms``."""
        return self.stage.name if self.branch is None else f"{self.stage.name}-{self.branch}"

    def upstream(self) -> list[str]:
        """Artifact names this node reads."""
        return [Node(BY_NAME[u], self.branch if BY_NAME[u].per_branch else None).name for u in self.stage.upstream]


def nodes(branches: Sequence[str]) -> list[Node]:
    """Every artifact of a scene in a valid order (stage order, then branch order)."""
    return [Node(s, b) for s in STAGES for b in (branches if s.per_branch else [None])]


def artifact_names(branches: Sequence[str]) -> list[str]:
    """``load, real, splat, views, render, detect, post-raw, ..., eval-cluster`` for these branches."""
    return [n.name for n in nodes(branches)]


def name_patterns() -> list[str]:
    """The artifact names for help texts: ``load, ..., detect, post-<branch>, eval-<branch>``."""
    return [f"{s.name}-<branch>" if s.per_branch else s.name for s in STAGES]


def version_of(artifact: str) -> int:
    """The stage version of an artifact name (``post-nms`` -> the ``post`` stage's)."""
    return BY_NAME[artifact.split("-", 1)[0]].version


def ready(done: set[str], submitted: set[str], branches: Sequence[str]) -> Iterator[Node]:
    """Nodes whose upstream artifacts are all done and that were not submitted yet."""
    for n in nodes(branches):
        if n.name not in submitted and all(u in done for u in n.upstream()):
            yield n


def task_parameters(node: Node, refs: dict[str, Any], cfg: Any, si: Any, torch_threads: int) -> dict[str, Any]:
    """The keyword arguments of ``node``'s task (besides ``artifacts`` and ``scene``)."""
    params: dict[str, Any] = {"cfg": getattr(cfg, node.stage.config)}
    for up_stage, up_name in zip(node.stage.upstream, node.upstream()):
        params[f"{up_stage}_ref"] = refs[up_name]
    for section in node.stage.extra_config:
        params[f"{section}_cfg"] = getattr(cfg, section)
    if node.stage.reads_dataset:
        params["si"] = si
    if node.branch is not None:
        params["branch"] = node.branch
    if node.stage.torch:
        params["torch_threads"] = torch_threads
    return params
