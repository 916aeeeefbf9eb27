"""Where the network would lead the DBA if it started at the truth: its fixed point against the loop's result.

For held-out synthetic clips, the update operator iterates with the state held at ground truth (poses and
grid inverse depths); the DBA then solves from the training initialisation on those targets and weights,
held fixed. Compared with the normal loop (network + DBA from the initialisation), this separates the two
failure modes: a poor fixed point (the network's targets at the truth are off) from poor convergence (the
loop does not reach that fixed point). The same targets are also solved from the truth (whether the optimum
itself is off, or only the convergence from the initialisation), and the mean w^r is reported on the points
that are seen in the edge's target frame and on those that are not (occluded or out of view). Writes JSON
with per-clip errors.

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


def truth_disps(c) -> torch.Tensor:
    """Ground-truth grid inverse depths (N,h,w), the initial value where there is none (sky)."""
    return torch.where(c.disps_gt > 0, c.disps_gt, torch.full_like(c.disps_gt, DISP_INIT))


def targets_at_truth(model, c, iters: int):
    """Targets (E,h,w,2) and weights (E,h,w,2) after ``iters`` operator iterations at the ground-truth state."""
    coords1, _ = projective_transform(c.G_gt, truth_disps(c), grid_intrinsics(c.intr), c.ii, c.jj)
    return held_revisions(model, c.images, c.ii, c.jj, coords1, iters)[-1]


def solve_fixed(c, G, disps, target, weight, fixed_poses: int) -> torch.Tensor:
    """Poses (N,4,4) after ``SOLVE_STEPS`` DBA steps from (G, disps) on targets and weights held fixed."""
    for _ in range(SOLVE_STEPS):
        G, disps = dba_step(G, disps, grid_intrinsics(c.intr), c.ii, c.jj, fixed_poses, target, weight)
    return G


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
            G = solve_fixed(c, c.G0, c.disps0, target, weight, s.fixed_poses)
            # the same targets solved from the truth: whether the optimum itself, not convergence, is off
            G_truth = solve_fixed(c, c.G_gt, truth_disps(c), target, weight, s.fixed_poses)
            seen = c.valid_gt > 0
            w_mean = weight.mean(-1)
            loop = run_clip(model, c.images, c.intr, c.G0, c.disps0, c.ii, c.jj, s.fixed_poses, s.iters).states[-1]
            rows.append({"pose_err_init": float(free_pose_translation_error(c.G0, c.G_gt, s.fixed_poses)),
                         "pose_err_loop": float(free_pose_translation_error(loop.G, c.G_gt, s.fixed_poses)),
                         "pose_err_fixed_point": float(free_pose_translation_error(G, c.G_gt, s.fixed_poses)),
                         "pose_err_fixed_point_from_truth": float(free_pose_translation_error(G_truth, c.G_gt,
                                                                                              s.fixed_poses)),
                         # mean w^r where the point is occluded or leaves the view, against where it is seen
                         "weight_unseen": float(w_mean[~seen].mean()) if bool((~seen).any()) else float("nan"),
                         "weight_seen": float(w_mean[seen].mean()),
                         "target_epe_at_truth_grid_px": float(flow_epe(target, c.coords_gt, c.valid_gt)),
                         "target_epe_loop_grid_px": float(flow_epe(loop.target, c.coords_gt, c.valid_gt))})
    keys = rows[0].keys()
    out = {"weights": args.weights, "step": ck.get("step"), "clips": len(rows),
           "mean": {k: float(np.nanmean([r[k] for r in rows])) for k in keys},
           "median": {k: float(np.nanmedian([r[k] for r in rows])) for k in keys}, "per_clip": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    for k in keys:
        print(f"{k:>28}: mean {out['mean'][k]:.3f}  median {out['median'][k]:.3f}")


if __name__ == "__main__":
    main()
