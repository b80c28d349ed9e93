"""The reduce stage: read every finished scene's artifacts, build the dataset report, write it.

:func:`write_report` is a plain function (also used by ``nvsgrasp report`` to rebuild a report
from run.json); :func:`reduce_task` wraps it as a Prefect task and publishes the UI artifacts:
the histograms as inline PNG (data URIs), the report as markdown with every picture it shows
embedded as a data-URI thumbnail (the UI cannot follow report.md's relative links), the
contributions table.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np
from prefect import task
from prefect.artifacts import create_image_artifact, create_markdown_artifact, create_table_artifact

from nvsgrasp import report as rp
from storage import ArtifactRef, ArtifactStore, codecs, hash_key
from storage.runs import REPORT_DIR, current_report, report_dir, write_report_files
from tasks.common import STAGE_TASK_OPTIONS, SceneInput, logger

#: Novel views shown per scene in the render-vs-dataset check.
VISUAL_VIEWS = 3
#: Branch the report's first sentence speaks of (falls back to the first branch); every branch is drawn.
VISUAL_BRANCH = "nms"
#: Cloud points in each scene's .glb in the report (every k-th of the fused real views): ~1.5 MB a scene.
VISUAL_GLB_POINTS = 50_000
#: Bump when the report's content or layout changes, so that current reports are rebuilt.
REPORT_VERSION = 4


def scene_glb(store: ArtifactStore, scene: str, refs: Mapping[str, ArtifactRef], sc: Any, branch: str,
              grasp_set: str, max_points: int) -> tuple[bytes, dict[str, Any]]:
    """One scene as a .glb: object meshes at their poses, the real views' fused cloud, and the grippers
    of ``branch`` / ``grasp_set`` coloured by outcome (nvsgrasp.viz); also what it holds, for a summary.

    ``sc`` is the dataset scene (nvsgrasp.data.graspnet.Scene): meshes and the real views' images.
    """
    from nvsgrasp.evaluate.scene import scene_meshes
    from nvsgrasp.gripper import grasp_categories
    from nvsgrasp.viz import fuse_views, grasp_scene
    from nvsgrasp.viz import scene_glb as encode

    views = codecs.read_views(store, refs["views"])
    grasps = codecs.read_grasps(store, refs[f"post-{branch}"])
    table, _ = codecs.read_eval(store, refs[f"eval-{branch}"])
    real = views[views["kind"] == "real"]
    real_ids = real["view_id"].astype(int).tolist()
    points, colors = fuse_views([sc.depth(v) for v in real_ids], [sc.rgb(v) for v in real_ids], sc.K,
                                codecs.column_to_poses(real["pose"]), max_points=max_points)
    keep = np.asarray(grasps.extra["set"]).astype(str) == grasp_set
    fc = table["fc"].to_numpy(bool)[keep]
    collision = table["collision"].to_numpy(object)[keep]
    meshes = scene_meshes(sc.objects)
    glb = encode(grasp_scene(meshes, grasps.subset(keep), fc, collision, points, colors))
    return glb, {"objects": len(meshes), "points": len(points), "real_views": real_ids,
                 "grasps": int(keep.sum()), "categories": grasp_categories(fc, collision)}


def _scene_visuals(
    store: ArtifactStore, scene: str, refs: Mapping[str, ArtifactRef], si: SceneInput | None, branches: list[str]
) -> dict[str, bytes]:
    """Per-scene PNGs: rendered vs dataset images of a few novel views, and per branch the grasps of the
    three sets (real | novel | real + novel) as grippers over the first real view."""
    from nvsgrasp.data.graspnet import DatasetError, load_scene

    out: dict[str, bytes] = {}
    views = codecs.read_views(store, refs["views"])
    r = codecs.read_render(store, refs["render"])
    try:
        sc = load_scene(si.dataset_root, si.scene_id, si.camera) if si is not None else None
    except DatasetError as exc:
        logger().warning("%s: no visual checks against the dataset images (%s)", scene, exc)
        sc = None
    if sc is not None:
        gt = views[views["has_gt"] & (views["kind"] == "novel")]
        if gt.empty:
            gt = views[views["has_gt"]]
        pick = gt.head(VISUAL_VIEWS)
        if len(pick):
            idx = [int(np.flatnonzero(r["view_ids"] == v)[0]) for v in pick["view_id"]]
            ids = pick["view_id"].astype(int).tolist()
            out[f"scenes/{scene}/render_vs_dataset.png"] = rp.render_check_png(
                ids, r["rgb"][idx], np.stack([sc.rgb(i) for i in ids]), r["depth"][idx],
                np.stack([sc.depth(i) for i in ids]), seen=r["seen"][idx] if "seen" in r else None)
    real = views[views["kind"] == "real"].iloc[0]
    vid = int(real["view_id"])
    k = int(np.flatnonzero(r["view_ids"] == vid)[0])
    image = sc.rgb(vid) if sc is not None else r["rgb"][k]
    K = codecs.read_scene(store, refs["load"])[0]["K"]
    T = codecs.column_to_poses(views.loc[[real.name], "pose"])[0]
    for branch in branches:
        post, ev = refs.get(f"post-{branch}"), refs.get(f"eval-{branch}")
        if post is None or ev is None:
            continue
        table, summary = codecs.read_eval(store, ev)
        panels = rp.grasp_panels(codecs.read_grasps(store, post), table, summary)
        source = "dataset image" if sc is not None else "splat render"
        out[f"scenes/{scene}/grasps_{branch}.png"] = rp.grasp_sets_png(
            image, K, T, panels, title=f"scene {scene}, branch {branch}: grasps over real view {vid} ({source})")
    branch = VISUAL_BRANCH if VISUAL_BRANCH in branches else branches[0]
    if sc is not None and f"post-{branch}" in refs and f"eval-{branch}" in refs:
        out[f"scenes/{scene}/scene_{branch}.glb"] = scene_glb(store, scene, refs, sc, branch, "real+nvs",
                                                              VISUAL_GLB_POINTS)[0]
    return out


def write_report(
    artifacts: str,
    run_key: str,
    completed: Mapping[str, Mapping[str, ArtifactRef]],
    failed: Mapping[str, str],
    inputs: Mapping[str, SceneInput],
    branches: list[str],
    meta: Mapping[str, str] | None = None,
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
        inputs: scene -> where its dataset files are (for the visual checks).
        branches: post-processing branches in display order.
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
        "visual": [VISUAL_VIEWS, VISUAL_BRANCH, rp.MAX_DRAWN, VISUAL_GLB_POINTS],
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
        visuals.update(_scene_visuals(store, scene, refs, inputs.get(scene), branches))
    scene_figs: dict[str, list[str]] = {}
    for name in visuals:
        scene_figs.setdefault(name.split("/")[1], []).append(name)
    report = rp.build_report(results, failed, branches, meta=meta, scene_figures=scene_figs,
                             primary=VISUAL_BRANCH)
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
    inputs: dict[str, SceneInput],
    branches: list[str],
    meta: dict[str, str] | None = None,
) -> dict[str, Any]:
    """Write the dataset report and publish it in the Prefect UI; returns :func:`write_report`'s paths."""
    out = write_report(artifacts, run_key, completed, failed, inputs, branches, meta)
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
