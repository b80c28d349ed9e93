"""One scene's visual checks, from its artifacts in memory: rendered vs dataset images, the grasp
pictures per branch and the .glb 3D scene (the report's and ``nvsgrasp show``'s).

:class:`SceneArtifacts` is what one scene's report part is made of, read once per scene by
storage.bundles.read_scene_artifacts; everything here is a pure function of it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from nvsgrasp.grasps import GraspSet
from nvsgrasp.report.figures import grasp_panels, grasp_sets_png, render_check_png, shown_views
from nvsgrasp.report.tables import SceneResult, scene_result
from nvsgrasp.views import poses_from_column


@dataclass(frozen=True)
class SceneArtifacts:
    """What the report (and ``nvsgrasp show``) reads of one finished scene.

    Attributes:
        scene: scene id (folder name).
        views: the views table (real and novel, with poses).
        render: the render artifact's arrays (view_ids, rgb, depth, ...).
        K: (3, 3) intrinsics of the render's images.
        metrics: the render metrics table (may be empty).
        evals: branch -> (eval table, summary) of the branches read.
        grasps: branch -> post-processed grasps of the branches read.
        images: view id -> dataset (rgb, depth) of the views the report shows (:func:`shown_views`);
            empty when neither the render artifact nor the dataset has them.
        objects: the scene's objects (nvsgrasp.data.graspnet.Scene.objects: mesh paths and poses),
            None when not read.
        dataset_root: where the dataset's files are (for messages).
        problem: why ``images`` is empty ("" when it is not).
    """

    scene: str
    views: pd.DataFrame
    render: Mapping[str, np.ndarray]
    K: np.ndarray
    metrics: pd.DataFrame
    evals: Mapping[str, tuple[pd.DataFrame, pd.DataFrame]]
    grasps: Mapping[str, GraspSet]
    images: Mapping[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    objects: Sequence[Any] | None = None
    dataset_root: str = ""
    problem: str = ""

    def result(self) -> SceneResult:
        """The scene's counts, objects newly covered, views per kind and metrics for the report's tables."""
        return scene_result(self.scene, self.evals, self.metrics, self.views)

    def dataset_images(self, view_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray] | None:
        """(rgb, depth) stacks of ``view_ids``' dataset images, None unless all of them are there."""
        if not view_ids or any(int(v) not in self.images for v in view_ids):
            return None
        return (np.stack([self.images[int(v)][0] for v in view_ids]),
                np.stack([self.images[int(v)][1] for v in view_ids]))


def shown_view_ids(views: pd.DataFrame) -> list[int]:
    """Every view whose dataset image the report shows: the check views, then the real views."""
    check, real = shown_views(views)
    return [*check, *(v for v in real if v not in check)]


def _render_index(a: SceneArtifacts, view_ids: Sequence[int]) -> list[int]:
    return [int(np.flatnonzero(a.render["view_ids"] == v)[0]) for v in view_ids]


def scene_pictures(a: SceneArtifacts, branches: Sequence[str], glb_branch: str, glb_points: int
                   ) -> tuple[dict[str, bytes], list[str]]:
    """The scene's visual checks, by report-relative name, and notes on what could not be drawn.

    Rendered vs dataset images of a few novel views; per branch the grasps of the three sets (real |
    novel | real + novel) as grippers over the first real view; the .glb of ``glb_branch`` (real+nvs).
    """
    out: dict[str, bytes] = {}
    notes: list[str] = []
    r, views = a.render, a.views
    check, _ = shown_views(views)
    images = a.dataset_images(check)
    if images is not None:
        idx = _render_index(a, check)
        kind = dict(zip(views["view_id"].astype(int), views["kind"].astype(str), strict=True))
        out[f"scenes/{a.scene}/render_vs_dataset.png"] = render_check_png(
            check, r["rgb"][idx], images[0], r["depth"][idx], images[1], seen=r["seen"][idx] if "seen" in r else None,
            kinds=[kind[v] for v in check])
    real = views[views["kind"] == "real"].iloc[0]
    vid = int(real["view_id"])
    first = a.dataset_images([vid])
    image = first[0][0] if first is not None else r["rgb"][_render_index(a, [vid])[0]]
    T = poses_from_column(views.loc[[real.name], "pose"])[0]
    source = "dataset image" if first is not None else "splat render"
    for branch in branches:
        if branch not in a.evals or branch not in a.grasps:
            continue
        table, summary = a.evals[branch]
        out[f"scenes/{a.scene}/grasps_{branch}.png"] = grasp_sets_png(
            image, a.K, T, grasp_panels(a.grasps[branch], table, summary),
            title=f"scene {a.scene}, branch {branch}: grasps over real view {vid} ({source})")
    if first is not None and glb_branch in a.evals and glb_branch in a.grasps:
        try:
            out[f"scenes/{a.scene}/scene_{glb_branch}.glb"] = scene_glb(a, glb_branch, "real+nvs", glb_points)[0]
        except (ValueError, OSError) as exc:  # e.g. the dataset's meshes are gone
            notes.append(f"{a.scene}: no 3-D scene in the report ({exc})")
    if a.problem:
        notes.append(f"{a.scene}: no dataset images for the report's pictures ({a.problem})")
    return out, notes


def scene_glb(a: SceneArtifacts, branch: str, grasp_set: str, max_points: int) -> tuple[bytes, dict[str, Any]]:
    """One scene as a .glb: object meshes at their poses, the real views' fused cloud, and the grippers
    of ``branch`` / ``grasp_set`` coloured by outcome (nvsgrasp.viz); also what it holds, for a summary.

    Raises:
        ValueError: the real views' dataset images or the objects are not in ``a``; a mesh file is unreadable.
    """
    from nvsgrasp.evaluate.scene import scene_meshes
    from nvsgrasp.gripper import grasp_categories
    from nvsgrasp.viz import fuse_views, grasp_scene
    from nvsgrasp.viz import scene_glb as encode

    real = a.views[a.views["kind"] == "real"]
    real_ids = real["view_id"].astype(int).tolist()
    images = a.dataset_images(real_ids)
    if images is None or a.objects is None:
        raise ValueError(f"{a.scene}: the real views' images are neither in its render artifact nor readable "
                         f"from the dataset at {a.dataset_root}")
    points, colors = fuse_views(list(images[1]), list(images[0]), a.K, poses_from_column(real["pose"]),
                                max_points=max_points)
    grasps = a.grasps[branch]
    table, _ = a.evals[branch]
    keep = np.asarray(grasps.extra["set"]).astype(str) == grasp_set
    fc = table["fc"].to_numpy(bool)[keep]
    collision = table["collision"].to_numpy(object)[keep]
    meshes = scene_meshes(a.objects)
    glb = encode(grasp_scene(meshes, grasps.subset(keep), fc, collision, points, colors))
    return glb, {"objects": len(meshes), "points": len(points), "real_views": real_ids,
                 "grasps": int(keep.sum()), "categories": grasp_categories(fc, collision)}
