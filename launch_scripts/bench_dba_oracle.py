"""What the DBA mirror makes of ground-truth correspondences plus i.i.d. noise (no network).

On held-out synthetic clips (the `eval-clips` protocol: first two poses fixed, the rest initialised at the
second, constant inverse depth), the targets are the ground-truth correspondences plus Gaussian noise of
std sigma (grid px, per axis), weighted uniformly; the pose error after the solver is written to JSON. It
bounds what a network whose flow errors are that large, but uncorrelated, could reach.

Each row also has ``rot_scale_final``: the free frames' turn along the true axis as a fraction of the true
turn, pooled over clips (:func:`frontend.evaluate_clips.free_pose_rotation_scale_terms`). Unbiased noise
makes the joint depth-and-pose least squares under-turn (each inverse depth is seen by a few edges only),
more so as the noise grows against the parallax; a VIO's gyro-bias estimate absorbs such a steady
shrinkage. ``--dataset`` takes the clips from a recording with depth instead (``eval-clips``' evenly spaced
clips, ``--frame-step`` frames apart), e.g. one of our rendered flights.

    python launch_scripts/bench_dba_oracle.py --clips 12 --sigmas 0.05,0.1,0.2,0.3 [--resolution 320x192]
    python launch_scripts/bench_dba_oracle.py --dataset SEQ --resolution 320x192 --clips 24 --out F

At another ``--resolution`` the clips are rendered at that size (the generator's flow range in grid pixels
of that size), so a grid pixel is a smaller angle and a frame has more grid points.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from dvi_slam.resolution import parse_resolution, resolution_text, stride_error
from frontend.clip_solver import grid_intrinsics
from frontend.dba import DbaSettings, dba_step
from frontend.evaluate_clips import ClipEvalSettings, dataset_clips, free_pose_rotation_scale_terms, synthetic_clips
from frontend.net.model import ENCODER_STRIDE
from frontend.train.losses import free_pose_translation_error

SOLVER_STEPS = 30  # as many DBA steps as 15 iterations of 2 in the clip loop
NOISE_SEED = 0


def oracle(clips, sigma: float, gen: torch.Generator) -> tuple[list[float], list[float], float]:
    """(initial, final) free-pose errors (m) per clip for targets = ground truth + N(0, sigma^2), and the
    final rotation scale pooled over the clips."""
    init, final, num, den = [], [], 0.0, 0.0
    for c in clips:
        intr = grid_intrinsics(c.intr)
        target = c.coords_gt + sigma * torch.randn(c.coords_gt.shape, generator=gen)
        weight = c.valid_gt[..., None].expand(-1, -1, -1, 2).contiguous().to(target.dtype)
        G, d = c.G0, c.disps0
        for _ in range(SOLVER_STEPS):
            G, d = dba_step(G, d, intr, c.ii, c.jj, 2, target, weight, None, None, DbaSettings())
        init.append(float(free_pose_translation_error(c.G0, c.G_gt, 2)))
        final.append(float(free_pose_translation_error(G, c.G_gt, 2)))
        n, d_ = free_pose_rotation_scale_terms(G, c.G_gt, 2)
        num, den = num + n, den + d_
    return init, final, num / den


def check_clip_size(size: tuple[int, int], ap: argparse.ArgumentParser) -> tuple[int, int]:
    """``size`` (width, height) when both are multiples of the encoder stride, else a usage error."""
    bad = stride_error(size, ENCODER_STRIDE)
    if bad:
        ap.error(bad)
    return size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clips", type=int, default=12)
    ap.add_argument("--sigmas", default="0.05,0.1,0.2,0.3", help="comma-separated noise std (grid px)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--resolution", type=parse_resolution, default=None,
                    help="WxH of the clips, multiples of 8 (default: the clip evaluation's, 160x96)")
    ap.add_argument("--dataset", default=None, help="clips of this recording (it needs depth) instead of rendered ones")
    ap.add_argument("--frame-step", type=int, default=None, help="--dataset: frames between a clip's frames")
    ap.add_argument("--out", default=None,
                    help="JSON file (default: logs/dba_oracle.json, logs/dba_oracle_WxH.json at another size)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    s = ClipEvalSettings(clips=args.clips)
    if args.frame_step is not None:
        s.frame_step = args.frame_step
    if args.resolution is not None:
        s.width, s.height = check_clip_size(args.resolution, ap)
    size = resolution_text((s.width, s.height))
    default_out = "logs/dba_oracle.json" if args.resolution is None else f"logs/dba_oracle_{size}.json"
    out = args.out or default_out
    if args.dataset is not None and args.out is None:
        ap.error("--dataset needs --out (the default logs are the rendered clips')")
    clips = synthetic_clips(s) if args.dataset is None else dataset_clips(args.dataset, s)
    if any(c.coords_gt is None for c in clips):
        ap.error(f"{args.dataset}: the oracle needs depth for ground-truth correspondences")
    gen = torch.Generator().manual_seed(NOISE_SEED)
    rows = []
    for sigma in (float(x) for x in args.sigmas.split(",")):
        init, final, rot_scale = oracle(clips, sigma, gen)
        rows.append({"sigma_grid_px": sigma, "pose_err_init": float(np.mean(init)),
                     "pose_err_final": float(np.mean(final)), "pose_err_final_median": float(np.median(final)),
                     "reduction": float(np.mean(init) / np.mean(final)), "rot_scale_final": rot_scale})
        print(f"sigma {sigma}: {rows[-1]['pose_err_init']:.3f} -> {rows[-1]['pose_err_final']:.3f} m "
              f"({rows[-1]['reduction']:.1f}x), rotation scale {rot_scale:.4f}", flush=True)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    summary = {"clips": len(clips), "resolution": size, "dataset": args.dataset or "synthetic (held out)",
               "frame_step": s.frame_step if args.dataset else None, "rows": rows}
    Path(out).write_text(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
