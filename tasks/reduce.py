"""The reduce stage: read every finished scene's artifacts, build the dataset report, write it.

:func:`write_report` is a plain function (also used by ``nvsgrasp report`` to rebuild a report
from run.json); :func:`reduce_task` wraps it as a Prefect task and publishes the UI artifacts:
the histograms as inline PNG (data URIs), the report as markdown with every picture it shows
embedded as a data-URI thumbnail (the UI cannot follow report.md's relative links), the
contributions table.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from prefect import task
from prefect.artifacts import create_image_artifact, create_markdown_artifact, create_table_artifact

from nvsgrasp import report as rp
from storage import ArtifactError, ArtifactRef, ArtifactStore, codecs, hash_key
from storage.runs import REPORT_DIR, current_report, report_dir, write_report_files
from tasks.common import STAGE_TASK_OPTIONS, logger

#: Branch the report's first sentence speaks of (falls back to the first branch); every branch is drawn.
VISUAL_BRANCH = "nms"
#: Cloud points in each scene's .glb in the report (every k-th of the fused real views): ~1.5 MB a scene.
VISUAL_GLB_POINTS = 50_000
#: Bump when the report's content or layout changes, so that current reports are rebuilt.
REPORT_VERSION = 5


def _dataset_images(store: ArtifactStore, scene: str, refs: Mapping[str, ArtifactRef], r: Mapping[str, np.ndarray],
                    view_ids: list[int]) -> tuple[np.ndarray, np.ndarray] | None:
    """(rgb, depth) dataset images of ``view_ids``: from the render artifact, which stores the ones the report
    shows; an older render artifact without them has them read from the dataset (None if that fails)."""
    from nvsgrasp.data.graspnet import DatasetError

    images = codecs.shown_images(r, view_ids)
    if images is not None:
        return images
    try:
        sc = codecs.read_loaded_scene(store, refs["load"])
        return np.stack([sc.rgb(v) for v in view_ids]), np.stack([sc.depth(v) for v in view_ids])
    except (DatasetError, OSError) as exc:
        logger().warning("%s: no dataset images for the report's pictures (%s)", scene, exc)
        return None


def _render_K(store: ArtifactStore, refs: Mapping[str, ArtifactRef], r: Mapping[str, np.ndarray]) -> np.ndarray:
    """Intrinsics of the render artifact's images (splat.image_scale); an older one without K is full size."""
    return r["K"] if "K" in r else codecs.read_scene(store, refs["load"])[0]["K"]


def scene_glb(store: ArtifactStore, scene: str, refs: Mapping[str, ArtifactRef], branch: str,
              grasp_set: str, max_points: int, render: Mapping[str, np.ndarray] | None = None
              ) -> tuple[bytes, dict[str, Any]]:
    """One scene as a .glb: object meshes at their poses, the real views' fused cloud, and the grippers
    of ``branch`` / ``grasp_set`` coloured by outcome (nvsgrasp.viz); also what it holds, for a summary.

    Reads the artifacts ``load`` (the meshes' paths and poses), ``views``, ``render`` (the real views'
    dataset images; ``render``: its arrays when the caller has read them already), ``post-<branch>``
    and ``eval-<branch>`` of ``refs``.
    """
    from nvsgrasp.evaluate.scene import scene_meshes
    from nvsgrasp.gripper import grasp_categories
    from nvsgrasp.viz import fuse_views, grasp_scene
    from nvsgrasp.viz import scene_glb as encode

    views = codecs.read_views(store, refs["views"])
    grasps = codecs.read_grasps(store, refs[f"post-{branch}"])
    table, _ = codecs.read_eval(store, refs[f"eval-{branch}"])
    sc = codecs.read_loaded_scene(store, refs["load"])
    real = views[views["kind"] == "real"]
    real_ids = real["view_id"].astype(int).tolist()
    r = codecs.read_render(store, refs["render"]) if render is None else render
    images = _dataset_images(store, scene, refs, r, real_ids)
    if images is None:
        raise ArtifactError(f"{scene}: the real views' images are neither in its render artifact nor readable "
                            f"from the dataset at {sc.root}")
    points, colors = fuse_views(list(images[1]), list(images[0]), _render_K(store, refs, r),
                                codecs.column_to_poses(real["pose"]),
                                max_points=max_points)
    keep = np.asarray(grasps.extra["set"]).astype(str) == grasp_set
    fc = table["fc"].to_numpy(bool)[keep]
    collision = table["collision"].to_numpy(object)[keep]
    meshes = scene_meshes(sc.objects)
    glb = encode(grasp_scene(meshes, grasps.subset(keep), fc, collision, points, colors))
    return glb, {"objects": len(meshes), "points": len(points), "real_views": real_ids,
                 "grasps": int(keep.sum()), "categories": grasp_categories(fc, collision)}


def _scene_visuals(store: ArtifactStore, scene: str, refs: Mapping[str, ArtifactRef], branches: list[str]
                   ) -> dict[str, bytes]:
    """Per-scene PNGs: rendered vs dataset images of a few novel views, and per branch the grasps of the
    three sets (real | novel | real + novel) as grippers over the first real view. The dataset images
    come from the render artifact (nvsgrasp.report.shown_views)."""
    out: dict[str, bytes] = {}
    views = codecs.read_views(store, refs["views"])
    r = codecs.read_render(store, refs["render"])
    check, _ = rp.shown_views(views)
    if check:
        images = _dataset_images(store, scene, refs, r, check)
        if images is not None:
            idx = [int(np.flatnonzero(r["view_ids"] == v)[0]) for v in check]
            out[f"scenes/{scene}/render_vs_dataset.png"] = rp.render_check_png(
                check, r["rgb"][idx], images[0], r["depth"][idx], images[1],
                seen=r["seen"][idx] if "seen" in r else None)
    real = views[views["kind"] == "real"].iloc[0]
    vid = int(real["view_id"])
    first = _dataset_images(store, scene, refs, r, [vid])
    image = first[0][0] if first is not None else r["rgb"][int(np.flatnonzero(r["view_ids"] == vid)[0])]
    K = _render_K(store, refs, r)
    T = codecs.column_to_poses(views.loc[[real.name], "pose"])[0]
    for branch in branches:
        post, ev = refs.get(f"post-{branch}"), refs.get(f"eval-{branch}")
        if post is None or ev is None:
            continue
        table, summary = codecs.read_eval(store, ev)
        panels = rp.grasp_panels(codecs.read_grasps(store, post), table, summary)
        source = "dataset image" if first is not None else "splat render"
        out[f"scenes/{scene}/grasps_{branch}.png"] = rp.grasp_sets_png(
            image, K, T, panels, title=f"scene {scene}, branch {branch}: grasps over real view {vid} ({source})")
    branch = VISUAL_BRANCH if VISUAL_BRANCH in branches else branches[0]
    if first is not None and f"post-{branch}" in refs and f"eval-{branch}" in refs:
        try:
            out[f"scenes/{scene}/scene_{branch}.glb"] = scene_glb(store, scene, refs, branch, "real+nvs",
                                                                  VISUAL_GLB_POINTS, render=r)[0]
        except (ArtifactError, OSError) as exc:  # e.g. the dataset's meshes are gone
            logger().warning("%s: no 3-D scene in the report (%s)", scene, exc)
    return out


def write_report(
    artifacts: str,
    run_key: str,
    completed: Mapping[str, Mapping[str, ArtifactRef]],
    failed: Mapping[str, str],
    branches: list[str],
    meta: Mapping[str, str] | None = None,
    readings: Sequence[Mapping[str, Any]] = (),
    force: bool = False,
) -> dict[str, Any]:
    """Build and write ``runs/<run_key>/report/`` from the finished scenes' artifacts.

    The report is rebuilt only when what it is made of changed: its key hashes the artifact keys
    of every finished scene, the failed scenes' errors, the branches, the header and
    :data:`REPORT_VERSION`; an intact report with that key is read back instead (``force``
    rebuilds anyway).

    Args:
        completed: scene -> stage -> ref, for the scenes that finished.
        failed: scene -> error text, for the scenes that did not.
        branches: post-processing branches in display order.
        readings: the run's readings for the sensitivity table (nvsgrasp.readings), the base reading
            (whose scenes are ``completed``) first: ``{"fc_mode", "widths", "scenes": scene -> stage -> ref}``;
            empty = the base reading alone, labelled by ``meta``-less defaults.
        force: rebuild even if the report on disk is current.

    Returns:
        report_dir, report_md (paths), files (relative name -> path), the report's tables as
        records (counts, contributions, reconstruction), ``figures`` (histogram name -> PNG bytes)
        and ``pictures`` (every PNG of the report, relative name -> bytes).
    """
    store = ArtifactStore(artifacts)
    report_key = hash_key({
        "version": REPORT_VERSION, "branches": list(branches), "meta": dict(meta or {}), "failed": dict(failed),
        "completed": {s: {st: r.key for st, r in refs.items()} for s, refs in completed.items()},
        "visual": [rp.CHECK_VIEWS, VISUAL_BRANCH, rp.MAX_DRAWN, VISUAL_GLB_POINTS],
        "readings": [{"fc_mode": r["fc_mode"], "widths": r["widths"],
                      "scenes": {s: {st: ref.key for st, ref in refs.items()} for s, refs in r["scenes"].items()}}
                     for r in readings],
    })
    cached = None if force else current_report(store, run_key, report_key)
    if cached is not None:
        logger().info("report of run %s is current (report key %s): reusing it", run_key, report_key)
        return _result(store, run_key, cached)
    results = []
    visuals: dict[str, bytes] = {}
    for scene in sorted(completed):
        refs = completed[scene]
        summaries = {b: codecs.read_eval(store, refs[f"eval-{b}"])[1] for b in branches}
        results.append(rp.SceneResult(scene, summaries, codecs.read_metrics(store, refs["render"])))
        visuals.update(_scene_visuals(store, scene, refs, branches))
    scene_figs: dict[str, list[str]] = {}
    for name in visuals:
        scene_figs.setdefault(name.split("/")[1], []).append(name)
    by_reading = {}
    for i, r in enumerate(readings):
        res = results if i == 0 else [
            rp.SceneResult(sc, {b: codecs.read_eval(store, refs[f"eval-{b}"])[1] for b in branches})
            for sc, refs in sorted(r["scenes"].items())]
        by_reading[(r["fc_mode"], r["widths"])] = res
    report = rp.build_report(results, failed, branches, meta=meta, scene_figures=scene_figs,
                             primary=VISUAL_BRANCH, readings=by_reading or None)
    files: dict[str, bytes] = {f"{name}.parquet": codecs.encode_table(df) for name, df in report.tables.items()}
    files.update(report.figures)
    files.update(visuals)
    files["report.md"] = report.markdown.encode()
    write_report_files(store, run_key, files, report_key=report_key)
    return _result(store, run_key, files)


def _result(store: ArtifactStore, run_key: str, files: Mapping[str, bytes]) -> dict[str, Any]:
    """write_report's return value from the report's files (as written or as read back)."""
    base = report_dir(store, run_key)
    sep = os.sep if store.local else "/"
    return {
        "report_dir": store.uri_of(base),
        "report_md": store.uri_of(f"{base}{sep}report.md"),
        "files": {rel: store.uri_of(sep.join([base, *rel.split("/")])) for rel in files},
        "markdown": files["report.md"].decode(),
        "tables": {rel[:-len(".parquet")]: codecs.decode_table(data, rel).to_dict("records")
                   for rel, data in files.items() if rel.endswith(".parquet")},
        "figures": {rel: data for rel, data in files.items() if rel.startswith("fig") and rel.endswith(".png")},
        "pictures": {rel: data for rel, data in files.items() if rel.endswith(".png")},
    }


def data_uri(png: bytes) -> str:
    """A PNG as a ``data:`` URI (renders inline in the Prefect UI): :func:`nvsgrasp.report.data_uri`."""
    return rp.data_uri(png)


def inline_figures(markdown: str, figures: Mapping[str, bytes]) -> str:
    """report.md as the Prefect UI shows it: every picture embedded (:func:`nvsgrasp.report.inline_pictures`)."""
    return rp.inline_pictures(markdown, figures)


@task(name="reduce", task_run_name="reduce-{run_key}", **STAGE_TASK_OPTIONS)
def reduce_task(
    artifacts: str,
    run_key: str,
    completed: dict[str, dict[str, ArtifactRef]],
    failed: dict[str, str],
    branches: list[str],
    meta: dict[str, str] | None = None,
    readings: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Write the dataset report and publish it in the Prefect UI; returns :func:`write_report`'s paths."""
    out = write_report(artifacts, run_key, completed, failed, branches, meta, readings or ())
    figures = out.pop("figures")
    pictures = out.pop("pictures")
    for name, png in figures.items():
        create_image_artifact(image_url=data_uri(png), key=name.removesuffix(".png").replace("_", "-"),
                              description=f"{name} ({REPORT_DIR}/{name})")
    create_markdown_artifact(key="nvs-grasp-report", markdown=inline_figures(out.pop("markdown"), pictures),
                             description=f"report.md of run {run_key}")
    contrib = out["tables"]["contributions"]
    if contrib:
        create_table_artifact(key="nvs-grasp-contributions", table=contrib,
                              description="novel-view contributions per scene and branch")
    return out
