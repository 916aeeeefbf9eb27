"""Paired per-clip differences between ablation rows (the README's "paired per clip" statistics).

Reads one or more ``bench_ablation.py`` JSON files (each row keeps its ``per_clip`` errors on the same
held-out clips) and prints, for each comparison ``row - reference``, the mean difference with its standard
error, the number of clips where the row is better and the two-sided p-value of Wilcoxon's signed-rank test
(the per-clip differences are heavy-tailed: one lost clip can move the mean by more than its standard
error), for the final pose error (m) and the final flow EPE (px). Rows are named
``file:fm_mode/imu_mode``; the last file given wins for a name that occurs twice unless the file prefix is
used.

    python launch_scripts/ablation_paired.py logs/ablation_320e_gate.json \
        --pair learned/off=off/off --pair learned/learned=off/learned
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy import stats

METRICS = (("pose_err_final", "m", 4), ("flow_epe_final", "px", 2))


def load_rows(paths: list[str]) -> dict[str, dict]:
    """``{"fm/imu": row, "file:fm/imu": row}`` over the files (later files override the short names)."""
    rows: dict[str, dict] = {}
    for p in paths:
        for r in json.loads(Path(p).read_text())["rows"]:
            key = f"{r['fm_mode']}/{r['imu_mode']}"
            rows[key] = r
            rows[f"{p}:{key}"] = r
    return rows


def paired(row: dict, ref: dict, metric: str) -> dict | None:
    """Mean and standard error of ``row - ref`` over the clips, how many clips ``row`` is lower on and the
    signed-rank p-value (1 when every difference is 0); None when either row lacks the metric."""
    a = [c.get(metric) for c in row["per_clip"]]
    b = [c.get(metric) for c in ref["per_clip"]]
    if len(a) != len(b):
        raise SystemExit(f"rows have {len(a)} and {len(b)} clips: not the same clips")
    if None in a or None in b:
        return None
    d = np.asarray(a, float) - np.asarray(b, float)
    p = float(stats.wilcoxon(d).pvalue) if np.any(d != 0) else 1.0
    return {"mean": float(d.mean()), "sem": float(d.std(ddof=1) / np.sqrt(len(d))),
            "better": int((d < 0).sum()), "clips": len(d), "p": p}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+", help="bench_ablation.py JSON files")
    ap.add_argument("--pair", action="append", required=True, metavar="ROW=REF",
                    help="e.g. learned/off=off/off (fm_mode/imu_mode, optionally file-prefixed)")
    args = ap.parse_args()
    rows = load_rows(args.files)
    for spec in args.pair:
        name, _, ref = spec.partition("=")
        if name not in rows or ref not in rows:
            raise SystemExit(f"unknown row in {spec!r}; known: {sorted(k for k in rows if ':' not in k)}")
        parts = []
        for metric, unit, digits in METRICS:
            st = paired(rows[name], rows[ref], metric)
            if st is not None:
                parts.append(f"{metric} {st['mean']:+.{digits}f} +- {st['sem']:.{digits}f} {unit}, "
                             f"better on {st['better']}/{st['clips']}, signed-rank p {st['p']:.2g}")
        print(f"{name} - {ref}: " + "; ".join(parts))


if __name__ == "__main__":
    main()
