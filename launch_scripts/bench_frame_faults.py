"""Whole-sequence robustness to degraded frames: each system on a copy of a sequence with a fraction of its
camera frames blurred, under- or over-exposed (:func:`dvi_common.synth.image_faults.fault_asl_frames`),
mono + IMU, LM windows, against the same sequence clean. Writes one JSON with every run's metrics and the
faulted frames, and prints a Markdown table. ``--first-frames N --first-mode dark|bright|blur`` degrades the
first N frames instead (a camera whose auto-exposure is still settling when the run starts).

    python launch_scripts/bench_frame_faults.py --dataset out/bench_compare/synth_slow_s0 \\
        --weights checkpoints/stage2_320l/last.pt --fraction 0.05 --out logs/frame_faults_slow_s0.json \\
        [--systems classic,dvi] [--no-clean] [--seed 0] [--work out/bench_frame_faults]
    python launch_scripts/bench_frame_faults.py --dataset out/bench_compare/synth_slow_s0 --first-frames 1 \\
        --first-mode dark --out logs/vision_fault/first_frame_dark_slow_s0.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

from dvi_common.synth.image_faults import FAULT_MODES, fault_asl_frames, fault_first_frames
from dvi_slam.bench import markdown_table, run_cli_json
from frontend.shipped_weights import SHIPPED

SPARED_START_S = 2.0
"""No frame of the first seconds is degraded by ``--fraction``: what is measured is the flight, not the
initialisation (``--first-frames`` measures the start)."""


def _run(dataset: Path, out: Path, system: str, weights: str) -> dict:
    cmd = ["run", str(dataset), "--system", system, "--sensors", "mono-imu", "--solver", "lm", "--out", str(out),
           "--json", "--sequential"]
    if system == "dvi":
        cmd += ["--weights", weights]
    return run_cli_json(cmd)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="an ASL folder with ground truth and imu0")
    ap.add_argument("--weights", default=SHIPPED,
                    help="the learned system's checkpoint, shipped (default: the packaged weights) or untrained")
    ap.add_argument("--fraction", type=float, default=0.05, help="fraction of cam0 frames degraded")
    ap.add_argument("--seed", type=int, default=0, help="draws of the frames and their defects")
    ap.add_argument("--first-frames", type=int, default=0,
                    help="degrade the first N frames (all with --first-mode) instead of a drawn fraction")
    ap.add_argument("--first-mode", choices=FAULT_MODES, default=None, help="with --first-frames (default dark)")
    ap.add_argument("--systems", default="classic,dvi")
    ap.add_argument("--no-clean", action="store_true", help="skip the runs on the clean sequence")
    ap.add_argument("--work", default="out/bench_frame_faults")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    if args.first_mode is not None and not args.first_frames:
        ap.error("--first-mode needs --first-frames")
    args.first_mode = args.first_mode or "dark"
    src = Path(args.dataset)
    what = f"first{args.first_frames}{args.first_mode}" if args.first_frames else f"f{args.fraction:g}"
    work = Path(args.work) / f"{src.name}_{what}_s{args.seed}"
    faulted = work / "data"
    if faulted.exists():
        shutil.rmtree(faulted)
    if args.first_frames:
        faults = fault_first_frames(src, faulted, args.first_frames, args.first_mode, args.seed)
    else:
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
    summary = {"dataset": str(src), "seed": args.seed,
               **({"first_frames": args.first_frames, "first_mode": args.first_mode} if args.first_frames else
                  {"fraction": args.fraction, "spared_start_s": SPARED_START_S}),
               "faulted_frames": [{"t_ns": t, "mode": mode} for t, mode in faults], "weights": args.weights,
               "runs": runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=2))
    print(markdown_table(runs, ["system", "condition"], [("ate_rmse", "ATE (m)"), ("yaw_rmse_deg", "yaw RMSE (deg)"),
                                                          ("keyframes", "keyframes")]))


if __name__ == "__main__":
    main()
