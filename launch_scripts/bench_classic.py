"""Benchmark the classic VIO: synthetic 30 s sequences (slow, fast) x (stereo-imu, mono-imu) x (isam2, lm),
plus the real EuRoC excerpt when ../shared/data is present. Writes one JSON (default logs/classic_vio.json)
with every run's metrics.json, and prints a Markdown table.

Usage: python launch_scripts/bench_classic.py [--out logs/classic_vio.json] [--duration 30] [--seed 0]
       [--work DIR] [--sequential]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from dvi_slam.bench import markdown_table, run_cli_json

SHARED_EUROC = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_V1_01_excerpt"


def _run(dataset: Path, out: Path, sensors: str, solver: str, sequential: bool) -> dict:
    return run_cli_json(["run", str(dataset), "--system", "classic", "--sensors", sensors, "--solver", solver,
                         "--out", str(out), "--json"] + (["--sequential"] if sequential else []), timeout_s=1800)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="logs/classic_vio.json")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="out/bench_classic")
    ap.add_argument("--sequential", action="store_true", help="one-process mode instead of three processes")
    args = ap.parse_args()
    work = Path(args.work)
    rows = []
    for motion in ("slow", "fast"):
        ds = work / f"synth_{motion}_s{args.seed}"
        if not (ds / "mav0").is_dir():
            subprocess.run([sys.executable, "-m", "dvi_slam.cli", "synth", str(ds), "--stereo", "--motion", motion,
                            "--seed", str(args.seed), "--duration", str(args.duration), "--quiet"], check=True)
        for sensors in ("stereo-imu", "mono-imu"):
            for solver in ("isam2", "lm"):
                m = _run(ds, work / f"run_{motion}_{sensors}_{solver}", sensors, solver, args.sequential)
                rows.append({**m, "dataset": f"synthetic {motion} seed {args.seed}", "sensors": sensors,
                             "solver": solver})
                print(json.dumps(rows[-1]), flush=True)
    if SHARED_EUROC.is_dir():
        for solver in ("isam2", "lm"):
            m = _run(SHARED_EUROC, work / f"run_euroc_{solver}", "stereo-imu", solver, args.sequential)
            rows.append({**m, "dataset": "EuRoC V1_01 excerpt", "sensors": "stereo-imu", "solver": solver})
            print(json.dumps(rows[-1]), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "runs": rows}, indent=2) + "\n")
    print("\n" + markdown_table(rows, ["dataset", "sensors", "solver"],
                                [("ate_rmse", "ATE (m)"), ("ate_scale_rmse", "ATE Sim(3) (m)"), ("frames", "frames"),
                                 ("keyframes", "keyframes"), ("rtf", "RTF")]))


if __name__ == "__main__":
    main()
