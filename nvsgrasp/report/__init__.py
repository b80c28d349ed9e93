"""Dataset report: counts, novel-view contributions, histograms (paper Figs. 3 and 4), reconstruction.

Pure functions on in-memory tables and arrays; the reduce task reads artifacts and writes what
these return (storage owns the paths). Definitions, per scene and post-processing branch:

* counts per set (``real``, ``nvs``, ``real+nvs``, and ``oracle``, ``real+oracle`` where the run
  has them): grasps, force-closure (FC) grasps, FC and collision-free grasps, objects, covered
  objects (≥ 1 FC grasp), coverage = covered / objects; straight from each eval artifact's
  summary.parquet.
* contribution of the novel views: ``fc_gain = n_fc(real+nvs) − n_fc(real)`` and
  ``covered_gain = n_covered(real+nvs) − n_covered(real)`` (also the collision-free FC gain).
  The paper's Fig. 3 is the histogram over scenes of the FC gain, Fig. 4 that of the covered-object
  gain, one per branch.
* the real-view upper bound (:func:`upper_bound_table`, where the oracle sets exist): what a real
  camera at the novel poses adds, ``fc_gain_oracle = n_fc(real+oracle) − n_fc(real)``, beside what
  the novel views add, and the share of it they recover, ``fc_recovered = fc_gain_nvs /
  fc_gain_oracle`` (NaN when ``fc_gain_oracle ≤ 0``); the same for covered objects.
* reconstruction (paper Sec. IV-A): PSNR, MS-SSIM, LPIPS (when its weights are there) and depth L1
  averaged over every scored view, per view kind, over all, and over the novel views SplaTAM's
  ``eval_nvs`` hole rule keeps; report.md leads with the real views in SplaTAM's units beside the
  paper's numbers (:func:`reconstruction_markdown`); also PSNR and depth L1 over the pixels some real
  view observes and the share of such pixels (nvsgrasp.splat.metrics.seen_mask).
* the answer (:func:`verdict_sentence`): report.md opens with one sentence, the base reading's
  verdict by the sensitivity rules over how many scenes with its two gains and their 95 % intervals,
  then one compact table per branch (:func:`answer_table`) and the paragraph on the base reading
  (:func:`verdict_details`).
* visual checks: rendered vs dataset images, and per branch the three sets' grasps as grippers
  (:func:`grasp_sets_png`, nvsgrasp.gripper), for a bounded gallery of scenes (:func:`gallery_scenes`);
  :func:`inline_pictures` embeds the pictures report.md shows as data-URI thumbnails for the Prefect
  UI, within :data:`UI_REPORT_BYTES`.

Modules: ``tables`` (the tables above), ``figures`` (histograms and visual checks), ``markdown``
(report.md, :func:`build_report`) and ``common`` (the Report bundle, markdown tables, PNG and
data-URI helpers the sweep report shares). Figures are drawn with matplotlib's object API (``Figure``, no pyplot), which is safe in worker
threads and needs no display.
"""

from nvsgrasp.report.common import (
    UI_REPORT_BYTES,
    Report,
    data_uri,
    inline_pictures,
    markdown_table,
    png,
    thumbnail_png,
)
from nvsgrasp.report.figures import (
    CHECK_VIEWS,
    GRASP_PICTURE_LEGEND,
    MAX_DRAWN,
    GraspPanel,
    grasp_panels,
    grasp_sets_png,
    histogram_grid_png,
    histogram_png,
    render_check_png,
    shown_views,
    spread_by_object,
)
from nvsgrasp.report.markdown import (
    HISTOGRAMS,
    build_report,
    gallery_scenes,
    reconstruction_markdown,
    upper_bound_markdown,
)
from nvsgrasp.report.tables import (
    CONTRIBUTION_READINGS,
    COUNT_COLUMNS,
    UPPER_BOUND_COLUMNS,
    UPPER_BOUND_MEAN_COLUMNS,
    SceneResult,
    contributions_table,
    counts_table,
    newly_covered_table,
    per_view_yield_table,
    reconstruction_table,
    recovered_fraction,
    scene_result,
    upper_bound_means,
    upper_bound_table,
)
from nvsgrasp.report.verdict import answer_table, sensitivity_markdown, verdict_details, verdict_sentence

__all__ = [
    "CHECK_VIEWS",
    "CONTRIBUTION_READINGS",
    "COUNT_COLUMNS",
    "GRASP_PICTURE_LEGEND",
    "HISTOGRAMS",
    "MAX_DRAWN",
    "UI_REPORT_BYTES",
    "UPPER_BOUND_COLUMNS",
    "UPPER_BOUND_MEAN_COLUMNS",
    "GraspPanel",
    "Report",
    "SceneResult",
    "answer_table",
    "build_report",
    "contributions_table",
    "counts_table",
    "data_uri",
    "gallery_scenes",
    "grasp_panels",
    "grasp_sets_png",
    "histogram_grid_png",
    "histogram_png",
    "inline_pictures",
    "markdown_table",
    "newly_covered_table",
    "per_view_yield_table",
    "png",
    "reconstruction_markdown",
    "reconstruction_table",
    "recovered_fraction",
    "render_check_png",
    "scene_result",
    "sensitivity_markdown",
    "shown_views",
    "spread_by_object",
    "thumbnail_png",
    "upper_bound_markdown",
    "upper_bound_means",
    "upper_bound_table",
    "verdict_details",
    "verdict_sentence",
]
