"""Reconstruction figures in SplaTAM's terms, per scene and averaged, and where the real views' depth error sits.

Run: ``.venv/bin/python -m bench.bench_reconstruction --dataset ROOT [--scenes 0 1 2] [--profile demo]
[--set splat.fit.iterations=150 ...] [--threads 2] [--breakdown]``

Per scene: the pipeline's view selection, the fit (nvsgrasp.splat.fit_splat), renders at all M + N
views and their scores (nvsgrasp.splat.score_renders, with LPIPS when its weights are there:
tasks/lpips_weights.py), exactly as the splat and render stages compute them. Prints the real views'
PSNR dB / MS-SSIM / LPIPS / depth L1 cm (SplaTAM's ``eval``: the mapped frames; cm = 100 × m), the
novel views over all pixels, the novel views SplaTAM's ``eval_nvs`` hole rule keeps (k of N), and the
seen-pixel figures. Below full scale (``--set splat.image_scale=0.5``) the figures come twice: scored at
that scale, as the pipeline scores them, and with the same splat rendered and scored at the dataset's size.

``--breakdown``: the real views' depth L1 split by where it sits, as contributions in cm to the
mean (they add up to the depth L1): GT pixels the render leaves empty (depth 0: the whole GT depth
is the error), depth-edge pixels (a 4-neighbour whose GT depth differs by > 1 cm, and their
neighbours), and the rest; with each class's share of the GT pixels, and the error by silhouette band.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from bench._machine import describe
from nvsgrasp.config import build_config
from nvsgrasp.data.graspnet import load_scene
from nvsgrasp.splat import fit_splat, render_splat, score_renders
from nvsgrasp.splat.scale import ScaledCamera
from nvsgrasp.views import poses_from_column, select_views
from tasks.lpips_weights import load_lpips


def depth_edges(depth: np.ndarray, step_m: float = 0.01) -> np.ndarray:
    """GT pixels next to a depth discontinuity (> step_m to a 4-neighbour, either side), dilated by one pixel."""
    d = np.asarray(depth, np.float64)
    e = np.zeros(d.shape, bool)
    dv = np.abs(np.diff(d, axis=0)) > step_m
    dh = np.abs(np.diff(d, axis=1)) > step_m
    e[1:] |= dv
    e[:-1] |= dv
    e[:, 1:] |= dh
    e[:, :-1] |= dh
    grown = e.copy()
    grown[1:] |= e[:-1]
    grown[:-1] |= e[1:]
    grown[:, 1:] |= e[:, :-1]
    grown[:, :-1] |= e[:, 1:]
    return grown


def breakdown(depth_pred, valid_pred, alpha, depth_gt) -> dict[str, float]:
    """Contributions (cm) of pixel classes to one view's depth L1 and the classes' shares of the GT pixels."""
    gt = np.asarray(depth_gt, np.float64)
    ok = gt > 0
    n = ok.sum()
    err = np.abs(np.asarray(depth_pred, np.float64) * valid_pred - gt) * ok
    empty = ok & ~valid_pred
    edge = ok & valid_pred & depth_edges(gt)
    rest = ok & valid_pred & ~edge
    out = {"l1_cm": 100 * err.sum() / n}
    for name, sel in (("empty", empty), ("edge", edge), ("rest", rest)):
        out[f"{name}_cm"] = 100 * err[sel].sum() / n
        out[f"{name}_share"] = sel.sum() / n
    for lo, hi in ((0.5, 0.9), (0.9, 0.99), (0.99, 1.01)):
        sel = ok & valid_pred & (alpha > lo) & (alpha <= hi)
        out[f"alpha_{lo}-{hi}_cm"] = 100 * err[sel].sum() / n
        out[f"alpha_{lo}-{hi}_share"] = sel.sum() / n
    out["rest_median_mm"] = 1000 * float(np.median(err[rest])) if rest.any() else float("nan")
    # SplaTAM's rendered depth is the accumulated Σwz (its depth_sil[0]), which its fit (and ours) matches
    # to the GT; ours is the expected depth Σwz / Σw. The same L1 with Σwz = ED · α at every pixel:
    acc = np.asarray(depth_pred, np.float64) * np.asarray(alpha, np.float64)
    out["l1_acc_cm"] = 100 * (np.abs(acc - gt) * ok).sum() / n
    out["l1_acc_edge_cm"] = 100 * (np.abs(acc - gt) * edge).sum() / n
    out["l1_acc_rest_cm"] = 100 * (np.abs(acc - gt) * rest).sum() / n
    return out


def run_scene(root: str, scene: int, cfg, lp, do_breakdown: bool) -> tuple[pd.DataFrame, dict, list[dict]]:
    """One scene as the splat and render stages compute it (at ``splat.image_scale``); below full scale
    the splat is also rendered at the dataset's size and scored against its full-size images
    (rows with ``scored_at`` = ``full size``)."""
    sc = load_scene(root, scene)
    cam = ScaledCamera.of(cfg.splat.image_scale, sc.K, sc.width, sc.height)
    views = select_views(sc.poses, cfg.views)
    poses = poses_from_column(views["pose"])
    real = views["kind"].to_numpy() == "real"
    ids = views["view_id"].to_numpy(np.int64)
    t0 = time.perf_counter()
    fit = fit_splat(np.stack([cam.rgb(sc.rgb(int(i))) for i in ids[real]]),
                    np.stack([cam.depth(sc.depth(int(i))) for i in ids[real]]), poses[real], cam.K, cfg.splat)
    fit_s = time.perf_counter() - t0
    full_rgb = {int(v): sc.rgb(int(v)) for v in ids}
    full_dep = {int(v): sc.depth(int(v)) for v in ids}
    frames, bd = [], []
    sizes = [(cam, "image_scale")] + ([(ScaledCamera.of(1.0, sc.K, sc.width, sc.height), "full size")]
                                      if cam.k > 1 else [])
    for c, label in sizes:
        out = render_splat(fit.params, poses, c.K, c.width, c.height, cfg.splat)
        rgb = {v: c.rgb(img) for v, img in full_rgb.items()}
        dep = {v: c.depth(img) for v, img in full_dep.items()}
        s = score_renders(out.rgb, out.depth, poses, c.K, views, rgb.__getitem__, dep.__getitem__, valid=out.valid,
                          nvs_max_hole_fraction=cfg.splat.render.nvs_max_hole_fraction,
                          lpips=None if lp.model is None else lp.model.distance, lpips_note=lp.note)
        frames.append(s.metrics.assign(scene=scene, scored_at=label))
        if do_breakdown and c is cam:
            bd = [breakdown(out.depth[k], out.valid[k], out.alpha[k], dep[int(ids[k])]) for k in np.flatnonzero(real)]
    return pd.concat(frames, ignore_index=True), {"fit_s": fit_s, "gaussians": len(fit.params["means"])}, bd


def summarize(m: pd.DataFrame) -> pd.DataFrame:
    groups = {"real": m["kind"] == "real", "novel (all)": m["kind"] == "novel",
              "novel (eval_nvs keeps)": (m["kind"] == "novel") & m["nvs_eval"]}
    rows = []
    for name, sel in groups.items():
        g = m[sel]
        rows.append({"views": name, "n": len(g), "PSNR dB": g["psnr"].mean(), "MS-SSIM": g["ms_ssim"].mean(),
                     "LPIPS": g["lpips"].mean(), "depth L1 cm": 100 * g["depth_l1"].mean(),
                     "seen PSNR dB": g["psnr_seen"].mean(), "seen depth L1 cm": 100 * g["depth_l1_seen"].mean(),
                     "hole %": 100 * g["hole_fraction"].mean()})
    return pd.DataFrame(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default=None,
                    help="GraspNet-layout root (e.g. from `nvsgrasp synth`); default: the newest synthetic "
                         "dataset under ./artifacts/datasets (make demo's)")
    ap.add_argument("--scenes", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--profile", default="demo")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="section.field=value (repeatable)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--breakdown", action="store_true", help="where the real views' depth error sits")
    a = ap.parse_args(argv)
    if a.dataset is None:
        found = sorted(Path("artifacts/datasets").glob("synthetic-*"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise SystemExit("bench_reconstruction: no --dataset and no ./artifacts/datasets/synthetic-* (run make demo)")
        a.dataset = str(found[-1])
    torch.set_num_threads(a.threads)
    cfg = build_config(a.profile, sets=[*a.sets, "splat.device=cpu"])
    lp = load_lpips(cfg.splat.render.lpips_backbone)
    print(describe())
    print(f"profile {a.profile}, sets {a.sets}, dataset {a.dataset}, scenes {a.scenes}")
    print(f"LPIPS: {'computed with ' + str(lp.backbone) if lp.model is not None else 'not computed: ' + lp.note}")
    frames, bds = [], []
    for sid in a.scenes:
        m, info, bd = run_scene(a.dataset, sid, cfg, lp, a.breakdown)
        frames.append(m)
        bds += bd
        for label, g in m.groupby("scored_at", sort=False):
            t = summarize(g)
            real, nov = t.iloc[0], t.iloc[1]
            print(f"scene {sid}: fit {info['fit_s']:.1f} s, {info['gaussians']} Gaussians; scored at {label}: real "
                  f"{real['PSNR dB']:.2f} dB / {real['MS-SSIM']:.4f} / depth {real['depth L1 cm']:.4f} cm (holes "
                  f"{real['hole %']:.3f} %); novel {nov['PSNR dB']:.2f} dB / {nov['depth L1 cm']:.3f} cm; eval_nvs "
                  f"keeps {int(t.iloc[2]['n'])} of {int(nov['n'])}")
    all_m = pd.concat(frames, ignore_index=True)
    for label, m in all_m.groupby("scored_at", sort=False):
        print(f"\nmean over {len(a.scenes)} scene(s) (views pooled), scored at {label}:")
        print(summarize(m).to_string(index=False, float_format=lambda v: f"{v:.4f}"))
    m = all_m[all_m["scored_at"] == "image_scale"]
    nov = m[m["kind"] == "novel"].sort_values("hole_fraction")
    print("novel views' hole % (sorted): " + " ".join(f"{100 * v:.3f}" for v in nov["hole_fraction"]))
    if bds:
        b = pd.DataFrame(bds).mean()
        print("\nreal views' depth L1 by where it sits (contributions to the mean, cm; shares of the GT pixels):")
        print(f"  total {b['l1_cm']:.4f} cm = empty (render invalid) {b['empty_cm']:.4f} ({100 * b['empty_share']:.3f} %)"
              f" + depth edges {b['edge_cm']:.4f} ({100 * b['edge_share']:.2f} %) + rest {b['rest_cm']:.4f} "
              f"({100 * b['rest_share']:.2f} %, median {b['rest_median_mm']:.3f} mm)")
        print(f"  with SplaTAM's accumulated depth Σwz (= ED · alpha) instead of ED: {b['l1_acc_cm']:.4f} cm "
              f"(edges {b['l1_acc_edge_cm']:.4f}, rest {b['l1_acc_rest_cm']:.4f})")
        print("  by silhouette band (rendered pixels): " + ", ".join(
            f"{k[6:-3]}: {b[k]:.4f} cm ({100 * b[k[:-3] + '_share']:.2f} %)" for k in b.index
            if k.startswith("alpha_") and k.endswith("_cm")))


if __name__ == "__main__":
    main()
