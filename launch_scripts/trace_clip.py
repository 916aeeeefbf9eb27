"""Per-iteration trace of one held-out synthetic clip: where a feature-metric variant loses a pose.

For each feature-metric mode given, runs the network + DBA mirror on clip ``--clip`` (seed
``HELD_OUT_SEED_START + clip``, the k-th clip of ``bench_ablation.py``, or from ``VALIDATION_SEED_START`` with
``--split validation``; visual-only, first two poses fixed) and
records after every iteration: the free frames' pose error (m), the induced flow EPE and the network
targets' EPE (full-resolution px), mean w^f and w^r; after the last iteration, each edge's flow EPE and
mean w^f. Writes JSON.

    python launch_scripts/trace_clip.py --weights checkpoints/stage2_320e/best.pt --clip 16 \\
        --fm off,learned --fm-gate-px 0 --out logs/trace_clip16_stage2_320e_ungated.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from frontend.clip_solver import FM_MODES, run_clip
from frontend.dba import FM_BASIN_PX, DbaSettings
from frontend.evaluate_clips import settings_for_checkpoint
from frontend.net.model import ENCODER_STRIDE
from frontend.train.data import HELD_OUT_SEED_START, VALIDATION_SEED_START, synthetic_clip
from frontend.train.losses import flow_epe, free_pose_translation_error
from frontend.train.trainer import load_model


def trace(model, c, fm_mode: str, fm_gate_px: float, n_fixed: int, iters: int) -> dict:
    """The per-iteration and per-edge record of one run of clip ``c`` (see the module docstring)."""
    with torch.no_grad():
        res = run_clip(model, c.images, c.intr, c.G0, c.disps0, c.ii, c.jj, n_fixed, iters, fm_mode=fm_mode,
                       settings=DbaSettings(fm_gate_px=fm_gate_px))
    st = res.states

    def epe(coords, sl=slice(None)):
        return round(float(flow_epe(coords[sl], c.coords_gt[sl], c.valid_gt[sl])) * ENCODER_STRIDE, 3)

    last = st[-1]
    return {"fm_mode": fm_mode, "fm_gate_px": fm_gate_px,
            "pose_err": [round(float(free_pose_translation_error(s.G, c.G_gt, n_fixed)), 4) for s in st],
            "flow_epe": [epe(s.coords) for s in st],
            "target_epe": [epe(s.target) for s in st],
            "mean_w_f": [round(float(s.w_f.mean()), 4) for s in st],
            "mean_w_r": [round(float(s.w_r.mean()), 4) for s in st],
            "edges": [{"i": int(i), "j": int(j), "flow_epe": epe(last.coords, slice(e, e + 1)),
                       "mean_w_f": round(float(last.w_f[e].mean()), 4)}
                      for e, (i, j) in enumerate(zip(c.ii.tolist(), c.jj.tolist()))]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--clip", type=int, required=True, help="clip index (seed offset)")
    ap.add_argument("--split", choices=["held-out", "validation"], default="held-out",
                    help="seeds from HELD_OUT_SEED_START (bench_ablation's clips) or VALIDATION_SEED_START")
    ap.add_argument("--fm", default="off,learned", help=f"comma-separated modes from {FM_MODES}")
    ap.add_argument("--fm-gate-px", type=float, default=FM_BASIN_PX, help="0 turns the gate off")
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--out", required=True)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    modes = args.fm.split(",")
    if any(m not in FM_MODES for m in modes):
        raise SystemExit(f"--fm: modes from {FM_MODES}")
    torch.set_num_threads(args.threads)
    model, ck = load_model(args.weights)
    s = settings_for_checkpoint(ck)
    seed = (HELD_OUT_SEED_START if args.split == "held-out" else VALIDATION_SEED_START) + args.clip
    c = synthetic_clip(seed, s.width, s.height, s.frames, s.edge_radius, s.n_fixed, False)
    runs = []
    for m in modes:
        runs.append(trace(model, c, m, args.fm_gate_px, s.n_fixed, args.iters))
        print(f"{m}: pose {runs[-1]['pose_err'][-1]:.3f} m, flow {runs[-1]['flow_epe'][-1]:.2f} px", flush=True)
    out = {"weights": args.weights, "clip": args.clip, "split": args.split, "seed": seed,
           "resolution": [s.width, s.height], "runs": runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
