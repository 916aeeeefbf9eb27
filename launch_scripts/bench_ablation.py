"""Ablation of the DVI factors on held-out synthetic clips (the README's table, like the paper's).

Rows: re-projection only (B); B + feature-metric with w^f = 1; B + feature-metric on a hand-tuned schedule;
B + learned w^f; B + IMU (w^u = 1); B + learned w^u; B + learned w^f + learned w^u. Visual rows fix the
first two poses to ground truth (gauge and scale), visual-inertial rows only the first (the IMU carries the
scale) and start from the ground-truth first velocity. Writes one JSON with every row and prints a
Markdown table.

Usage: python launch_scripts/bench_ablation.py --weights checkpoints/stage2_320l/last.pt [--clips 16]
       [--out logs/ablation.json] [--threads 2] [--rows 1,4,7]

``--rows`` runs a subset (1-based, in the order above), e.g. after a stage-2 run only the rows whose modules
it trained (the U-Net and the w^f head: rows 2-4 and 7); the other rows are those of the parent weights.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from frontend.dba import FM_BASIN_PX
from frontend.evaluate_clips import evaluate_clips, settings_for_checkpoint, synthetic_clips
from frontend.train.trainer import load_model

ROWS = (
    ("B (re-projection)", "off", "off"),
    ("B + feature-metric, w^f = 1", "fixed", "off"),
    ("B + feature-metric, schedule", "schedule", "off"),
    ("B + learned w^f", "learned", "off"),
    ("B + IMU, w^u = 1", "off", "fixed"),
    ("B + learned w^u", "off", "learned"),
    ("B + learned w^f + learned w^u", "learned", "learned"),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--clips", type=int, default=16)
    ap.add_argument("--out", default="logs/ablation.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--rows", default=None, help="comma-separated 1-based row numbers (default: all)")
    ap.add_argument("--fm-gate-px", type=float, default=FM_BASIN_PX,
                    help="feature-metric gate basin (full-resolution px); 0 turns the gate off")
    args = ap.parse_args()
    chosen = range(1, len(ROWS) + 1) if args.rows is None else [int(k) for k in args.rows.split(",")]
    if any(not 1 <= k <= len(ROWS) for k in chosen):
        raise SystemExit(f"--rows: numbers from 1 to {len(ROWS)}")
    torch.set_num_threads(args.threads)
    model, ck = load_model(args.weights)
    rows = []
    clip_cache: dict[bool, list] = {}
    for name, fm, imu in (ROWS[k - 1] for k in chosen):
        s = settings_for_checkpoint(ck, clips=args.clips, fm_mode=fm, imu_mode=imu,
                                   fm_gate_px=args.fm_gate_px)
        clips = clip_cache.setdefault(s.with_imu, synthetic_clips(s))
        t0 = time.time()
        res = evaluate_clips(model, clips, s, device=args.device)
        res.update(row=name, seconds=round(time.time() - t0, 1))
        rows.append(res)
        print(f"{name}: {res['pose_err_init']:.3f} -> {res['pose_err_final']:.3f} m", flush=True)
    out = {"weights": args.weights, "step": ck.get("step"), "clips": args.clips, "fm_gate_px": args.fm_gate_px,
           "rows": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print("\n| variant | fixed poses | pose err init (m) | pose err final (m) | median final (m) | flow EPE final (px) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        fixed = 1 if r["imu_mode"] != "off" else 2
        print(f"| {r['row']} | {fixed} | {r['pose_err_init']:.3f} | {r['pose_err_final']:.3f} | "
              f"{r['pose_err_final_median']:.3f} | {r.get('flow_epe_final', float('nan')):.2f} |")


if __name__ == "__main__":
    main()
