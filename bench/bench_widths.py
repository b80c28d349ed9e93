"""Contact-GraspNet widths: re-estimated (default) against the network's own, on a finished run's views.

Run: ``.venv/bin/python -m bench.bench_widths --artifacts ARTIFACTS --scene 0000 [--detect-key KEY]
[--threads T]``. Reads (never writes) the scene's ``detect`` artifact to find the ``load``, ``views``
and ``render`` artifacts it was computed from and its detect settings, runs ``detect_views`` on the
rendered views as ``tasks.stages.detect_task`` does, once per ``detect.contact_graspnet.widths``
reading, and prints per view and in total: grasps each way, median width each way, and the mean
|Δwidth| over the grasps both readings keep (the same network prediction: same view, same score).
Also says whether the re-estimated reading reproduces the stored detect artifact. docs/detect.md,
Widths: re-estimated or the network's.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from bench._machine import describe

READINGS = ("reestimated", "network")


def _detect_artifact(store, scene: str, key: str | None):
    keys = [k for _, _, k in store.iter_artifacts(scene=scene, stage="detect")]
    if key is None:
        if len(keys) != 1:
            raise SystemExit(f"scene {scene}: {len(keys)} detect artifacts ({keys}); pick one with --detect-key")
        key = keys[0]
    elif key not in keys:
        raise SystemExit(f"scene {scene}: no detect artifact {key} (have {keys})")
    return store.ref("detect", scene, key)


def _mm(x) -> str:
    return f"{1000 * float(np.median(x)):6.1f}" if len(x) else "     -"


def _print_per_view(out: dict, view_ids: np.ndarray, kinds: np.ndarray) -> None:
    """Per view and in total: grasps, median openings of both readings and how far they differ."""
    print(f"{'view':>5} {'kind':>6} | {'grasps':>6} {'grasps':>6} | {'med w mm':>8} {'med w mm':>8} | "
          f"{'common':>6} {'mean|dw| mm':>11}")
    print(f"{'':>5} {'':>6} | {'reest':>6} {'netw':>6} | {'reest':>8} {'netw':>8} | {'':>6} {'':>11}")
    dws = []
    for v, k in zip(view_ids, kinds):
        a, b = (out[w].subset(np.flatnonzero(out[w].view_id == v)) for w in READINGS)
        _, ia, ib = np.intersect1d(a.score, b.score, return_indices=True)
        dw = np.abs(a.width[ia] - b.width[ib])
        dws.append(dw)
        print(f"{v:5d} {k:>6} | {len(a):6d} {len(b):6d} | {_mm(a.width):>8} {_mm(b.width):>8} | {len(ia):6d} "
              f"{1000 * dw.mean() if len(dw) else float('nan'):11.1f}")
    dw = np.concatenate(dws)
    a, b = out["reestimated"], out["network"]
    print(f"{'total':>5} {'':>6} | {len(a):6d} {len(b):6d} | {_mm(a.width):>8} {_mm(b.width):>8} | {len(dw):6d} "
          f"{1000 * dw.mean() if len(dw) else float('nan'):11.1f}")
    if len(a) and len(b):
        pos = b.width[b.width > 0]
        print(f"network reading: {np.mean(b.width == 0):.0%} of openings 0 (width head <= 0), median of the "
              f"others {_mm(pos).strip()} mm, {np.mean(b.width > 0.04):.1%} above 40 mm (inference()'s clamp), "
              f"max {1000 * b.width.max():.1f} mm; re-estimated: min {1000 * a.width.min():.1f} mm, "
              f"max {1000 * a.width.max():.1f} mm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifacts", default="./artifacts", help="artifact root of a finished run, read only (default: make demo's)")
    ap.add_argument("--scene", default="0000")
    ap.add_argument("--detect-key", default=None, help="which detect artifact (default: the only one)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from nvsgrasp.config import DetectConfig
    from nvsgrasp.detect import detect_views
    from storage import codecs
    from storage.store import ArtifactStore

    print(describe())
    store = ArtifactStore(args.artifacts)
    det_ref = _detect_artifact(store, args.scene, args.detect_key)
    man = store.manifest(det_ref)
    up = man["inputs"]["upstream"]
    base = DetectConfig.model_validate(man["config"])
    if base.detector != "contact_graspnet":
        raise SystemExit(f"{det_ref.uri}: detector {base.detector!r}, not contact_graspnet")
    arrays, _ = codecs.read_scene(store, store.ref("load", args.scene, up["load"]))
    views = codecs.read_views(store, store.ref("views", args.scene, up["views"]))
    r = codecs.read_render(store, store.ref("render", args.scene, up["render"]))
    view_ids = views["view_id"].to_numpy(np.int64)
    if not np.array_equal(r["view_ids"], view_ids):
        raise SystemExit("render view ids do not match the views table")
    kinds = views["kind"].to_numpy(object)
    print(f"scene {args.scene}: detect {det_ref.key} (load {up['load']}, views {up['views']}, render {up['render']}), "
          f"{len(view_ids)} views {r['depth'].shape[2]}x{r['depth'].shape[1]}")

    out = {}
    for w in READINGS:
        cfg = base.model_copy(update={"contact_graspnet": base.contact_graspnet.model_copy(update={"widths": w})})
        out[w] = detect_views(r["rgb"], r["depth"], arrays["K"], codecs.column_to_poses(views["pose"]), view_ids,
                              kinds, cfg, valids=r.get("valid"))
    stored = codecs.read_grasps(store, det_ref)
    same = len(stored) == len(out["reestimated"]) and np.allclose(stored.width, out["reestimated"].width) \
        and np.allclose(stored.translation, out["reestimated"].translation)
    print(f"re-estimated reading reproduces the stored detect artifact ({len(stored)} grasps): {'yes' if same else 'NO'}")

    _print_per_view(out, view_ids, kinds)
    print(describe())


if __name__ == "__main__":
    main()
