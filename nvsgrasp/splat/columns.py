"""The render stage's metrics table, its columns: one home for the scorer (nvsgrasp.splat.scoring),
the codec (storage.codecs) and the report. No torch: storage imports it.

docs/formats.md (render) gives each column's meaning and unit; the metrics are SplaTAM's
definitions (docs/splat.md).
"""

#: The render stage's metrics, the columns of its metrics table after view_id and kind (storage.codecs).
METRIC_COLUMNS = ["psnr", "ms_ssim", "lpips", "depth_l1", "psnr_seen", "depth_l1_seen", "seen_fraction"]
#: What the render stage also writes to its metrics table (docs/formats.md), optional on read (older
#: render artifacts lack them): ``hole_fraction`` (float64, SplaTAM eval_nvs's holes), ``nvs_eval``
#: (bool, a novel view that eval_nvs's hole rule keeps) and ``lpips_note`` (string, why LPIPS is NaN).
EXTRA_METRIC_COLUMNS = ["depth_l1_acc", "hole_fraction", "nvs_eval", "lpips_note"]
