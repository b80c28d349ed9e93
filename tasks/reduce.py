"""The reduce stage: per finished scene one bundle of its artifacts (storage.bundles), then the
pure report and picture functions (nvsgrasp.report), then one write of the report folder.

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

from prefect import task
from prefect.artifacts import create_image_artifact, create_markdown_artifact, create_table_artifact

from nvsgrasp import report as rp
from nvsgrasp.report.visuals import scene_pictures
from storage import ArtifactRef, ArtifactStore, codecs, hash_key
from storage.bundles import read_scene_artifacts
from storage.runs import REPORT_DIR, current_report, report_dir, write_report_files
from tasks.common import STAGE_TASK_OPTIONS, logger

#: Branch the report's first sentence speaks of (falls back to the first branch); every branch is drawn.
VISUAL_BRANCH = "nms"
#: Cloud points in each scene's .glb in the report (every k-th of the fused real views): ~1.5 MB a scene.
VISUAL_GLB_POINTS = 50_000
#: Bump when the report's content or layout changes, so that current reports are rebuilt.
REPORT_VERSION = 6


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
        "readings": [{"fc_mode": r["fc_mode"], "widths": r["widths"], **_source_key(r),
                      "scenes": {s: {st: ref.key for st, ref in refs.items()} for s, refs in r["scenes"].items()}}
                     for r in readings],
    })
    cached = None if force else current_report(store, run_key, report_key)
    if cached is not None:
        logger().info("report of run %s is current (report key %s): reusing it", run_key, report_key)
        return _result(store, run_key, cached)
    results = []
    visuals: dict[str, bytes] = {}
    glb_branch = VISUAL_BRANCH if VISUAL_BRANCH in branches else branches[0]
    for scene in sorted(completed):
        bundle = read_scene_artifacts(store, scene, completed[scene], branches)  # each artifact read once
        results.append(bundle.result())
        pictures, notes = scene_pictures(bundle, branches, glb_branch, VISUAL_GLB_POINTS)
        visuals.update(pictures)
        for note in notes:
            logger().warning("%s", note)
    scene_figs: dict[str, list[str]] = {}
    for name in visuals:
        scene_figs.setdefault(name.split("/")[1], []).append(name)
    by_reading = {}
    for i, r in enumerate(readings):
        res = results if i == 0 else [
            rp.scene_result(sc, {b: codecs.read_eval(store, refs[f"eval-{b}"]) for b in branches})
            for sc, refs in sorted(r["scenes"].items())]
        by_reading[reading_key(r)] = res
    base = reading_key(readings[0]) if readings else ("strict", "reestimated", "render")
    report = rp.build_report(results, failed, branches, meta=meta, scene_figures=scene_figs,
                             primary=VISUAL_BRANCH, readings=by_reading or None, base=base)
    files: dict[str, bytes] = {f"{name}.parquet": codecs.encode_table(df) for name, df in report.tables.items()}
    files.update(report.figures)
    files.update(visuals)
    files["report.md"] = report.markdown.encode()
    write_report_files(store, run_key, files, report_key=report_key)
    return _result(store, run_key, files)


def reading_key(r: Mapping[str, Any]) -> tuple[str, str, str]:
    """(fc_mode, widths, real_source) of a reading's entry (real_source ``render`` where it is absent)."""
    return r["fc_mode"], r["widths"], r.get("real_source", "render")


def _source_key(r: Mapping[str, Any]) -> dict[str, str]:
    """The reading's G_real source for the report key, only when it is not the default (so the keys of
    reports made before it existed stay)."""
    return {} if r.get("real_source", "render") == "render" else {"real_source": r["real_source"]}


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
