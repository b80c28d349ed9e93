"""Compare the payloads of two runs scene by scene: which arrays and table columns are identical.

Used to check that a change leaves every stage it does not touch byte for byte the same: each
NPZ array and each Parquet column both runs have is compared exactly (NaN = NaN); arrays and
columns only the second run has are listed as new. The base reading's scenes first, then each other
reading both runs have (matched by FC mode, widths and G_real source), then the report's tables.

    .venv/bin/python -m bench.compare_runs OLD_ARTIFACTS NEW_ARTIFACTS [--run-a KEY] [--run-b KEY]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from storage import ArtifactStore
from storage.runs import list_runs, read_run


def _doc(root: str, key: str | None) -> dict:
    store = ArtifactStore(root)
    return read_run(store, key) if key else list_runs(store)[-1]


def compare_payload(a: Path, b: Path) -> str:
    """One line: an NPZ's arrays or a Parquet table's columns, identical or which differ."""
    if a.suffix == ".npz":
        with np.load(a) as x, np.load(b) as y:
            both = [k for k in x.files if k in y.files]
            diff = [k for k in both if not (x[k].shape == y[k].shape and np.array_equal(x[k], y[k], equal_nan=True))]
            new = sorted(set(y.files) - set(x.files))
    else:
        x, y = pd.read_parquet(a), pd.read_parquet(b)
        both = [c for c in x.columns if c in y.columns]
        same = len(x) == len(y) and all(x[c].reset_index(drop=True).equals(y[c].reset_index(drop=True)) for c in both)
        diff = [] if same else [c for c in both if len(x) != len(y) or not x[c].reset_index(drop=True).equals(
            y[c].reset_index(drop=True))]
        new = [c for c in y.columns if c not in x.columns]
    head = f"identical on {len(both)} common" if not diff else f"DIFFER in {diff} of {len(both)} common"
    return head + (f"; new in the second: {new}" if new else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", help="artifact root of the first (old) run")
    ap.add_argument("b", help="artifact root of the second (new) run")
    ap.add_argument("--run-a", help="run key in a (default: the newest)")
    ap.add_argument("--run-b", help="run key in b (default: the newest)")
    args = ap.parse_args(argv)
    da, db = _doc(args.a, args.run_a), _doc(args.b, args.run_b)
    print(f"a: run {da['run_key']} ({args.a}); b: run {db['run_key']} ({args.b})")
    _compare_scenes("", da["scenes"], db["scenes"])
    readings_b = {_reading(r): r for r in db.get("readings", [])}
    for r in da.get("readings", []):
        if _reading(r) in readings_b:
            _compare_scenes(f"reading {'/'.join(_reading(r))} ", r["scenes"], readings_b[_reading(r)]["scenes"])
    if da.get("report") and db.get("report"):
        ra, rb = Path(da["report"]).parent, Path(db["report"]).parent
        print("report")
        for f in sorted(ra.glob("*.parquet")):
            if (rb / f.name).exists():
                print(f"  {f.name}: {compare_payload(f, rb / f.name)}")
    return 0


def _reading(r: dict) -> tuple[str, str, str]:
    return r["fc_mode"], r["widths"], r.get("real_source", "render")


def _compare_scenes(label: str, sa: dict, sb: dict) -> None:
    for scene in sorted(set(sa) & set(sb)):
        ea, eb = sa[scene].get("artifacts") or {}, sb[scene].get("artifacts") or {}
        print(f"{label}scene {scene}")
        for stage in ea:
            if stage not in eb:
                print(f"  {stage}: only in a")
                continue
            pa, pb = Path(ea[stage]["path"]), Path(eb[stage]["path"])
            for f in sorted(pa.iterdir()):
                if f.suffix in (".npz", ".parquet") and (pb / f.name).exists():
                    print(f"  {stage}/{f.name}: {compare_payload(f, pb / f.name)}")
        for stage in sorted(set(eb) - set(ea)):
            print(f"  {stage}: only in b")


if __name__ == "__main__":
    raise SystemExit(main())
