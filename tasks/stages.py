"""One Prefect task per stage: load, views, splat, render, detect, post (per branch), eval (per branch).

Every task takes the artifact root, the refs of its upstream artifacts (as declared in
:mod:`tasks.graph`) and its own stage config, and returns an :class:`~storage.ArtifactRef`; only
``load`` takes the scene's :class:`SceneInput`, the others read the scene's facts from load's
artifact (:func:`storage.codecs.read_loaded_scene`). The body is
:func:`tasks.common.run_stage` around one nvsgrasp call; no algorithm lives here. Arrays travel
through the artifact store, never through Prefect.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from prefect import task

from nvsgrasp.config import (
    DatasetConfig,
    DetectConfig,
    EvaluateConfig,
    PostprocessConfig,
    SplatConfig,
    ViewsConfig,
    config_to_dict,
)
from storage import ArtifactRef, ArtifactStore, codecs
from tasks.common import (
    RETRY_OPTIONS,
    STAGE_TASK_OPTIONS,
    SceneInput,
    run_stage,
    set_torch_threads,
)

_OPTS = {**STAGE_TASK_OPTIONS, **RETRY_OPTIONS}


def open_scene(si: SceneInput):
    """The dataset scene (lazy images): reads and checks calibration, poses and the object list.

    Only ``load`` opens it; every later stage gets these facts from load's artifact
    (:func:`storage.codecs.read_loaded_scene`) and reads only the images or meshes it needs.
    """
    from nvsgrasp.data.graspnet import load_scene

    return load_scene(si.dataset_root, si.scene_id, si.camera)


# ---------------------------------------------------------------------- load
@task(name="load", task_run_name="load-{scene}", **_OPTS)
def load_task(artifacts: str, scene: str, si: SceneInput, cfg: DatasetConfig) -> ArtifactRef:
    """Open the scene, fingerprint its input files, store its calibration, poses and objects."""
    store = ArtifactStore(artifacts)
    sc = open_scene(si)
    fp = sc.fingerprint

    def compute():
        root = sc.root
        objects = pd.DataFrame({
            "object_id": np.array([o.object_id for o in sc.objects], np.int64),
            "name": [o.name for o in sc.objects],
            "mesh_path": [str(o.mesh_path.relative_to(root)) for o in sc.objects],
            "pose": codecs.poses_to_column(np.stack([o.pose for o in sc.objects])),
        })
        files = codecs.encode_scene(sc.K, sc.poses, sc.width, sc.height, objects)
        return files, {"n_objects": len(sc.objects), "num_views": sc.num_views, "width": sc.width,
                       "height": sc.height}

    # Only the camera decides what is read from a given dataset; the synthetic_* fields decide
    # which dataset exists, and that is already in the fingerprint.
    return run_stage(store, "load", scene, {"camera": cfg.camera}, {}, compute, fingerprint=fp,
                     inputs={"dataset_root": si.dataset_root, "scene_id": si.scene_id})


# ---------------------------------------------------------------------- views
@task(name="views", task_run_name="views-{scene}", **_OPTS)
def views_task(artifacts: str, scene: str, load_ref: ArtifactRef, cfg: ViewsConfig) -> ArtifactRef:
    """Select the M real and N novel viewpoints (nvsgrasp.views.select_views) from load's poses."""
    from nvsgrasp.views import select_views

    store = ArtifactStore(artifacts)

    def compute():
        views = select_views(codecs.read_scene(store, load_ref)[0]["poses"], cfg)
        kinds = views["kind"].value_counts().to_dict()
        return codecs.encode_views(views), {"n_real": int(kinds.get("real", 0)), "n_novel": int(kinds.get("novel", 0))}

    return run_stage(store, "views", scene, config_to_dict(cfg), {"load": load_ref}, compute)


def rasterizer_key(cfg: SplatConfig) -> dict[str, Any]:
    """The rasterizer ``splat.backend`` resolves to on this machine (``auto``: gsplat on CUDA, the compiled
    one on a CPU, nvsgrasp.splat.render.resolve_backend), for the splat's and the render's keys: the
    backends agree to float precision, not bit for bit, so a fit from one is not reused as the other's."""
    from nvsgrasp.splat.render import resolve_backend, resolve_device

    return {"rasterizer": resolve_backend(cfg, resolve_device(cfg))}


# ---------------------------------------------------------------------- splat
@task(name="splat", task_run_name="splat-{scene}", **_OPTS)
def splat_task(
    artifacts: str, scene: str, load_ref: ArtifactRef, views_ref: ArtifactRef, cfg: SplatConfig,
    torch_threads: int = 1,
) -> ArtifactRef:
    """Fit the Gaussian splat to the real views' RGB-D images (nvsgrasp.splat.fit_splat)."""
    store = ArtifactStore(artifacts)

    def compute():
        from nvsgrasp.splat import fit_splat
        from nvsgrasp.splat.scale import ScaledCamera

        set_torch_threads(torch_threads)
        sc = codecs.read_loaded_scene(store, load_ref)
        cam = ScaledCamera.of(cfg.image_scale, sc.K, sc.width, sc.height)
        real = codecs.read_views(store, views_ref).query("kind == 'real'")
        ids = real["view_id"].to_numpy(np.int64)
        rgbs = np.stack([cam.rgb(sc.rgb(int(i))) for i in ids])
        depths = np.stack([cam.depth(sc.depth(int(i))) for i in ids])
        fit = fit_splat(rgbs, depths, codecs.column_to_poses(real["pose"]), cam.K, cfg)
        summary: dict[str, Any] = {"n_gaussians": len(fit.params["means"]), "real_view_ids": ids.tolist(),
                                   "image_size": [cam.width, cam.height]}
        if len(fit.history.get("loss", ())):
            summary["final_loss"] = float(fit.history["loss"][-1])
        return codecs.encode_splat(fit.params, fit.history), summary

    return run_stage(store, "splat", scene, {**cfg.fit_key(), **rasterizer_key(cfg)},
                     {"load": load_ref, "views": views_ref}, compute)


# ---------------------------------------------------------------------- render
@task(name="render", task_run_name="render-{scene}", **_OPTS)
def render_task(
    artifacts: str, scene: str, load_ref: ArtifactRef, views_ref: ArtifactRef, splat_ref: ArtifactRef,
    cfg: SplatConfig, torch_threads: int = 1,
) -> ArtifactRef:
    """Render every selected view from the splat; score renders that have a dataset image."""
    from tasks.lpips_weights import find_backbone, load_lpips

    store = ArtifactStore(artifacts)

    def compute():
        from nvsgrasp.report import shown_views
        from nvsgrasp.splat import render_splat, score_renders
        from nvsgrasp.splat.scale import ScaledCamera

        set_torch_threads(torch_threads)
        sc = codecs.read_loaded_scene(store, load_ref)
        cam = ScaledCamera.of(cfg.image_scale, sc.K, sc.width, sc.height)
        views = codecs.read_views(store, views_ref)
        params, _ = codecs.read_splat(store, splat_ref)
        poses = codecs.column_to_poses(views["pose"])
        out = render_splat(params, poses, cam.K, cam.width, cam.height, cfg)
        # Every dataset image is read here once (at splat.image_scale): scored, and those the report
        # shows stored with the renders.
        with_gt = views.loc[views["has_gt"] | (views["kind"] == "real"), "view_id"].astype(int)
        rgb = {v: cam.rgb(sc.rgb(v)) for v in with_gt}
        depth = {v: cam.depth(sc.depth(v)) for v in with_gt}
        net = load_lpips(cfg.render.lpips_backbone)  # tasks/lpips_weights.py: the files, read once per process
        scores = score_renders(out.rgb, out.depth, poses, cam.K, views, rgb.__getitem__, depth.__getitem__,
                               valid=out.valid, nvs_max_hole_fraction=cfg.render.nvs_max_hole_fraction,
                               lpips=None if net.model is None else net.model.distance, lpips_note=net.note,
                               depth_acc=out.depth_acc)
        check, real = shown_views(views)
        ids = list(dict.fromkeys(check + real))
        shown = (np.array(ids, np.int64), np.stack([rgb[v] for v in ids]), np.stack([depth[v] for v in ids]))
        files = codecs.encode_render(views["view_id"].to_numpy(np.int64), out.rgb, out.depth, out.valid,
                                     scores.metrics, cam.K, alpha=out.alpha, seen=scores.seen, shown=shown)
        return files, {**scores.summary, "n_views": len(views), "image_size": [cam.width, cam.height]}

    # Whether LPIPS can be computed decides the metrics: a backbone put in place later re-scores.
    key = {**cfg.render_key(), **rasterizer_key(cfg),
           "lpips_backbone_found": find_backbone(cfg.render.lpips_backbone) is not None}
    return run_stage(store, "render", scene, key, {"load": load_ref, "views": views_ref, "splat": splat_ref}, compute)


# ---------------------------------------------------------------------- detect
@task(name="detect", task_run_name="detect-{scene}", **_OPTS)
def detect_task(
    artifacts: str, scene: str, views_ref: ArtifactRef, render_ref: ArtifactRef,
    cfg: DetectConfig, torch_threads: int = 1,
) -> ArtifactRef:
    """Detect grasps on every rendered RGB-D view, in the scene frame, with view provenance."""
    store = ArtifactStore(artifacts)

    def compute():
        from nvsgrasp.detect import detect_views

        set_torch_threads(torch_threads)
        views = codecs.read_views(store, views_ref)
        r = codecs.read_render(store, render_ref)
        if not np.array_equal(r["view_ids"], views["view_id"].to_numpy(np.int64)):
            raise ValueError(f"{render_ref.uri}: render view ids do not match the views table {views_ref.uri}")
        # The renders' own intrinsics (splat.image_scale); load's K is the dataset images'.
        grasps = detect_views(r["rgb"], r["depth"], r["K"], codecs.column_to_poses(views["pose"]),
                              views["view_id"].to_numpy(np.int64), views["kind"].to_numpy(object), cfg,
                              valids=r.get("valid"))
        kinds = pd.Series(grasps.view_kind).value_counts().to_dict()
        summary = {"n_grasps": len(grasps), "n_real": int(kinds.get("real", 0)), "n_novel": int(kinds.get("novel", 0))}
        return codecs.encode_grasps(grasps), summary

    return run_stage(store, "detect", scene, cfg.key_config(),  # the shared settings and the active detector's
                     {"views": views_ref, "render": render_ref}, compute)


# ---------------------------------------------------------------------- post-<branch>
@task(name="post", task_run_name="post-{branch}-{scene}", **_OPTS)
def post_task(
    artifacts: str, scene: str, detect_ref: ArtifactRef, branch: str, cfg: PostprocessConfig
) -> ArtifactRef:
    """One post-processing branch on the three sets real / nvs / real+nvs (nvsgrasp.postprocess)."""
    from nvsgrasp.postprocess import BRANCHES, postprocess

    if branch not in BRANCHES:
        raise ValueError(f"branch {branch!r}: not one of {sorted(BRANCHES)}")
    store = ArtifactStore(artifacts)

    def compute():
        out = postprocess(codecs.read_grasps(store, detect_ref), branch, cfg)
        sets = pd.Series(out.extra["set"]).value_counts().to_dict() if "set" in out.extra else {}
        return codecs.encode_grasps(out), {"n_grasps": len(out), **{f"n_{k}": int(v) for k, v in sets.items()}}

    return run_stage(store, f"post-{branch}", scene, cfg.key_config(branch), {"detect": detect_ref}, compute)


# ---------------------------------------------------------------------- eval-<branch>
@task(name="eval", task_run_name="eval-{branch}-{scene}", **_OPTS)
def eval_task(
    artifacts: str, scene: str, load_ref: ArtifactRef, post_ref: ArtifactRef, branch: str, cfg: EvaluateConfig,
) -> ArtifactRef:
    """Force closure (and gripper collision) of every grasp against the true object meshes; coverage."""
    store = ArtifactStore(artifacts)

    def compute():
        from nvsgrasp.evaluate import evaluate_grasps, scene_meshes

        objects = scene_meshes(codecs.read_loaded_scene(store, load_ref).objects)
        result = evaluate_grasps(codecs.read_grasps(store, post_ref), objects, cfg)
        summary = {str(r["set"]): {k: (float(v) if isinstance(v, (float, np.floating)) else int(v))
                                   for k, v in r.items() if k != "set"}
                   for r in result.summary.to_dict("records")}
        return codecs.encode_eval(result.table, result.summary), summary

    return run_stage(store, f"eval-{branch}", scene, config_to_dict(cfg), {"load": load_ref, "post": post_ref},
                     compute)
