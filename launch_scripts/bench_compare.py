"""Compare the learned DVI system with the classic GTSAM VIO on the same sequences, mono + IMU (the setup
both systems support), both solved by LM windows. Synthetic sequences (slow, fast) of one seed, plus the
real EuRoC excerpt when ../shared/data is present. Writes one JSON (default logs/compare.json) with every
run's metrics.json and prints a Markdown table.

The classic system runs at 376x240 (its pixel thresholds are tuned there), the learned one at its CLI default
(twice its network's training size); the ground truth and the ATE alignment (SE(3), and Sim(3) for the scale-free error) are the
same for both.

Usage: python launch_scripts/bench_compare.py --weights checkpoints/stage2_320l/last.pt [--duration 30]
       [--seed 0] [--out logs/compare.json] [--work out/bench_compare] [--processes] [--keyframe-flow PX]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from dvi_slam.bench import markdown_table, run_cli_json
from dvi_slam.learned_options import nonnegative_float
from frontend.shipped_weights import SHIPPED

SHARED_EUROC = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_V1_01_excerpt"


def _run(dataset: Path, out: Path, system: str, weights: str, processes: bool,
         keyframe_flow: float | None = None) -> dict:
    cmd = ["run", str(dataset), "--system", system, "--sensors", "mono-imu", "--solver", "lm", "--out", str(out),
           "--json"]
    if system == "dvi":
        cmd += ["--weights", weights]
    if system == "dvi" and keyframe_flow is not None:
        cmd += ["--keyframe-flow", str(keyframe_flow)]
    if not processes:
        cmd.append("--sequential")
    return run_cli_json(cmd)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=SHIPPED,
                    help="the learned system's checkpoint, shipped (default: the packaged weights) or untrained")
    ap.add_argument("--out", default="logs/compare.json")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="out/bench_compare")
    ap.add_argument("--processes", action="store_true", help="three processes over zenoh instead of one")
    ap.add_argument("--keyframe-flow", type=nonnegative_float, default=None,
                    help="the learned system's motion-filter threshold, grid px (default: the frontend's)")
    args = ap.parse_args()
    work = Path(args.work)
    datasets = []
    for motion in ("slow", "fast"):
        ds = work / f"synth_{motion}_s{args.seed}"
        if not (ds / "mav0").is_dir():
            subprocess.run([sys.executable, "-m", "dvi_slam.cli", "synth", str(ds), "--motion", motion, "--seed",
                            str(args.seed), "--duration", str(args.duration), "--quiet"], check=True)
        datasets.append((f"synthetic {motion} seed {args.seed}", ds))
    if SHARED_EUROC.is_dir():
        datasets.append(("EuRoC V1_01 excerpt", SHARED_EUROC))
    rows = []
    for name, ds in datasets:
        for system in ("classic", "dvi"):
            tag = name.replace(" ", "_")
            m = _run(ds, work / f"run_{tag}_{system}", system, args.weights, args.processes, args.keyframe_flow)
            rows.append({**m, "dataset": name, "system": system})
            print(json.dumps(rows[-1]), flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "weights": args.weights,
                                          "runs": rows}, indent=2) + "\n")
    print("\n" + markdown_table(rows, ["dataset", "system"],
                                [("ate_rmse", "ATE (m)"), ("ate_scale_rmse", "ATE Sim(3) (m)"), ("frames", "frames"),
                                 ("keyframes", "keyframes"), ("rtf", "RTF")]))


if __name__ == "__main__":
    main()
