"""How big report.md and its Prefect UI copy are: for a synthetic summary of many scenes, and for a
finished run's report folder.

The synthetic summary needs no pipeline: N scenes of made-up eval summaries (four branches, FC gains
spread over a range) and, per scene, the five pictures and the .glb the reduce writes, drawn as
random noise at the sizes of the demo's pictures (noise is the worst case for PNG and for the UI's
256-colour thumbnails). tests/test_report.py checks the bound on the same summary.

    .venv/bin/python -m bench.bench_report_size [--scenes 200] [--report-dir ARTIFACTS/runs/KEY/report]
"""

from __future__ import annotations

import argparse
import io
import time
from pathlib import Path

import numpy as np
import pandas as pd

from nvsgrasp import report as rp

BRANCHES = ("raw", "nms", "nms30", "cluster")
#: (height, width) px of the demo's pictures (a 3-view render check, a 3-panel grasp picture).
PICTURE_SIZES = {"render_vs_dataset.png": (960, 1100), "grasps.png": (520, 1500)}


def _summary(fc_real: int, fc_all: int, cov_real: int, cov_all: int, n_obj: int = 4) -> pd.DataFrame:
    """An eval summary of the three sets with these FC and covered counts."""
    novel = max(fc_all - fc_real, 0)
    return pd.DataFrame({
        "set": ["real", "nvs", "real+nvs"], "n_grasps": [10, 12, 22], "n_fc": [fc_real, novel, fc_all],
        "n_fc_collision_free": [fc_real, novel, fc_all], "n_objects": [n_obj] * 3,
        "n_covered": [cov_real, 1, cov_all], "coverage": [cov_real / n_obj, 1 / n_obj, cov_all / n_obj],
        "n_covered_collision_free": [cov_real, 1, cov_all], "n_fc_novel": [0, novel, novel],
        "n_covered_novel_only": [0, 1, cov_all - cov_real], "n_fc_collision_free_novel": [0, novel, novel],
        "n_covered_collision_free_novel_only": [0, 1, cov_all - cov_real],
    })


def synthetic_run(n_scenes: int, seed: int = 3):
    """(results, scene_figures, pictures, fc_gains) of ``n_scenes`` made-up scenes; every scene's FC gain
    is distinct (a permutation of -n/4 .. 3n/4), so the most and least improved are unique."""
    rng = np.random.default_rng(seed)
    noise = {}
    for name, (h, w) in PICTURE_SIZES.items():
        buf = io.BytesIO()
        from PIL import Image

        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(buf, "PNG")
        noise[name] = buf.getvalue()
    gains = rng.permutation(np.arange(n_scenes)) - n_scenes // 4
    results, figures, pictures = [], {}, {}
    for i, g in enumerate(gains):
        sid = f"{i:04d}"
        results.append(rp.SceneResult(sid, {b: _summary(10, 10 + int(g), 2, 2 + int(g > 0)) for b in BRANCHES}))
        names = [f"scenes/{sid}/render_vs_dataset.png", *(f"scenes/{sid}/grasps_{b}.png" for b in BRANCHES),
                 f"scenes/{sid}/scene_nms.glb"]
        figures[sid] = names
        pictures.update({n: noise["render_vs_dataset.png" if "render" in n else "grasps.png"]
                         for n in names if n.endswith(".png")})
    return results, figures, pictures, gains


def _sizes(md: str, pictures: dict[str, bytes]) -> str:
    ui = rp.inline_pictures(md, pictures)
    return (f"report.md {len(md.encode()) / 1e6:.3f} MB, UI copy {len(ui.encode()) / 1e6:.3f} MB "
            f"({ui.count('data:image/png;base64,')} pictures embedded, {ui.count('not embedded')} named instead; "
            f"bound {rp.UI_REPORT_BYTES / 1e6:.1f} MB)")


def main() -> None:
    from bench._machine import describe

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=200, help="scenes of the synthetic summary (default 200)")
    ap.add_argument("--report-dir", type=Path, default=None, help="a finished run's report folder to measure too")
    args = ap.parse_args()
    print(describe())
    t0 = time.perf_counter()
    results, figures, pictures, _ = synthetic_run(args.scenes)
    rep = rp.build_report(results, {}, list(BRANCHES), meta={"run": "synthetic"}, scene_figures=figures)
    pictures.update(rep.figures)
    print(f"synthetic summary, {args.scenes} scenes: {_sizes(rep.markdown, pictures)}; "
          f"built in {time.perf_counter() - t0:.1f} s")
    if args.report_dir is not None:
        md = (args.report_dir / "report.md").read_text()
        found = {str(p.relative_to(args.report_dir)): p.read_bytes() for p in args.report_dir.rglob("*.png")}
        print(f"{args.report_dir}: {_sizes(md, found)}")


if __name__ == "__main__":
    main()
