"""Benchmark: wall time of ``dvi-slam synth`` for a 30 s stereo sequence at 376x240 (issue target < 60 s).

Usage: python launch_scripts/bench_synth.py [--out logs/bench_synth.json] [--workers N]
Writes one JSON object with the wall time, frames, frames per second and the machine's CPU count.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from dvi_common.synth.asl_writer import write_asl
from dvi_common.synth.generator import SynthConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="logs/bench_synth.json")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cfg = SynthConfig(seed=args.seed, duration=args.duration, stereo=True, width=376, height=240)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        mav0 = write_asl(cfg, tmp, workers=args.workers, progress=False)
        wall = time.perf_counter() - t0
        frames = len(list((mav0 / "cam0" / "data").iterdir()))
    result = {"benchmark": "synth_stereo_376x240", "duration_s": args.duration, "frames": frames,
              "wall_s": round(wall, 2), "frames_per_s": round(frames / wall, 2), "cpus": os.cpu_count(),
              "workers": args.workers or os.cpu_count(), "machine": platform.machine(),
              "date": time.strftime("%Y-%m-%d")}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
