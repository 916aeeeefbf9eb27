"""Where the network would lead the DBA if it started at the truth: its fixed point against the loop's result.

For held-out synthetic clips, the update operator iterates with the state held at ground truth (poses and
grid inverse depths); the DBA then solves from the training initialisation on those targets and weights,
held fixed. Compared with the normal loop (network + DBA from the initialisation), this separates the two
failure modes: a poor fixed point (the network's targets at the truth are off) from poor convergence (the
loop does not reach that fixed point). Writes JSON with per-clip errors.

    python launch_scripts/bench_fixed_point.py --weights checkpoints/stage1/last.pt --clips 12
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from frontend.clip_solver import DISP_INIT, grid_intrinsics, held_revisions, run_clip
from frontend.dba import dba_step
from frontend.evaluate_clips import settings_for_checkpoint, synthetic_clips
from frontend.projective import projective_transform
from frontend.train.losses import flow_epe, free_pose_translation_error
from frontend.train.trainer import load_model

SOLVE_STEPS = 30  # DBA steps on the fixed targets (converged well before this on every clip tried)


def targets_at_truth(model, c, iters: int):
    """Targets (E,h,w,2) and weights (E,h,w,2) after ``iters`` operator iterations at the ground-truth state."""
    disps = torch.where(c.disps_gt > 0, c.disps_gt, torch.full_like(c.disps_gt, DISP_INIT))
    coords1, _ = projective_transform(c.G_gt, disps, grid_intrinsics(c.intr), c.ii, c.jj)
    return held_revisions(model, c.images, c.ii, c.jj, coords1, iters)[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--clips", type=int, default=12)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="logs/fixed_point.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, ck = load_model(args.weights)
    s = settings_for_checkpoint(ck, clips=args.clips)
    rows = []
    with torch.no_grad():
        for c in synthetic_clips(s):
            target, weight = targets_at_truth(model, c, s.iters)
            G, d = c.G0, c.disps0
            for _ in range(SOLVE_STEPS):
                G, d = dba_step(G, d, grid_intrinsics(c.intr), c.ii, c.jj, s.fixed_poses, target, weight)
            loop = run_clip(model, c.images, c.intr, c.G0, c.disps0, c.ii, c.jj, s.fixed_poses, s.iters).states[-1]
            rows.append({"pose_err_init": float(free_pose_translation_error(c.G0, c.G_gt, s.fixed_poses)),
                         "pose_err_loop": float(free_pose_translation_error(loop.G, c.G_gt, s.fixed_poses)),
                         "pose_err_fixed_point": float(free_pose_translation_error(G, c.G_gt, s.fixed_poses)),
                         "target_epe_at_truth_grid_px": float(flow_epe(target, c.coords_gt, c.valid_gt)),
                         "target_epe_loop_grid_px": float(flow_epe(loop.target, c.coords_gt, c.valid_gt))})
    keys = rows[0].keys()
    out = {"weights": args.weights, "step": ck.get("step"), "clips": len(rows),
           "mean": {k: float(np.mean([r[k] for r in rows])) for k in keys},
           "median": {k: float(np.median([r[k] for r in rows])) for k in keys}, "per_clip": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    for k in keys:
        print(f"{k:>28}: mean {out['mean'][k]:.3f}  median {out['median'][k]:.3f}")


if __name__ == "__main__":
    main()
