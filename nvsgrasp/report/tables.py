"""The report's tables: counts per (scene, branch, set), the novel views' contributions, the
real-view upper bound and the reconstruction means (definitions in the package docstring)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from nvsgrasp.grasps import sets_for
from nvsgrasp.splat.columns import METRIC_COLUMNS

COUNT_COLUMNS = ["n_grasps", "n_fc", "n_fc_collision_free", "n_objects", "n_covered", "coverage",
                 "n_covered_collision_free", "n_fc_novel", "n_covered_novel_only", "n_fc_collision_free_novel",
                 "n_covered_collision_free_novel_only"]


#: What novel views add, per (scene, branch), in two readings (docs/evaluate.md, Contributions):
#: by difference, real+nvs minus real, and by provenance, the real+nvs grasps whose view is novel and
#: the objects only they cover; each also counting only collision-free FC grasps.
CONTRIBUTION_READINGS = {
    # reading: (FC grasps added, objects added) columns of the contributions table
    "difference": ("fc_gain", "covered_gain"),
    "difference, collision-free": ("fc_collision_free_gain", "covered_collision_free_gain"),
    "provenance": ("fc_novel", "covered_novel_only"),
    "provenance, collision-free": ("fc_collision_free_novel", "covered_collision_free_novel_only"),
    "newly covered": ("fc_novel", "covered_new"),
    "newly covered, collision-free": ("fc_collision_free_novel", "covered_collision_free_new"),
}


@dataclass(frozen=True)
class SceneResult:
    """What the report needs from one finished scene.

    Attributes:
        scene: scene id (folder name).
        summaries: branch -> eval summary table (one row per set, columns set + COUNT_COLUMNS).
        metrics: render metrics table (view_id, kind, METRIC_COLUMNS), may be empty.
    """

    scene: str
    summaries: Mapping[str, pd.DataFrame]
    metrics: pd.DataFrame = field(default_factory=lambda: pd.DataFrame(columns=["view_id", "kind", *METRIC_COLUMNS]))
    newly_covered: Mapping[str, tuple[int, Any]] | None = None
    view_counts: Mapping[str, int] | None = None


def scene_result(scene: str, evals: Mapping[str, tuple[pd.DataFrame, pd.DataFrame]], metrics: pd.DataFrame | None = None,
                 views: pd.DataFrame | None = None) -> SceneResult:
    """A :class:`SceneResult` from a scene's eval artifacts (branch -> (table, summary)): its summaries,
    the objects newly covered per branch (nvsgrasp.evaluate.coverage.newly_covered) and, given the
    views table, the views per kind (``real``, ``novel``, ``oracle`` = novel views with a dataset image)."""
    from nvsgrasp.evaluate.coverage import newly_covered

    counts = None
    if views is not None:
        novel = views["kind"] == "novel"
        counts = {"real": int((views["kind"] == "real").sum()), "novel": int(novel.sum()),
                  "oracle": int((novel & views["has_gt"].astype(bool)).sum())}
    kw = {} if metrics is None else {"metrics": metrics}
    return SceneResult(scene, {b: s for b, (_, s) in evals.items()}, newly_covered={
        b: newly_covered(t) for b, (t, _) in evals.items()}, view_counts=counts, **kw)


_DTYPES = {"scene": "object", "branch": "object", "set": "object", "kind": "object", "coverage": "float64",
           **{m: "float64" for m in METRIC_COLUMNS}}


def _empty(columns: list[str]) -> pd.DataFrame:
    """An empty table with the columns' real dtypes (strings, float64 rates/metrics, int64 counts)."""
    return pd.DataFrame({c: pd.Series(dtype=_DTYPES.get(c, "int64")) for c in columns})


def counts_table(results: Sequence[SceneResult]) -> pd.DataFrame:
    """One row per (scene, branch, set) with the COUNT_COLUMNS, sorted by scene, branch and set in
    :func:`nvsgrasp.grasps.sets_for` order (real, nvs, real+nvs, oracle, real+oracle; others last)."""
    frames = []
    for r in results:
        for branch, s in r.summaries.items():
            missing = [c for c in ["set", *COUNT_COLUMNS] if c not in s.columns]
            if missing:
                raise ValueError(f"scene {r.scene}, branch {branch}: eval summary lacks column(s) {missing}")
            f = s[["set", *COUNT_COLUMNS]].copy()
            f.insert(0, "branch", branch)
            f.insert(0, "scene", r.scene)
            frames.append(f)
    cols = ["scene", "branch", "set", *COUNT_COLUMNS]
    if not frames:
        return _empty(cols)
    out = pd.concat(frames, ignore_index=True)[cols]
    for c in COUNT_COLUMNS:
        if c != "coverage":
            out[c] = out[c].astype("int64")
    out["coverage"] = out["coverage"].astype("float64")
    order = {s: i for i, s in enumerate(sets_for(True))}  # the paper's three, then the oracle sets
    return out.sort_values(["scene", "branch", "set"], key=lambda c: c.map(order) if c.name == "set" else c,
                           ignore_index=True)


def newly_covered_table(results: Sequence[SceneResult]) -> pd.DataFrame | None:
    """Per (scene, branch): ``covered_new`` = |C(real+nvs) \\ C(real)| and its collision-free twin;
    None when some result does not carry them (a SceneResult built from summaries alone)."""
    if any(r.newly_covered is None for r in results):
        return None
    rows = [{"scene": r.scene, "branch": b, "covered_new": n, "covered_collision_free_new": nf}
            for r in results for b, (n, nf) in r.newly_covered.items()]
    out = pd.DataFrame(rows, columns=["scene", "branch", "covered_new", "covered_collision_free_new"])
    out["covered_new"] = out["covered_new"].astype("int64")
    out["covered_collision_free_new"] = out["covered_collision_free_new"].astype("Int64")
    return out


def contributions_table(counts: pd.DataFrame, newly: pd.DataFrame | None = None) -> pd.DataFrame:
    """Per (scene, branch): what adding the novel views changes, in both readings of
    :data:`CONTRIBUTION_READINGS` (by difference: real+nvs minus real; by provenance: in real+nvs,
    the FC grasps from novel views and the objects only they cover)."""
    cols = ["scene", "branch", "n_fc_real", "n_fc_real_nvs", "fc_gain", "fc_collision_free_gain",
            "n_covered_real", "n_covered_real_nvs", "covered_gain", "covered_collision_free_gain",
            "fc_novel", "covered_novel_only", "fc_collision_free_novel", "covered_collision_free_novel_only",
            "n_objects"]
    if counts.empty:
        out = _empty(cols)
        return out if newly is None else out.assign(covered_new=pd.Series(dtype="int64"),
                                                    covered_collision_free_new=pd.Series(dtype="Int64"))
    values = ["n_fc", "n_fc_collision_free", "n_covered", "n_covered_collision_free", "n_objects", "n_fc_novel",
              "n_covered_novel_only", "n_fc_collision_free_novel", "n_covered_collision_free_novel_only"]
    wide = counts.pivot_table(index=["scene", "branch"], columns="set", values=values, aggfunc="first")
    for s in ("real", "real+nvs"):
        if ("n_fc", s) not in wide.columns:
            raise ValueError(f"counts table has no rows for set {s!r}; contributions need sets real and real+nvs")

    def gain(c: str) -> pd.Series:
        return wide[(c, "real+nvs")] - wide[(c, "real")]

    out = pd.DataFrame({
        "n_fc_real": wide[("n_fc", "real")], "n_fc_real_nvs": wide[("n_fc", "real+nvs")],
        "fc_gain": gain("n_fc"), "fc_collision_free_gain": gain("n_fc_collision_free"),
        "n_covered_real": wide[("n_covered", "real")], "n_covered_real_nvs": wide[("n_covered", "real+nvs")],
        "covered_gain": gain("n_covered"), "covered_collision_free_gain": gain("n_covered_collision_free"),
        **{c: wide[(f"n_{c}", "real+nvs")] for c in ("fc_novel", "covered_novel_only", "fc_collision_free_novel",
                                                    "covered_collision_free_novel_only")},
        "n_objects": wide[("n_objects", "real")],
    }).reset_index()
    for c in cols[2:]:
        out[c] = out[c].astype("int64")
    out = out[cols].sort_values(["scene", "branch"], ignore_index=True)
    if newly is None:
        return out
    return out.merge(newly, on=["scene", "branch"], how="left", validate="one_to_one")


#: Columns of :func:`upper_bound_table` (``upper_bound.parquet``); the ``*_recovered`` ones are float64.
UPPER_BOUND_COLUMNS = [
    "scene", "branch", "n_fc_real", "n_fc_real_nvs", "n_fc_real_oracle", "fc_gain_nvs", "fc_gain_oracle",
    "fc_recovered", "n_covered_real", "n_covered_real_nvs", "n_covered_real_oracle", "covered_gain_nvs",
    "covered_gain_oracle", "covered_recovered", "n_objects",
]


#: Columns of :func:`upper_bound_means`.
UPPER_BOUND_MEAN_COLUMNS = ["branch", "n_scenes", "fc_gain_nvs", "fc_gain_oracle", "fc_recovered",
                            "covered_gain_nvs", "covered_gain_oracle", "covered_recovered"]


def recovered_fraction(gain_nvs, gain_oracle):
    """``gain_nvs / gain_oracle`` where ``gain_oracle > 0``, else NaN (scalars or arrays, float64).

    Not clipped: below 0 the novel views cost what a real camera there adds (NMS can displace
    grasps), above 1 they add more than it does.
    """
    nvs = np.asarray(gain_nvs, dtype=np.float64)
    ora = np.asarray(gain_oracle, dtype=np.float64)
    out = np.divide(nvs, ora, out=np.full(np.broadcast(nvs, ora).shape, np.nan), where=ora > 0)
    return float(out) if out.ndim == 0 else out


def upper_bound_table(counts: pd.DataFrame) -> pd.DataFrame:
    """Per (scene, branch) with a ``real+oracle`` set: the novel views' gain beside the real-view upper bound's.

    ``fc_gain_nvs = n_fc(real+nvs) − n_fc(real)``, ``fc_gain_oracle = n_fc(real+oracle) − n_fc(real)``
    (a real camera at the novel poses: the dataset's images there), ``fc_recovered = fc_gain_nvs /
    fc_gain_oracle``, NaN when ``fc_gain_oracle ≤ 0`` (:func:`recovered_fraction`); the same for
    covered objects. (scene, branch) pairs without a ``real+oracle`` row are left out, so a run
    without the oracle sets gives an empty table (docs/evaluate.md, The real-view upper bound).

    Raises:
        ValueError: a (scene, branch) has ``real+oracle`` but no ``real`` or ``real+nvs`` row.
    """
    if counts.empty or not (counts["set"] == "real+oracle").any():
        return _empty(UPPER_BOUND_COLUMNS).astype({"fc_recovered": "float64", "covered_recovered": "float64"})
    keys = counts.loc[counts["set"] == "real+oracle", ["scene", "branch"]].drop_duplicates()
    sub = counts.merge(keys, on=["scene", "branch"])
    sub = sub[sub["set"].isin(["real", "real+nvs", "real+oracle"])]
    wide = sub.pivot(index=["scene", "branch"], columns="set", values=["n_fc", "n_covered", "n_objects"])
    for s in ("real", "real+nvs"):
        lacking = wide.index[wide[("n_fc", s)].isna()] if ("n_fc", s) in wide.columns else wide.index
        if len(lacking):
            scene, branch = lacking[0]
            raise ValueError(f"scene {scene}, branch {branch}: counts have set 'real+oracle' but no {s!r}; "
                             "the upper bound needs sets real, real+nvs and real+oracle")

    def col(c: str, s: str) -> np.ndarray:
        return wide[(c, s)].to_numpy(np.int64)

    out = pd.DataFrame({"n_fc_real": col("n_fc", "real"), "n_fc_real_nvs": col("n_fc", "real+nvs"),
                        "n_fc_real_oracle": col("n_fc", "real+oracle")}, index=wide.index)
    out["fc_gain_nvs"] = out["n_fc_real_nvs"] - out["n_fc_real"]
    out["fc_gain_oracle"] = out["n_fc_real_oracle"] - out["n_fc_real"]
    out["fc_recovered"] = recovered_fraction(out["fc_gain_nvs"], out["fc_gain_oracle"])
    out["n_covered_real"] = col("n_covered", "real")
    out["n_covered_real_nvs"] = col("n_covered", "real+nvs")
    out["n_covered_real_oracle"] = col("n_covered", "real+oracle")
    out["covered_gain_nvs"] = out["n_covered_real_nvs"] - out["n_covered_real"]
    out["covered_gain_oracle"] = out["n_covered_real_oracle"] - out["n_covered_real"]
    out["covered_recovered"] = recovered_fraction(out["covered_gain_nvs"], out["covered_gain_oracle"])
    out["n_objects"] = col("n_objects", "real")
    return out.reset_index()[UPPER_BOUND_COLUMNS].sort_values(["scene", "branch"], ignore_index=True)


def upper_bound_means(upper: pd.DataFrame, branches: Sequence[str] | None = None) -> pd.DataFrame:
    """Dataset means of :func:`upper_bound_table` per branch (in ``branches`` order when given).

    ``fc_gain_nvs``, ``fc_gain_oracle`` (and the covered twins) are means over the scenes;
    ``fc_recovered`` is the ratio of those means, ``mean fc_gain_nvs / mean fc_gain_oracle``, NaN
    when the mean oracle gain is ≤ 0 (a ratio of means, so scenes where a real camera adds little
    do not dominate it; the per-scene fractions are in the per-scene table).
    """
    if upper.empty:
        return _empty(UPPER_BOUND_MEAN_COLUMNS).astype(
            {c: "float64" for c in UPPER_BOUND_MEAN_COLUMNS if c not in ("branch", "n_scenes")})
    gains = ["fc_gain_nvs", "fc_gain_oracle", "covered_gain_nvs", "covered_gain_oracle"]
    g = upper.groupby("branch", sort=True)
    out = g[gains].mean().astype("float64")
    out.insert(0, "n_scenes", g.size().astype("int64"))
    out["fc_recovered"] = recovered_fraction(out["fc_gain_nvs"], out["fc_gain_oracle"])
    out["covered_recovered"] = recovered_fraction(out["covered_gain_nvs"], out["covered_gain_oracle"])
    if branches is not None:
        out = out.reindex([b for b in branches if b in out.index] + [b for b in out.index if b not in branches])
    return out.reset_index()[UPPER_BOUND_MEAN_COLUMNS]


def reconstruction_table(results: Sequence[SceneResult]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per-scene means, dataset means) of the render metrics, by view kind and over all views.

    Rows (``kind``): ``all``, ``novel``, ``novel_eval_nvs`` (the novel views SplaTAM's ``eval_nvs``
    keeps, ``nvs_eval``; absent when no metrics table has that column) and ``real``. LPIPS is NaN
    where it was not computed; ``depth_l1_acc`` (the accumulated depth Σwz's L1, SplaTAM's) and
    ``hole_fraction`` NaN where the metrics table predates them. Columns: [scene,] kind, n_views, then
    METRIC_COLUMNS, depth_l1_acc and hole_fraction; SI units (depth in m).
    """
    frames = [r.metrics.assign(scene=r.scene) for r in results if len(r.metrics)]
    metrics = [*METRIC_COLUMNS, "depth_l1_acc", "hole_fraction"]
    cols = ["kind", "n_views", *metrics]
    if not frames:
        return (_empty(["scene", *cols]).astype({"depth_l1_acc": "float64", "hole_fraction": "float64"}),
                _empty(cols).astype({"depth_l1_acc": "float64", "hole_fraction": "float64"}))
    m = pd.concat(frames, ignore_index=True)
    m = m.reindex(columns=[*m.columns, *(c for c in metrics if c not in m.columns)])
    m[metrics] = m[metrics].astype("float64")
    parts = [m, m.assign(kind="all")]
    if "nvs_eval" in m.columns:
        keep = (m["kind"] == "novel") & m["nvs_eval"].astype("boolean").fillna(False).to_numpy(bool)
        parts.append(m[keep].assign(kind="novel_eval_nvs"))
    m_all = pd.concat(parts, ignore_index=True)

    def agg(df: pd.DataFrame, by: list[str]) -> pd.DataFrame:
        g = df.groupby(by, sort=True)
        out = g[metrics].mean()
        out.insert(0, "n_views", g.size().astype("int64"))
        return out.reset_index()

    return agg(m_all, ["scene", "kind"]), agg(m_all, ["kind"])


#: Columns of :func:`per_view_yield_table` (``per_view_yield.parquet``).
PER_VIEW_YIELD_COLUMNS = ["scene", "branch", "n_real_views", "n_novel_views", "n_oracle_views", "n_fc_real",
                          "n_fc_nvs", "n_fc_oracle", "fc_per_real_view", "fc_per_novel_view", "fc_per_oracle_view"]


def per_view_yield_table(results: Sequence[SceneResult], counts: pd.DataFrame) -> pd.DataFrame:
    """Per (scene, branch): FC grasps per real view, per novel view and per oracle view (the dataset's
    image at a novel pose), each set's FC count over its number of views (NaN without views or, for
    the oracle, without the oracle set), so one novel view can be set against one real view whatever
    M and N are. Scenes without view counts are left out."""
    views = {r.scene: r.view_counts for r in results if r.view_counts is not None}
    rows = []
    if len(counts):
        fc = counts.pivot_table(index=["scene", "branch"], columns="set", values="n_fc", aggfunc="first")
        for (scene, branch), row in fc.iterrows():
            if scene not in views:
                continue
            n = views[scene]
            got = {k: row.get(s) for k, s in (("real", "real"), ("nvs", "nvs"), ("oracle", "oracle"))}
            n_oracle = n["oracle"] if pd.notna(got["oracle"]) else 0

            def per(count, n_views):
                return float(count) / n_views if n_views and pd.notna(count) else np.nan

            rows.append({"scene": scene, "branch": branch, "n_real_views": n["real"], "n_novel_views": n["novel"],
                         "n_oracle_views": n_oracle, "n_fc_real": got["real"], "n_fc_nvs": got["nvs"],
                         "n_fc_oracle": got["oracle"] if pd.notna(got["oracle"]) else pd.NA,
                         "fc_per_real_view": per(got["real"], n["real"]),
                         "fc_per_novel_view": per(got["nvs"], n["novel"]),
                         "fc_per_oracle_view": per(got["oracle"], n_oracle)})
    out = pd.DataFrame(rows, columns=PER_VIEW_YIELD_COLUMNS)
    ints = {c: "int64" for c in ("n_real_views", "n_novel_views", "n_oracle_views", "n_fc_real", "n_fc_nvs")}
    floats = {c: "float64" for c in ("fc_per_real_view", "fc_per_novel_view", "fc_per_oracle_view")}
    return out.astype({**ints, "n_fc_oracle": "Int64", **floats}).sort_values(["scene", "branch"], ignore_index=True)
