"""The reduce stage: per finished scene one bundle of its artifacts (storage.bundles), then the
pure report and picture functions (nvsgrasp.report), then one write of the report folder.

:func:`write_report` is a plain function (also used by ``nvsgrasp report`` to rebuild a report
from run.json); :func:`reduce_task` wraps it as a Prefect task and returns, beside the paths, the
report as the Prefect UI shows it (every picture report.md shows embedded as a data-URI thumbnail,
within ``nvsgrasp.report.UI_REPORT_BYTES``: the UI cannot follow report.md's relative links).
:func:`publish_run` (called from the flow's own body, so that its artifacts belong to the flow run,
not to a task run) publishes the per-scene table and then that report, placed first in the UI's
list (:func:`create_listed_first`).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any
from uuid import UUID

import httpx
from prefect import task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from nvsgrasp import report as rp
from nvsgrasp.report.visuals import scene_pictures
from storage import ArtifactRef, ArtifactStore, codecs, hash_key
from storage.bundles import read_scene_artifacts
from storage.runs import current_report, report_dir, write_report_files
from tasks.common import STAGE_TASK_OPTIONS, logger

#: Branch the report's first sentence speaks of (falls back to the first branch); every branch is drawn.
VISUAL_BRANCH = "nms"
#: Cloud points in each scene's .glb in the report (every k-th of the fused real views): ~1.5 MB a scene.
VISUAL_GLB_POINTS = 50_000
#: Bump when the report's content or layout changes, so that current reports are rebuilt.
REPORT_VERSION = 8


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
    report_key = _report_key(completed, failed, branches, meta, readings)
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


def _report_key(completed: Mapping[str, Mapping[str, ArtifactRef]], failed: Mapping[str, str], branches: list[str],
                meta: Mapping[str, str] | None, readings: Sequence[Mapping[str, Any]]) -> str:
    """The report's key (:func:`write_report`): what it is made of, and :data:`REPORT_VERSION`."""
    return hash_key({
        "version": REPORT_VERSION, "branches": list(branches), "meta": dict(meta or {}), "failed": dict(failed),
        "completed": {s: {st: r.key for st, r in refs.items()} for s, refs in completed.items()},
        "visual": [rp.CHECK_VIEWS, VISUAL_BRANCH, rp.MAX_DRAWN, VISUAL_GLB_POINTS],
        "readings": [{"fc_mode": r["fc_mode"], "widths": r["widths"], **_source_key(r),
                      "scenes": {s: {st: ref.key for st, ref in refs.items()} for s, refs in r["scenes"].items()}}
                     for r in readings],
    })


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
    """Write the dataset report; returns :func:`write_report`'s paths and tables, and ``ui_markdown``
    (report.md with its pictures embedded, for :func:`publish_run`)."""
    out = write_report(artifacts, run_key, completed, failed, branches, meta, readings or ())
    out.pop("figures")
    out["ui_markdown"] = inline_figures(out.pop("markdown"), out.pop("pictures"))
    return out


def publish_run(run_key: str, doc: Mapping[str, Any], out: Mapping[str, Any]) -> None:
    """The run's Prefect UI artifacts beside the progress bar, from the flow run (not a task): the
    per-scene table, then the report, which the UI lists first (:func:`create_listed_first`)."""
    create_listed_after(lambda: create_table_artifact(
        key="nvs-grasp-scenes", table=scene_rows(doc, out["tables"]["counts"]), description="per-scene status and counts"))
    create_listed_first(lambda: create_markdown_artifact(key="nvs-grasp-report", markdown=out["ui_markdown"],
                                                         description=f"report.md of run {run_key}"))


#: Tries :func:`create_listed_first` and :func:`create_listed_after` make at most.
FIRST_TRIES = 40
#: On a local server, a deletion answered with 503 is sent again after this many seconds, at most
#: :data:`DELETE_TRIES` times in all (then the answer goes to Prefect's client and its back-off).
DELETE_RETRY_S = 0.05
DELETE_TRIES = 40


class _QuickRetryTransport(httpx.HTTPTransport):
    """Sends a DELETE answered 503 again after :data:`DELETE_RETRY_S` (see :func:`artifact_client`)."""

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        for _ in range(DELETE_TRIES - 1):
            response = super().handle_request(request)
            if request.method != "DELETE" or response.status_code != 503:
                return response
            response.read()
            response.close()
            time.sleep(DELETE_RETRY_S)
        return super().handle_request(request)


def artifact_client():
    """Prefect's sync client for deleting and listing the flow run's artifacts.

    Prefect's SQLite server deletes an artifact in a deferred transaction that reads before it
    writes; when another connection commits in between (while a flow runs, the server records its
    events all the time) SQLite refuses the write at once with "database is locked", which its busy
    timeout does not cover, and the server answers 503. Prefect's client then sleeps about 2 s
    before it tries again (8 times in 6 one-scene smoke runs, bench/bench_rerun.py). On a loopback
    API over plain HTTP (the temporary server, ``make serve``: where a SQLite server runs) the
    client gets a transport that sends such a DELETE again after :data:`DELETE_RETRY_S` instead
    (docs/flow.md, Prefect UI artifacts)."""
    from prefect.client.orchestration import get_client
    from prefect.settings import PREFECT_API_URL

    api = httpx.URL(PREFECT_API_URL.value() or "http://127.0.0.1")
    if api.scheme == "http" and api.host in ("127.0.0.1", "localhost", "::1"):  # no TLS settings to carry over
        return get_client(sync_client=True, httpx_settings={"transport": _QuickRetryTransport()})
    return get_client(sync_client=True)


#: Ids below this (the first hex digit 0-3, a quarter of all UUIDs) are what :func:`create_listed_after`
#: keeps, so that an artifact created later needs only a larger id than that to come first.
LOW_ID = 1 << 126


def create_listed_after(create: Callable[[], UUID]) -> UUID:
    """Create an artifact (``create()`` returns its id) with an id in the lowest quarter, so that the
    Prefect UI lists it after one made by :func:`create_listed_first` (the flow run's progress bar and
    tables): created again while its id is not below :data:`LOW_ID`, at most :data:`FIRST_TRIES` times."""
    art_id = create()
    with artifact_client() as client:
        for _ in range(FIRST_TRIES - 1):
            if art_id.int < LOW_ID:
                break
            client.delete_artifact(art_id)
            art_id = create()
    return art_id


def create_listed_first(create: Callable[[], UUID]) -> UUID:
    """Create an artifact of the current flow run (``create()`` returns its id) so that the Prefect UI
    lists it first among the flow run's own artifacts.

    The UI's Artifacts tab asks the API for a flow run's artifacts without a sort, which is the API's
    default, descending id (``ArtifactSort.ID_DESC``), and Prefect 3.9.4 gives an artifact a random
    UUID4 id: the order of creation decides nothing. So the artifact is created, and as long as
    another of the flow run's artifacts has a larger id it is deleted and created again, at most
    :data:`FIRST_TRIES` times (then it stays where it is). The flow run's other artifacts are made
    with :func:`create_listed_after`, so each try wins with a probability of at least 3/4. Outside
    a flow run it is created once.
    """
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterFlowRunId, ArtifactFilterType
    from prefect.client.schemas.sorting import ArtifactSort
    from prefect.context import FlowRunContext

    art_id = create()
    ctx = FlowRunContext.get()
    if ctx is None or ctx.flow_run is None:
        return art_id
    shown = ArtifactFilter(flow_run_id=ArtifactFilterFlowRunId(any_=[ctx.flow_run.id]),
                           type=ArtifactFilterType(not_any_=["result"]))  # what the UI's tab asks for
    with artifact_client() as client:
        for _ in range(FIRST_TRIES - 1):
            listed = client.read_artifacts(artifact_filter=shown, sort=ArtifactSort.ID_DESC, limit=200)
            first = next((a.id for a in listed if a.task_run_id is None), art_id)
            if first == art_id:
                break
            client.delete_artifact(art_id)
            art_id = create()
    return art_id


def scene_rows(doc: Mapping[str, Any], counts: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The per-scene table: status, error, and per branch FC grasps and covered objects of real and of
    real+nvs (``<branch>_fc_real``, ``<branch>_fc_all``, ``<branch>_covered_real``, ...)."""
    by_scene: dict[str, dict[str, Any]] = {}
    for c in counts:
        if c["set"] in ("real", "real+nvs"):
            tag = "real" if c["set"] == "real" else "all"
            by_scene.setdefault(c["scene"], {})[f"{c['branch']}_fc_{tag}"] = c["n_fc"]
            by_scene[c["scene"]][f"{c['branch']}_covered_{tag}"] = f"{c['n_covered']}/{c['n_objects']}"
    return [{"scene": sid, "status": entry["status"], "error": (entry["error"] or "")[:300], **by_scene.get(sid, {})}
            for sid, entry in doc["scenes"].items()]
