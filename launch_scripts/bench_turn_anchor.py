"""Does the learned clip solve under-turn because of where it starts, or is the short turn its fixed point?

Each clip (``eval-clips``' evenly spaced clips of ``--dataset``, or held-out synthetic ones) is solved by the
network + DBA loop several times: from the training initialisation (free frames at the last fixed one) and from
the ground-truth poses with their turn from the first frame scaled by each ``--factors`` value (camera centres
kept, :func:`frontend.evaluate_clips.scaled_turn`), always from constant inverse depth. If the final rotation
scale follows the start, the loop is anchored to its initialisation (a VIO's gyro prediction would then carry
its own bias); if every start ends at the same scale, the short turn is where network and solver agree.

From the unscaled ground-truth start it also reports ``alpha_target`` / ``alpha_state``: the w^r-weighted
component of the final target's (and the final state's projected) correspondence error along each edge's
rotation-only flow field, as a fraction of that field. A value near zero with a rotation scale below 1 means
the short turn barely changes the projections: it is traded against translation and depth along a weakly
observed direction rather than read from a shrunk flow.

    python launch_scripts/bench_turn_anchor.py --weights checkpoints/stage2_320l/last.pt \\
        --dataset out/bench_compare/synth_slow_s1 --clips 24 --out logs/rotation_scale/turn_anchor_slow_s1.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from frontend.clip_solver import grid_intrinsics, run_clip
from frontend.dba import DbaSettings
from frontend.evaluate_clips import (dataset_clips, free_pose_rotation_scale_terms, median_ratio, pooled_ratio,
                                     scaled_turn, settings_for_checkpoint, synthetic_clips)
from frontend.projective import coords_grid, projective_transform
from frontend.train.losses import free_pose_translation_error
from frontend.train.trainer import load_model


def rotation_flow(G: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, ii, jj) -> torch.Tensor:
    """(E,h,w,2) grid flow each edge's relative rotation alone induces (translations zeroed: depth-free)."""
    Gr = G.clone()
    Gr[:, :3, 3] = 0
    coords, _ = projective_transform(Gr, disps, intr, ii, jj)
    h, w = disps.shape[-2:]
    return coords - coords_grid(h, w, coords.dtype, coords.device).expand_as(coords)


def component_along(err: torch.Tensor, field: torch.Tensor, weight: torch.Tensor) -> tuple[float, float]:
    """(sum w err.field, sum w field.field) over all points: their ratio is err's weighted share of field."""
    return float((weight * err * field).sum()), float((weight * field * field).sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--dataset", default=None, help="a recording with ground truth (default: held-out synthetic clips)")
    ap.add_argument("--clips", type=int, default=24)
    ap.add_argument("--frame-step", type=int, default=None, help="--dataset: frames between a clip's frames")
    ap.add_argument("--fm", default="learned", choices=("off", "fixed", "schedule", "learned"))
    ap.add_argument("--factors", default="0.97,1.0,1.03", help="comma-separated turn scales of the GT start")
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    factors = [float(x) for x in args.factors.split(",")]
    model, ck = load_model(args.weights)
    values = dict(clips=args.clips, iters=args.iters, fm_mode=args.fm)
    if args.frame_step is not None:
        values["frame_step"] = args.frame_step
    s = settings_for_checkpoint(ck, **values)
    clips = synthetic_clips(s) if args.dataset is None else dataset_clips(args.dataset, s)
    n_fixed = s.fixed_poses
    starts = ["training_init"] + [f"gt_turn_x{f:g}" for f in factors]
    scale = {k: [] for k in starts}
    alpha_t, alpha_s, per_clip = [], [], []
    with torch.no_grad():
        for c in tqdm(clips, desc="clips"):
            row = {}
            for name, f in zip(starts, [None] + factors):
                G0 = c.G0 if f is None else scaled_turn(c.G_gt.double(), f).to(c.G_gt.dtype)
                G0 = G0.clone()
                G0[:n_fixed] = c.G_gt[:n_fixed]
                res = run_clip(model, c.images, c.intr, G0, c.disps0, c.ii, c.jj, n_fixed, s.iters, fm_mode=s.fm_mode,
                               settings=DbaSettings(fm_gate_px=s.fm_gate_px))
                last = res.states[-1]
                terms = free_pose_rotation_scale_terms(last.G, c.G_gt, n_fixed)
                scale[name].append(terms)
                row[name] = {"rot_scale_init": float(np.divide(*free_pose_rotation_scale_terms(G0, c.G_gt, n_fixed))),
                             "rot_scale_final": terms[0] / terms[1],
                             "pose_err_final": float(free_pose_translation_error(last.G, c.G_gt, n_fixed))}
                if f == 1.0 and c.coords_gt is not None:
                    field = rotation_flow(c.G_gt, c.disps0, grid_intrinsics(c.intr), c.ii, c.jj)
                    wgt = last.w_r * c.valid_gt[..., None]
                    alpha_t.append(component_along(last.target - c.coords_gt, field, wgt))
                    alpha_s.append(component_along(last.coords - c.coords_gt, field, wgt))
                    row[name]["alpha_target"] = alpha_t[-1][0] / alpha_t[-1][1]
                    row[name]["alpha_state"] = alpha_s[-1][0] / alpha_s[-1][1]
            per_clip.append(row)
    summary = {"weights": args.weights, "step": ck.get("step"), "dataset": args.dataset or "synthetic (held out)",
               "clips": len(clips), "resolution": f"{s.width}x{s.height}", "frame_step": s.frame_step if args.dataset else None,
               "fm_mode": s.fm_mode, "iters": s.iters,
               "rot_scale_final_pooled": {k: pooled_ratio(v) for k, v in scale.items()},
               "rot_scale_final_median": {k: median_ratio(v) for k, v in scale.items()},
               "alpha_target_pooled": pooled_ratio(alpha_t),
               "alpha_state_pooled": pooled_ratio(alpha_s),
               "per_clip": per_clip}
    for k in starts:
        print(f"{k}: rotation scale {summary['rot_scale_final_pooled'][k]:.4f} pooled, "
              f"{summary['rot_scale_final_median'][k]:.4f} median", flush=True)
    if alpha_t:
        print(f"alpha target {summary['alpha_target_pooled']:+.5f}, state {summary['alpha_state_pooled']:+.5f}")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
