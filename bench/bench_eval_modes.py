"""Per-grasp agreement of the two evaluation modes (strict vs graspnetapi) on a run's post-processed grasps.

Run: ``.venv/bin/python -m bench.bench_eval_modes --artifacts /path/to/artifacts [--run KEY] [--model-seed S]
[--api-mu 0.2,0.4,...]``.

Reads the run's run.json (the newest run unless ``--run``), and for every completed scene its
``load`` artifact (the object meshes at their poses) and its ``post-<branch>`` artifacts (the
post-processed grasps); evaluates each branch's grasps under ``evaluate.mode = strict`` and
``graspnetapi`` with the run's evaluate settings, and prints per branch and set, summed over the
scenes: n grasps, FC strict (the paper's count, regardless of collision), FC and collision-free
strict, FC graspnetapi (score > 0), the agreement of strict ``fc`` and of strict
``fc_collision_free`` with graspnetapi ``fc``, the 2 x 2 confusion, and why graspnetapi rejects
strict-FC grasps. Nothing is written.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from bench._machine import describe
from nvsgrasp.config import EvaluateConfig
from nvsgrasp.evaluate import evaluate_grasps, scene_meshes
from nvsgrasp.evaluate.graspnetapi import empty_grasps
from nvsgrasp.grasps import SETS
from storage import ArtifactStore, codecs
from storage.runs import list_runs, read_run

COUNTS = ("n", "s", "sf", "a", "ss", "sn", "ns", "nn", "fss", "fsn", "fns", "fnn",
          "rej_owner", "rej_collision", "rej_empty", "rej_mu", "rej_contacts",
          "gain_mu", "gain_contacts", "gain_other")


def eval_config(doc: dict) -> EvaluateConfig:
    """The run's evaluate settings (fields this version does not know are dropped), strict mode."""
    stored = dict(doc.get("config", {}).get("evaluate", {}))
    known = {k: v for k, v in stored.items() if k in EvaluateConfig.model_fields}
    for k, v in known.items():
        if isinstance(v, list):
            known[k] = tuple(v)
    return EvaluateConfig(**{**known, "mode": "strict"})


def compare(strict, api, empty, mu_beyond: float) -> dict[str, int]:
    """Counts of one (branch, set) slice: strict table, graspnetapi table, graspnetapi empty flags;
    ``mu_beyond``: graspnetapi scores above this are beyond the strict μ list."""
    s = strict["fc"].to_numpy(bool)
    sf = strict["fc_collision_free"].to_numpy(bool, na_value=False)
    a = api["fc"].to_numpy(bool)
    lost = s & ~a  # strict FC, graspnetapi not: first reason that applies, in this order
    owner = strict["owner_object_id"].to_numpy() != api["owner_object_id"].to_numpy()
    col = api["collision"].to_numpy(bool, na_value=False)
    no_contacts = ~api["contacts_found"].to_numpy(bool)
    r_owner = lost & owner
    r_col = lost & ~r_owner & col
    r_empty = lost & ~r_owner & ~r_col & empty
    r_contacts = lost & ~r_owner & ~r_col & ~r_empty & no_contacts
    r_mu = lost & ~r_owner & ~r_col & ~r_empty & ~r_contacts
    won = ~s & a  # graspnetapi FC, strict not
    g_mu = won & (api["min_mu"].to_numpy(float) > mu_beyond)
    g_contacts = won & ~g_mu & ~strict["contacts_same_object"].to_numpy(bool)
    g_other = won & ~g_mu & ~g_contacts
    return {
        "n": len(s), "s": int(s.sum()), "sf": int(sf.sum()), "a": int(a.sum()),
        "ss": int((s & a).sum()), "sn": int((s & ~a).sum()), "ns": int((~s & a).sum()), "nn": int((~s & ~a).sum()),
        "fss": int((sf & a).sum()), "fsn": int((sf & ~a).sum()), "fns": int((~sf & a).sum()),
        "fnn": int((~sf & ~a).sum()),
        "rej_owner": int(r_owner.sum()), "rej_collision": int(r_col.sum()), "rej_empty": int(r_empty.sum()),
        "rej_mu": int(r_mu.sum()), "rej_contacts": int(r_contacts.sum()),
        "gain_mu": int(g_mu.sum()), "gain_contacts": int(g_contacts.sum()), "gain_other": int(g_other.sum()),
    }


def _configs(doc: dict, args: argparse.Namespace) -> tuple[EvaluateConfig, EvaluateConfig]:
    """The run's evaluate config (strict) and its graspnetapi twin with the command line's changes."""
    strict_cfg = eval_config(doc)
    api_cfg = strict_cfg.model_copy(update={"mode": "graspnetapi"})
    if args.api_mu:
        mu = tuple(sorted(float(x) for x in args.api_mu.split(",")))
        api_cfg = EvaluateConfig(**{**api_cfg.model_dump(), "graspnetapi_friction_coefficients": mu})
    if args.model_seed is not None:
        api_cfg = api_cfg.model_copy(update={"model_sample_seed": args.model_seed})
    return strict_cfg, api_cfg


def _print_comparison(totals: dict, branches: list[str]) -> None:
    """The agreement table per (branch, set), then why the two modes disagree."""
    print("confusion rows = strict, columns = graspnetapi: [[FC&FC, FC&not], [not&FC, not&not]]")
    head = (f"{'branch':8} {'set':9} {'n':>6} {'FC strict':>9} {'FC&free strict':>14} {'FC gapi':>7} "
            f"{'agree fc':>8} {'confusion fc':>24} {'agree fc&free':>13} {'confusion fc&free':>24}")
    print(head)
    for branch in branches:
        for name in SETS:
            c = totals[(branch, name)]
            n = max(c["n"], 1)
            agree = 100.0 * (c["ss"] + c["nn"]) / n
            agree_f = 100.0 * (c["fss"] + c["fnn"]) / n
            conf = f"[[{c['ss']}, {c['sn']}], [{c['ns']}, {c['nn']}]]"
            conf_f = f"[[{c['fss']}, {c['fsn']}], [{c['fns']}, {c['fnn']}]]"
            print(f"{branch:8} {name:9} {c['n']:6d} {c['s']:9d} {c['sf']:14d} {c['a']:7d} {agree:7.1f}% "
                  f"{conf:>24} {agree_f:12.1f}% {conf_f:>24}")
    print("strict FC but graspnetapi not, first reason (owner differs / point collision / empty / no "
          "contacts on the owner / mu):")
    for branch in branches:
        for name in SETS:
            c = totals[(branch, name)]
            print(f"  {branch:8} {name:9} {c['sn']:5d} = owner {c['rej_owner']}, collision {c['rej_collision']}, "
                  f"empty {c['rej_empty']}, no contacts {c['rej_contacts']}, mu {c['rej_mu']}")
    print("graspnetapi FC but strict not, first reason (score's mu beyond the strict list / strict contacts "
          "not both on one object / other):")
    for branch in branches:
        for name in SETS:
            c = totals[(branch, name)]
            print(f"  {branch:8} {name:9} {c['ns']:5d} = mu {c['gain_mu']}, strict contacts {c['gain_contacts']}, "
                  f"other {c['gain_other']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifacts", default="./artifacts", help="artifact root of a finished run (default: make demo's)")
    ap.add_argument("--run", default=None, help="run key (default: the newest run)")
    ap.add_argument("--model-seed", type=int, default=None,
                    help="evaluate.model_sample_seed for graspnetapi mode (default: the config's)")
    ap.add_argument("--api-mu", default=None,
                    help="evaluate.graspnetapi_friction_coefficients, comma-separated (default: the config's)")
    args = ap.parse_args()

    store = ArtifactStore(args.artifacts)
    if args.run:
        doc = read_run(store, args.run)
    else:
        runs = list_runs(store)
        if not runs:
            raise SystemExit(f"{store.root}: no runs (no runs/<key>/run.json)")
        doc = runs[-1]
    strict_cfg, api_cfg = _configs(doc, args)
    print(f"run {doc['run_key']} (profile {doc['profile']}, dataset {doc['dataset']})")
    print(f"strict mu list {list(strict_cfg.friction_coefficients)}; graspnetapi mu list "
          f"{list(api_cfg.graspnetapi_friction_coefficients)}, voxel {api_cfg.model_voxel_size_m} m, "
          f"empty < {api_cfg.empty_threshold_points} points, table grid {api_cfg.table_grid_m} m, "
          f"model sample seed {api_cfg.model_sample_seed}")

    totals: dict[tuple[str, str], dict[str, int]] = defaultdict(lambda: dict.fromkeys(COUNTS, 0))
    seconds = {"strict": 0.0, "graspnetapi": 0.0}
    branches: list[str] = []
    scenes = 0
    for sid, entry in sorted(doc["scenes"].items()):
        if entry["status"] != "completed":
            print(f"scene {sid}: {entry['status']}, skipped")
            continue
        scenes += 1
        refs = {st: store.ref(st, sid, a["key"]) for st, a in entry["artifacts"].items()}
        meshes = scene_meshes(codecs.read_loaded_scene(store, refs["load"]).objects)
        for stage in sorted(st for st in refs if st.startswith("post-")):
            branch = stage.removeprefix("post-")
            if branch not in branches:
                branches.append(branch)
            grasps = codecs.read_grasps(store, refs[stage])
            t0 = time.perf_counter()
            strict = evaluate_grasps(grasps, meshes, strict_cfg).table
            t1 = time.perf_counter()
            api = evaluate_grasps(grasps, meshes, api_cfg).table
            t2 = time.perf_counter()
            seconds["strict"] += t1 - t0
            seconds["graspnetapi"] += t2 - t1
            empty = empty_grasps(grasps, meshes, api_cfg)
            sets = strict["set"].to_numpy(str)
            for name in SETS:
                keep = sets == name
                c = compare(strict[keep], api[keep], empty[keep], max(strict_cfg.friction_coefficients))
                for k, v in c.items():
                    totals[(branch, name)][k] += v

    print(f"{scenes} scenes; evaluation time: strict {seconds['strict']:.2f} s, "
          f"graspnetapi {seconds['graspnetapi']:.2f} s (all branches)")
    _print_comparison(totals, branches)
    print(describe())


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
