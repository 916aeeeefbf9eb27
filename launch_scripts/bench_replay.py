"""Benchmark: the VIO systems on a replayed real flight (real trajectory and IMU, rendered images).

Renders the recording (default: ../shared/data/euroc_MH_03_imu_gt, the camera extrinsic from the V1_01
excerpt's cam0, the same EuRoC rig) once with ``dvi-slam synth --replay --stereo``, then runs classic
mono + IMU and classic stereo + IMU (iSAM2 and LM windows each) and, unless ``--no-dvi``, the learned system
(mono + IMU, LM windows), all in sequential mode. Writes one JSON (default logs/replay.json) with every
run's metrics and prints a Markdown table.

Usage: python launch_scripts/bench_replay.py [--weights checkpoints/stage2_320l/last.pt] [--duration S]
       [--seed 0] [--no-dvi | --no-classic] [--keep-others] [--out logs/replay.json] [--work out/bench_replay]
       [--keyframe-flow PX]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from dvi_slam.bench import markdown_table, run_cli_json
from dvi_slam.learned_options import nonnegative_float
from frontend.shipped_weights import SHIPPED

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
DEFAULT_RECORDING = SHARED / "euroc_MH_03_imu_gt"
DEFAULT_CAMERA_YAML = SHARED / "euroc_V1_01_excerpt" / "mav0" / "cam0" / "sensor.yaml"
# The learned system runs 30-80x slower than real time on 2 cores: the 131 s MH_03 flight takes about two hours.
RUN_TIMEOUT_S = 6 * 3600.0


def _rendered(ds: Path) -> bool:
    """Whether ``ds`` holds a complete render: every frame row has its depth image (written last per frame)."""
    csv = ds / "mav0" / "depth0" / "data.csv"
    if not csv.is_file():
        return False
    rows = sum(1 for line in csv.read_text().splitlines() if line and not line.startswith("#"))
    return rows > 0 and rows == len(list((ds / "mav0" / "depth0" / "data").glob("*.png")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=str(DEFAULT_RECORDING))
    ap.add_argument("--camera-yaml", default=str(DEFAULT_CAMERA_YAML))
    ap.add_argument("--weights", default=SHIPPED,
                    help="the learned system's checkpoint, shipped (default: the packaged weights) or untrained")
    ap.add_argument("--duration", type=float, default=None, help="seconds of the recording (default: all)")
    ap.add_argument("--seed", type=int, default=0, help="room seed")
    ap.add_argument("--no-dvi", action="store_true", help="only the classic system")
    ap.add_argument("--no-classic", action="store_true", help="only the learned system")
    ap.add_argument("--keep-others", action="store_true",
                    help="keep the rows of systems not run now from an existing --out of the same recording "
                         "(e.g. re-run the classic rows only)")
    ap.add_argument("--out", default="logs/replay.json")
    ap.add_argument("--work", default="out/bench_replay")
    ap.add_argument("--keyframe-flow", type=nonnegative_float, default=None,
                    help="the learned system's motion-filter threshold, grid px (default: the frontend's)")
    args = ap.parse_args()
    name = Path(args.recording).name
    ds = Path(args.work) / (f"{name}_room{args.seed}" + (f"_{args.duration:g}s" if args.duration else ""))
    if not _rendered(ds):
        shutil.rmtree(ds, ignore_errors=True)  # an interrupted render: start again
        cmd = [sys.executable, "-m", "dvi_slam.cli", "synth", str(ds), "--replay", args.recording, "--replay-camera",
               args.camera_yaml, "--seed", str(args.seed), "--stereo", "--quiet"]
        if args.duration:
            cmd += ["--duration", str(args.duration)]
        subprocess.run(cmd, check=True)
    runs = [] if args.no_classic else [("classic", sensors, solver) for sensors in ("mono-imu", "stereo-imu")
                                       for solver in ("isam2", "lm")]
    runs += [] if args.no_dvi else [("dvi", "mono-imu", "lm")]
    rows = []
    for system, sensors, solver in runs:
        cmd = ["run", str(ds), "--system", system, "--sensors", sensors, "--solver", solver, "--sequential", "--out",
               str(Path(args.work) / f"run_{ds.name}_{system}_{sensors}_{solver}"), "--json"]
        if system == "dvi":
            cmd += ["--weights", args.weights]
        if system == "dvi" and args.keyframe_flow is not None:
            cmd += ["--keyframe-flow", str(args.keyframe_flow)]
        m = run_cli_json(cmd, timeout_s=RUN_TIMEOUT_S)
        rows.append({**m, "dataset": f"{name} replay, room {args.seed}", "system": system, "sensors": sensors,
                     "solver": solver})
        print(json.dumps(rows[-1]), flush=True)
    for r in rows:
        r["date"] = time.strftime("%Y-%m-%d")
    out = Path(args.out)
    if args.keep_others and out.is_file():
        old = json.loads(out.read_text())
        if old.get("recording") == args.recording and old.get("duration") == args.duration:
            done = {(r["system"], r["sensors"], r["solver"]) for r in rows}
            rows = [r for r in old["runs"] if (r["system"], r["sensors"], r["solver"]) not in done] + rows
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d"), "recording": args.recording,
                                          "duration": args.duration, "weights": args.weights, "runs": rows},
                                         indent=2) + "\n")
    print("\n" + markdown_table(rows, ["dataset", "system", "sensors", "solver"],
                                [("ate_rmse", "ATE (m)"), ("ate_scale_rmse", "ATE Sim(3) (m)"),
                                 ("sim3_scale", "Sim(3) scale"), ("gt_length_m", "path (m)"),
                                 ("n_matched", "frames"), ("rtf", "RTF")]))


if __name__ == "__main__":
    main()
