"""The sweep's reduce: read every finished grid point's artifacts into the sweep's tables, build its
report (nvsgrasp.sweep) and write it under ``sweeps/<key>/report/``; :func:`publish_sweep`, called
from the flow's body, publishes it in the Prefect UI at flow-run level (its tables, then the report,
listed first: tasks.reduce.create_listed_first)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd
from prefect import task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from nvsgrasp import report as rp
from storage import ArtifactRef, ArtifactStore, codecs
from storage.sweeps import sweep_report_dir, write_sweep_report
from tasks.common import STAGE_TASK_OPTIONS
from tasks.reduce import create_listed_after, create_listed_first


def _seconds(store: ArtifactStore, ref: ArtifactRef) -> float:
    """What an artifact took to compute when it was computed (its manifest), whether or not it was reused now."""
    return float(store.manifest(ref).get("duration_s") or 0.0)


def point_rows(store: ArtifactStore, scene: str, point: Mapping[str, Any], refs: Mapping[str, ArtifactRef],
               branches: Sequence[str]) -> tuple[list[dict], dict]:
    """(points rows: one per branch and set, costs row) of one finished scene at one grid point."""
    base = {"scene": scene, "num_real": point["num_real"], "num_novel": point["num_novel"],
            "strategy": point["strategy"]}
    rows = []
    for b in branches:
        summary = codecs.read_eval(store, refs[f"eval-{b}"])[1]
        for r in summary.to_dict("records"):
            rows.append({**base, "branch": b, "set": str(r["set"]),
                         **{c: int(r[c]) for c in ("n_fc", "n_grasps", "n_covered", "n_objects")}})
    det = store.manifest(refs["detect"])["summary"]
    view_s = det.get("view_seconds", {})
    cost = {**base, "n_novel_views": int(store.manifest(refs["views"])["summary"].get("n_novel", 0)),
            "fit_s": _seconds(store, refs["splat"]), "views_s": _seconds(store, refs["views"]),
            "render_s": _seconds(store, refs["render"]), "detect_novel_s": float(view_s.get("novel", 0.0)),
            "detect_oracle_s": float(view_s.get("oracle", 0.0)), "status": "completed", "error": None}
    return rows, cost


def sweep_tables(store: ArtifactStore, points: Sequence[Mapping[str, Any]], branches: Sequence[str]
                 ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(points, costs) tables of nvsgrasp.sweep from sweep.json's points (each with ``scenes``:
    scene -> {status, error, artifacts: name -> {key, path}})."""
    rows, costs = [], []
    for p in points:
        for scene, entry in sorted(p["scenes"].items()):
            if entry["status"] != "completed":
                costs.append({"scene": scene, "num_real": p["num_real"], "num_novel": p["num_novel"],
                              "strategy": p["strategy"], "n_novel_views": 0, "fit_s": float("nan"),
                              "views_s": float("nan"), "render_s": float("nan"), "detect_novel_s": float("nan"),
                              "detect_oracle_s": float("nan"), "status": "failed", "error": entry["error"]})
                continue
            refs = {st: ArtifactRef(st, scene, a["key"], a["path"]) for st, a in entry["artifacts"].items()}
            r, c = point_rows(store, scene, p, refs, branches)
            rows += r
            costs.append(c)
    return pd.DataFrame(rows), pd.DataFrame(costs)


def write_sweep_files(artifacts: str, sweep_key: str, points: Sequence[Mapping[str, Any]], branches: Sequence[str],
                      grid: Any, camera_move_s: float, branch: str, meta: Mapping[str, Any]) -> dict[str, Any]:
    """Build and write the sweep's report; returns report_dir, report_md, markdown, pictures and tables."""
    from nvsgrasp.sweep import build_sweep_report

    store = ArtifactStore(artifacts)
    pts, costs = sweep_tables(store, points, branches)
    report = build_sweep_report(pts, costs, grid, camera_move_s=camera_move_s, branch=branch, meta=dict(meta))
    files: dict[str, bytes] = {f"{name}.parquet": codecs.encode_table(df) for name, df in report.tables.items()}
    files.update(report.figures)
    files["report.md"] = report.markdown.encode()
    written = write_sweep_report(store, sweep_key, files)
    return {"report_dir": store.uri_of(sweep_report_dir(store, sweep_key)), "report_md": written["report.md"],
            "markdown": report.markdown, "pictures": dict(report.figures),
            "tables": {k: v for k, v in report.tables.items()}}


@task(name="sweep-reduce", task_run_name="sweep-reduce-{sweep_key}", **STAGE_TASK_OPTIONS)
def sweep_reduce_task(artifacts: str, sweep_key: str, points: list[dict[str, Any]], branches: list[str], grid: Any,
                      camera_move_s: float, branch: str, meta: dict[str, Any]) -> dict[str, Any]:
    """The sweep's report, written; returns report_dir, report_md, ``ui_markdown`` (report.md with its
    figures embedded) and the upper-bound and cost tables as records, for :func:`publish_sweep`."""
    out = write_sweep_files(artifacts, sweep_key, points, branches, grid, camera_move_s, branch, meta)
    tables = {name: df.astype(object).where(df.notna(), None).to_dict("records")
              for name in ("upper_bound", "cost") if (df := out["tables"].get(name)) is not None and len(df)}
    return {"report_dir": out["report_dir"], "report_md": out["report_md"],
            "ui_markdown": rp.inline_pictures(out["markdown"], out["pictures"]), "tables": tables}


def publish_sweep(sweep_key: str, out: Mapping[str, Any]) -> None:
    """The sweep's Prefect UI artifacts, from the flow run: the upper-bound and cost tables, then the
    report, which the UI lists first (tasks.reduce.create_listed_first)."""
    for name, records in out["tables"].items():
        create_listed_after(lambda name=name, records=records: create_table_artifact(
            key=f"nvs-grasp-sweep-{name.replace('_', '-')}", table=records,
            description=f"sweep {sweep_key}: {name.replace('_', ' ')} table"))
    create_listed_first(lambda: create_markdown_artifact(key="nvs-grasp-sweep-report", markdown=out["ui_markdown"],
                                                         description=f"report.md of sweep {sweep_key}"))
