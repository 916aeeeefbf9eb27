"""Whether the appearance features can carry the feature-metric factor: its optimum and its basin.

For validation synthetic clips (at the checkpoint's training size), with the checkpoint's U-Net features and,
for reference, the raw grey image as the features:
- ``fm_from_truth``: pose error (m) after DBA steps on the feature-metric residual alone (w^f = 1), started
  at the ground-truth poses and grid inverse depths. Features whose optimum is the truth stay there.
- ``fm_refines_B``: the same steps started from where the re-projection-only loop ends (``B``).
- ``B_plus_fm``: those steps with the loop's last targets and w^r added (fm at w^f = 1 next to re-projection,
  gated by the re-projection misfit as in the loop: :func:`frontend.dba.fm_gate`).
- ``landing_px`` / ``start_px``: one Gauss-Newton step per point from ground-truth correspondences shifted by
  up to 4 full-resolution pixels (:func:`frontend.train.feature_loss.feature_gn_loss`), mean distance to the
  truth after and before.
- ``spread``: mean over channels of each feature map's spatial standard deviation (a collapsed U-Net gives
  constant maps), and ``offset_spread`` the spread of the channels' means.
Writes JSON with the per-clip values.

    python launch_scripts/bench_fm_optimum.py --weights checkpoints/stage3_320b/last.pt --clips 8
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from frontend.clip_solver import DISP_INIT, grid_intrinsics, run_clip
from frontend.dba import DbaSettings, appearance_maps, dba_step
from frontend.evaluate_clips import settings_for_checkpoint, synthetic_clips
from frontend.net.layers import normalise_images
from frontend.train.data import VALIDATION_SEED_START
from frontend.train.feature_loss import feature_gn_loss
from frontend.train.losses import free_pose_translation_error
from frontend.train.trainer import load_model

SOLVE_STEPS = 20  # DBA steps on the fixed residuals (the error settles within about ten)
SHIFT_SEED = 1  # the shifted starts of the landing test, the same for every feature source


def solve(c, maps, G, disps, n_fixed: int, target=None, weight=None) -> torch.Tensor:
    """Poses (N,4,4) after ``SOLVE_STEPS`` DBA steps with the feature-metric term at w^f = 1 (and the
    re-projection term when ``target`` / ``weight`` are given)."""
    intr = grid_intrinsics(c.intr)
    ones = torch.ones(len(c.ii), *disps.shape[-2:], dtype=disps.dtype)
    for _ in range(SOLVE_STEPS):
        G, disps = dba_step(G, disps, intr, c.ii, c.jj, n_fixed, target, weight, maps, ones, DbaSettings())
    return G


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--clips", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="logs/fm_optimum.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, ck = load_model(args.weights)
    s = settings_for_checkpoint(ck, clips=args.clips)
    nf = s.fixed_poses
    rows = []
    with torch.no_grad():
        for c in synthetic_clips(s, VALIDATION_SEED_START):
            err = lambda G: float(free_pose_translation_error(G, c.G_gt, nf))  # noqa: E731
            truth = torch.where(c.disps_gt > 0, c.disps_gt, torch.full_like(c.disps_gt, DISP_INIT))
            loop = run_clip(model, c.images, c.intr, c.G0, c.disps0, c.ii, c.jj, nf, s.iters).states[-1]
            row = {"pose_err_init": err(c.G0), "B": err(loop.G)}
            unet = model.unet(normalise_images(c.images))
            for name, feats in (("unet", unet), ("image", c.images)):
                maps = appearance_maps(feats)
                gn = feature_gn_loss(feats, c.ii, c.jj, c.coords_gt, c.valid_gt, torch.Generator().manual_seed(SHIFT_SEED))
                row.update({f"{name}_fm_from_truth": err(solve(c, maps, c.G_gt, truth, nf)),
                            f"{name}_fm_refines_B": err(solve(c, maps, loop.G, loop.disps, nf)),
                            f"{name}_B_plus_fm": err(solve(c, maps, loop.G, loop.disps, nf, loop.target, loop.w_r)),
                            f"{name}_start_px": gn.start_px, f"{name}_landing_px": gn.landing_px,
                            f"{name}_spread": float(feats.std(dim=(2, 3)).mean()),
                            f"{name}_offset_spread": float(feats.mean(dim=(2, 3)).std(dim=1).mean())
                            if feats.shape[1] > 1 else 0.0})
            rows.append(row)
            print(json.dumps({k: round(v, 4) for k, v in row.items()}), flush=True)
    keys = rows[0].keys()
    out = {"weights": args.weights, "step": ck.get("step"), "clips": len(rows), "split": "validation",
           "solve_steps": SOLVE_STEPS,
           "mean": {k: float(np.mean([r[k] for r in rows])) for k in keys},
           "median": {k: float(np.median([r[k] for r in rows])) for k in keys}, "per_clip": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    for k in keys:
        print(f"{k:>24}: mean {out['mean'][k]:.4f}  median {out['median'][k]:.4f}")


if __name__ == "__main__":
    main()
