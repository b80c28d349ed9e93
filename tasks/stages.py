"""One Prefect task per stage: load, real, splat, views, render, detect, post (per branch), eval (per branch).

Every task takes the artifact root, the refs of its upstream artifacts (as declared in
:mod:`tasks.graph`) and its own stage config, and returns an :class:`~storage.ArtifactRef`; only
``load`` takes the scene's :class:`SceneInput`, the others read the scene's facts from load's
artifact (:func:`storage.codecs.read_loaded_scene`). The body is
:func:`tasks.common.run_stage` around one nvsgrasp call; no algorithm lives here. Arrays travel
through the artifact store, never through Prefect.
"""

from __future__ import annotations

import functools
import logging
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
    logger,
    run_stage,
    set_torch_threads,
)
from tasks.graph import STAGES
from tasks.keys import (
    detect_key,
    load_key,
    network_pass_key,
    post_key,
    real_key,
    render_key,
    splat_key,
    view_detect_key,
    views_key,
)

_OPTS = {**STAGE_TASK_OPTIONS, **RETRY_OPTIONS}


def open_scene(si: SceneInput, follow_outside_links: bool = False):
    """The dataset scene (lazy images): reads and checks calibration, poses and the object list.

    Only ``load`` opens it; every later stage gets these facts from load's artifact
    (:func:`storage.codecs.read_loaded_scene`) and reads only the images or meshes it needs.
    """
    from nvsgrasp.data.graspnet import load_scene

    return load_scene(si.dataset_root, si.scene_id, si.camera, follow_outside_links)


# ---------------------------------------------------------------------- load
@task(name="load", task_run_name="load-{scene}", **_OPTS)
def load_task(artifacts: str, scene: str, si: SceneInput, cfg: DatasetConfig) -> ArtifactRef:
    """Open the scene, fingerprint its input files, store its calibration, poses and objects."""
    store = ArtifactStore(artifacts)
    sc = open_scene(si, cfg.follow_outside_links)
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

    return run_stage(store, "load", scene, load_key(cfg), {}, compute, fingerprint=fp,
                     inputs={"dataset_root": si.dataset_root, "scene_id": si.scene_id})


# ---------------------------------------------------------------------- real
@task(name="real", task_run_name="real-{scene}", **_OPTS)
def real_task(artifacts: str, scene: str, load_ref: ArtifactRef, cfg: ViewsConfig) -> ArtifactRef:
    """The M real views (nvsgrasp.views.real_views) from load's poses: what the splat is fitted from."""
    from nvsgrasp.views import real_views

    store = ArtifactStore(artifacts)

    def compute():
        views = real_views(codecs.read_scene(store, load_ref)[0]["poses"], cfg)
        return codecs.encode_views(views), {"n_real": len(views), "view_ids": views["view_id"].tolist()}

    return run_stage(store, "real", scene, real_key(cfg), {"load": load_ref}, compute)


# ---------------------------------------------------------------------- splat
@task(name="splat", task_run_name="splat-{scene}", **_OPTS)
def splat_task(
    artifacts: str, scene: str, load_ref: ArtifactRef, real_ref: ArtifactRef, cfg: SplatConfig,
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
        real = codecs.read_views(store, real_ref)
        ids = real["view_id"].to_numpy(np.int64)
        rgbs = np.stack([cam.rgb(sc.rgb(int(i))) for i in ids])
        depths = np.stack([cam.depth(sc.depth(int(i))) for i in ids])
        fit = fit_splat(rgbs, depths, codecs.column_to_poses(real["pose"]), cam.K, cfg)
        summary: dict[str, Any] = {"n_gaussians": len(fit.params["means"]), "real_view_ids": ids.tolist(),
                                   "image_size": [cam.width, cam.height]}
        if len(fit.history.get("loss", ())):
            summary["final_loss"] = float(fit.history["loss"][-1])
        return codecs.encode_splat(fit.params, fit.history), summary

    return run_stage(store, "splat", scene, splat_key(cfg), {"load": load_ref, "real": real_ref}, compute)


# ---------------------------------------------------------------------- views
class _SplatDepth:
    """The splat's own depth at given poses (nvsgrasp.coverage.DepthRenderer), for the coverage strategy:
    rendered at splat.image_scale × views.coverage_image_scale of the dataset image size."""

    def __init__(self, params: dict[str, np.ndarray], K: np.ndarray, width: int, height: int,
                 cfg: SplatConfig, scale: float) -> None:
        from nvsgrasp.splat.scale import scaled_camera

        self.params, self.cfg = params, cfg
        k = max(1, round(1.0 / scale))
        self.K, self.width, self.height = scaled_camera(K, width, height, k)

    def __call__(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from nvsgrasp.splat import render_splat

        out = render_splat(self.params, poses, self.K, self.width, self.height, self.cfg)
        return out.depth, out.valid


@task(name="views", task_run_name="views-{scene}", **_OPTS)
def views_task(
    artifacts: str, scene: str, load_ref: ArtifactRef, real_ref: ArtifactRef, splat_ref: ArtifactRef,
    cfg: ViewsConfig, splat_cfg: SplatConfig, torch_threads: int = 1,
) -> ArtifactRef:
    """The real views and the N novel viewpoints (nvsgrasp.views.select_views); the ``coverage``
    strategy chooses them from the splat's rendered depth, the others from the poses alone."""
    from nvsgrasp.views import coverage_views, real_views, select_views

    store = ArtifactStore(artifacts)

    def compute():
        from nvsgrasp.splat.scale import ScaledCamera

        poses = codecs.read_scene(store, load_ref)[0]["poses"]
        extra: dict[str, Any] = {}
        if cfg.novel_strategy == "coverage" and cfg.num_novel > 0:
            set_torch_threads(torch_threads)
            sc = codecs.read_loaded_scene(store, load_ref)
            cam = ScaledCamera.of(splat_cfg.image_scale, sc.K, sc.width, sc.height)
            renderer = _SplatDepth(codecs.read_splat(store, splat_ref)[0], cam.K, cam.width, cam.height,
                                   splat_cfg, cfg.coverage_image_scale)
            novel, choice = coverage_views(poses, cfg, renderer)
            views = pd.concat([real_views(poses, cfg), novel], ignore_index=True)
            extra = {"coverage_seen_real_voxels": int(choice.seen_real),
                     "coverage_gains_voxels": choice.gains.astype(int).tolist(),
                     "coverage_candidates": len(choice.candidate_voxels)}
        else:
            views = select_views(poses, cfg)
        real = codecs.read_views(store, real_ref)
        if not np.array_equal(views.loc[views["kind"] == "real", "view_id"].to_numpy(np.int64),
                              real["view_id"].to_numpy(np.int64)):
            raise ValueError(f"{real_ref.uri}: the real views differ from the views config's")
        kinds = views["kind"].value_counts().to_dict()
        summary = {"n_real": int(kinds.get("real", 0)), "n_novel": int(kinds.get("novel", 0)),
                   "novel_view_ids": views.loc[views["kind"] == "novel", "view_id"].astype(int).tolist(), **extra}
        return codecs.encode_views(views), summary

    return run_stage(store, "views", scene, views_key(cfg, splat_cfg),
                     {"load": load_ref, "real": real_ref, "splat": splat_ref}, compute)


# ---------------------------------------------------------------------- render
@task(name="render", task_run_name="render-{scene}", **_OPTS)
def render_task(
    artifacts: str, scene: str, load_ref: ArtifactRef, views_ref: ArtifactRef, splat_ref: ArtifactRef,
    cfg: SplatConfig, torch_threads: int = 1,
) -> ArtifactRef:
    """Render every selected view from the splat; score renders that have a dataset image."""
    from tasks.lpips_weights import load_lpips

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

    return run_stage(store, "render", scene, render_key(cfg), {"load": load_ref, "views": views_ref, "splat": splat_ref},
                     compute)


# ---------------------------------------------------------------------- detect
#: Per-view detections, cached one artifact per view under this stage name (its version is detect's):
#: a view that recurs (the same image from the same source) is detected once, across N, strategies
#: and runs (docs/flow.md, Per-view detections).
DETECT_VIEW = "detect-view"
#: The network's forward pass on one image (for a detector that has one: contact_graspnet), cached
#: under this stage name and shared by every per-view detection that differs only after the network
#: (the widths readings): one pass per distinct image (docs/flow.md, Per-view detections).
DETECT_NET = "detect-net"


def _detect_jobs(store: ArtifactStore, load_ref: ArtifactRef, views: pd.DataFrame, render_ref: ArtifactRef,
                 r: dict[str, np.ndarray], cfg: DetectConfig) -> list[dict[str, Any]]:
    """One entry per image the detector sees: every view (kind real / novel) rendered, or for the real
    views with ``detect.real_source = dataset`` their dataset image, and, with ``detect.oracle``, the
    dataset image of every novel view that has one (kind ``oracle``). Each names its image's source
    (``source``, part of the per-view key) and how to get it (``image``)."""
    rmani = store.manifest(render_ref)
    render_src = {"image": "render", "splat": rmani["inputs"]["upstream"]["splat"], "render": rmani["config"],
                  "K": np.asarray(r["K"]).round(9).tolist(), "size": list(r["depth"].shape[1:])}
    scale = rmani["config"].get("image_scale", 1.0)
    dataset_src = {"image": "dataset", "load": load_ref.key, "image_scale": scale}
    loaded = []

    def dataset_image(v: int):
        from nvsgrasp.splat.scale import ScaledCamera

        if not loaded:
            loaded.append(codecs.read_loaded_scene(store, load_ref))
        sc = loaded[0]
        cam = ScaledCamera.of(scale, sc.K, sc.width, sc.height)  # the renders' size and intrinsics
        return cam.rgb(sc.rgb(v)), cam.depth(sc.depth(v)), None

    poses = codecs.column_to_poses(views["pose"])
    jobs = []
    for i, row in enumerate(views.itertuples(index=False)):
        if row.kind == "real" and cfg.real_source == "dataset":
            jobs.append({"view_id": int(row.view_id), "kind": "real", "pose": poses[i], "source": dataset_src,
                         "image": lambda v=int(row.view_id): dataset_image(v)})
            continue
        jobs.append({"view_id": int(row.view_id), "kind": row.kind, "pose": poses[i], "source": render_src,
                     "image": lambda i=i: (r["rgb"][i], r["depth"][i], None if r.get("valid") is None else r["valid"][i])})
    if cfg.oracle:
        for i, row in enumerate(views.itertuples(index=False)):
            if row.kind == "novel" and row.has_gt:
                jobs.append({"view_id": int(row.view_id), "kind": "oracle", "pose": poses[i], "source": dataset_src,
                             "image": lambda v=int(row.view_id): dataset_image(v)})
    return jobs


@task(name="detect", task_run_name="detect-{scene}", **_OPTS)
def detect_task(
    artifacts: str, scene: str, load_ref: ArtifactRef, views_ref: ArtifactRef, render_ref: ArtifactRef,
    cfg: DetectConfig, torch_threads: int = 1,
) -> ArtifactRef:
    """Detect grasps on every rendered RGB-D view (and, with ``detect.oracle``, on the dataset images at
    the novel viewpoints: G_oracle), in the scene frame, with view provenance. Each view's grasps are
    their own cached artifact (:data:`DETECT_VIEW`), reused wherever the same image recurs."""
    from nvsgrasp.grasps import concat

    store = ArtifactStore(artifacts)

    def compute():
        from nvsgrasp.detect import has_network_pass

        views = codecs.read_views(store, views_ref)
        r = codecs.read_render(store, render_ref)
        if not np.array_equal(r["view_ids"], views["view_id"].to_numpy(np.int64)):
            raise ValueError(f"{render_ref.uri}: render view ids do not match the views table {views_ref.uri}")
        parts, seconds, reused, view_keys, pass_keys, passes = [], {"real": 0.0, "novel": 0.0, "oracle": 0.0}, 0, [], [], 0
        split = has_network_pass(cfg)
        for job in _detect_jobs(store, load_ref, views, render_ref, r, cfg):
            # A dataset image is read and scaled once, though a missing pass and its detection both need it.
            job = {**job, "image": functools.cache(job["image"])}
            key = {"detect": view_detect_key(cfg), "source": job["source"], "view_id": job["view_id"],
                   "kind": job["kind"], "pose": job["pose"].reshape(16).tolist()}
            status = store.check(DETECT_VIEW, scene, _view_key(key))
            net = None
            if split and status.state != "valid":
                net, computed = _network_pass(store, scene, job, r["K"], cfg, torch_threads)
                passes += computed
                pass_keys.append(net.key)
                seconds[job["kind"]] += float(store.manifest(net).get("duration_s") or 0.0) if computed else 0.0
            ref = run_stage(store, DETECT_VIEW, scene, key, {}, _view_detection(store, job, r["K"], cfg, torch_threads, net),
                            log_level=logging.DEBUG)
            view_keys.append(ref.key)
            reused += status.state == "valid"
            if net is None and split:  # reused: the pass it was made from, kept with it by nvsgrasp gc
                pass_keys.extend(k for k in [store.manifest(ref).get("summary", {}).get("network_pass")] if k)
            parts.append(codecs.read_grasps(store, ref))
            seconds[job["kind"]] += float(store.manifest(ref).get("duration_s") or 0.0)
        set_torch_threads(torch_threads)
        logger().info("%s/detect: %d image(s) detected (%d network pass(es) run), %d per-view detection(s) reused",
                      scene, len(parts) - reused, passes, reused)
        grasps = concat(parts)
        kinds = pd.Series(grasps.view_kind).value_counts().to_dict()
        n_oracle_views = int(((views["kind"] == "novel") & views["has_gt"]).sum()) if cfg.oracle else 0
        summary = {"n_grasps": len(grasps), **{f"n_{k}": int(kinds.get(k, 0)) for k in ("real", "novel", "oracle")},
                   "n_oracle_views": n_oracle_views, "views_detected": len(parts) - reused, "views_reused": reused,
                   "view_seconds": {k: round(v, 4) for k, v in seconds.items()},
                   "network_passes": passes, "view_keys": view_keys,
                   "pass_keys": sorted(set(pass_keys))}  # nvsgrasp gc keeps view_keys and pass_keys with it
        return codecs.encode_grasps(grasps), summary

    return run_stage(store, "detect", scene, detect_key(cfg),  # the shared settings and the active detector's
                     {"load": load_ref, "views": views_ref, "render": render_ref}, compute)


def _network_pass(store: ArtifactStore, scene: str, job: dict[str, Any], K: np.ndarray, cfg: DetectConfig,
                  torch_threads: int) -> tuple[ArtifactRef, bool]:
    """The cached network pass on ``job``'s image (:data:`DETECT_NET`), computed if missing; returns it and
    whether it was computed now. Keyed by the settings up to the network (tasks.keys.network_pass_key),
    the image's source, the view id and the pose (not the view kind: the image is the same)."""
    from nvsgrasp.detect import view_network_pass

    def compute():
        set_torch_threads(torch_threads)
        rgb, depth, valid = job["image"]()
        arrays = view_network_pass(rgb, depth, K, job["pose"], job["view_id"], cfg, valid)
        return codecs.encode_network_pass(arrays), {"n_predictions": len(arrays["score"])}

    config = {"detect": network_pass_key(cfg), "source": job["source"], "view_id": job["view_id"],
              "pose": job["pose"].reshape(16).tolist()}
    computed = store.check(DETECT_NET, scene, _view_key(config, DETECT_NET)).state != "valid"
    return run_stage(store, DETECT_NET, scene, config, {}, compute, log_level=logging.DEBUG), computed


def _view_detection(store: ArtifactStore, job: dict[str, Any], K: np.ndarray, cfg: DetectConfig, torch_threads: int,
                    net: ArtifactRef | None):
    """The compute function of one per-view detection: from its network pass ``net`` when there is one
    (the detector's rule after the network), else the detector on the image."""
    from nvsgrasp.detect import detect_views, grasps_from_network_pass
    from nvsgrasp.grasps import concat

    def compute():
        set_torch_threads(torch_threads)
        rgb, depth, valid = job["image"]()
        if net is None:
            # The renders' own intrinsics (splat.image_scale); load's K is the dataset images'.
            g = detect_views(rgb[None], depth[None], K, job["pose"][None], np.array([job["view_id"]]), [job["kind"]],
                             cfg, valids=None if valid is None else valid[None])
            return codecs.encode_grasps(g), {"n_grasps": len(g)}
        g = concat([grasps_from_network_pass(codecs.read_network_pass(store, net), rgb, depth, K, job["pose"],
                                             job["view_id"], job["kind"], cfg, valid)])
        return codecs.encode_grasps(g), {"n_grasps": len(g), "network_pass": net.key}

    return compute


def _view_key(config: dict[str, Any], stage: str = DETECT_VIEW) -> str:
    """The artifact key run_stage gives a per-view artifact (detection or network pass) with this config (no upstream)."""
    from storage import artifact_key
    from tasks.graph import version_of

    return artifact_key(stage, version_of(stage), config, {}, None)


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
        from nvsgrasp.grasps import sets_for

        # G_oracle and G_real+oracle exist when the detect stage saw dataset images at novel viewpoints.
        oracle = int(store.manifest(detect_ref)["summary"].get("n_oracle_views", 0)) > 0
        out = postprocess(codecs.read_grasps(store, detect_ref), branch, cfg, oracle=oracle)
        sets = pd.Series(out.extra["set"]).value_counts().to_dict() if "set" in out.extra else {}
        return codecs.encode_grasps(out), {"n_grasps": len(out), "sets": list(sets_for(oracle)),
                                           **{f"n_{k}": int(v) for k, v in sets.items()}}

    return run_stage(store, f"post-{branch}", scene, post_key(cfg, branch), {"detect": detect_ref}, compute)


# ---------------------------------------------------------------------- eval-<branch>
@task(name="eval", task_run_name="eval-{branch}-{scene}", **_OPTS)
def eval_task(
    artifacts: str, scene: str, load_ref: ArtifactRef, post_ref: ArtifactRef, branch: str, cfg: EvaluateConfig,
) -> ArtifactRef:
    """Force closure (and gripper collision) of every grasp against the true object meshes; coverage."""
    store = ArtifactStore(artifacts)

    def compute():
        from nvsgrasp.evaluate import evaluate_grasps, scene_meshes
        from nvsgrasp.grasps import SETS

        objects = scene_meshes(codecs.read_loaded_scene(store, load_ref).objects)
        sets = tuple(store.manifest(post_ref)["summary"].get("sets", SETS))  # every set, even an empty one
        result = evaluate_grasps(codecs.read_grasps(store, post_ref), objects, cfg, sets=sets)
        summary = {str(r["set"]): {k: (float(v) if isinstance(v, (float, np.floating)) else int(v))
                                   for k, v in r.items() if k != "set"}
                   for r in result.summary.to_dict("records")}
        return codecs.encode_eval(result.table, result.summary), summary

    return run_stage(store, f"eval-{branch}", scene, config_to_dict(cfg), {"load": load_ref, "post": post_ref},
                     compute)


#: The Prefect task of each stage of tasks.graph, by stage name (the graph itself is data only).
TASKS: dict[str, Any] = {"load": load_task, "real": real_task, "splat": splat_task, "views": views_task,
                         "render": render_task, "detect": detect_task, "post": post_task, "eval": eval_task}
if set(TASKS) != {s.name for s in STAGES}:
    raise RuntimeError(f"tasks.stages.TASKS {sorted(TASKS)} and tasks.graph.STAGES disagree")
