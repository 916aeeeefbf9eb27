"""Whole-sequence robustness to degraded frames: each system on a copy of a sequence with a fraction of its
camera frames blurred, under- or over-exposed (:func:`dvi_common.synth.image_faults.fault_asl_frames`),
mono + IMU, LM windows, against the same sequence clean. Writes one JSON with every run's metrics and the
faulted frames, and prints a Markdown table.

    python launch_scripts/bench_frame_faults.py --dataset out/bench_compare/synth_slow_s0 \\
        --weights checkpoints/stage2_320l/last.pt --fraction 0.05 --out logs/frame_faults_slow_s0.json \\
        [--systems classic,dvi] [--no-clean] [--seed 0] [--work out/bench_frame_faults]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from dvi_common.synth.image_faults import fault_asl_frames
from dvi_slam.bench import markdown_table, run_cli_json

SPARED_START_S = 2.0
"""No frame of the first seconds is degraded: what is measured is the flight, not the initialisation (the
learned frontend also fixes its brightness gain from the first frame)."""


def _run(dataset: Path, out: Path, system: str, weights: str | None) -> dict:
    cmd = ["run", str(dataset), "--system", system, "--sensors", "mono-imu", "--solver", "lm", "--out", str(out),
           "--json", "--sequential"]
    if system == "dvi" and weights:
        cmd += ["--weights", weights]
    return run_cli_json(cmd)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="an ASL folder with ground truth and imu0")
    ap.add_argument("--weights", default=None, help="the learned system's checkpoint")
    ap.add_argument("--fraction", type=float, default=0.05, help="fraction of cam0 frames degraded")
    ap.add_argument("--seed", type=int, default=0, help="draws of the frames and their defects")
    ap.add_argument("--systems", default="classic,dvi")
    ap.add_argument("--no-clean", action="store_true", help="skip the runs on the clean sequence")
    ap.add_argument("--work", default="out/bench_frame_faults")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    src = Path(args.dataset)
    work = Path(args.work) / f"{src.name}_f{args.fraction:g}_s{args.seed}"
    faulted = work / "data"
    if faulted.exists():
        shutil.rmtree(faulted)
    faults = fault_asl_frames(src, faulted, args.fraction, args.seed, SPARED_START_S)
    runs = []
    for system in args.systems.split(","):
        for condition, ds in ([] if args.no_clean else [("clean", src)]) + [("faulted", faulted)]:
            t0 = time.time()
            m = _run(ds, work / f"run_{system}_{condition}", system, args.weights)
            ate = m.get("ate_rmse")
            print(f"{system} {condition}: ATE {'n/a' if ate is None else f'{ate:.4f} m'} ({time.time() - t0:.0f} s)"
                  + (f", failed: {m['error']}" if "error" in m else ""), flush=True)
            runs.append({"system": system, "condition": condition, **m})
    summary = {"dataset": str(src), "fraction": args.fraction, "seed": args.seed, "spared_start_s": SPARED_START_S,
               "faulted_frames": [{"t_ns": t, "mode": mode} for t, mode in faults], "weights": args.weights,
               "runs": runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=2))
    print(markdown_table(runs, ["system", "condition"], [("ate_rmse", "ATE (m)"), ("yaw_rmse_deg", "yaw RMSE (deg)"),
                                                          ("keyframes", "keyframes")]))


if __name__ == "__main__":
    main()
