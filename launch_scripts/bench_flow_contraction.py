"""How far the update operator pulls shifted correspondences back to the truth (no solver in the loop).

For held-out synthetic clips, every edge's ground-truth correspondences are shifted by a fixed offset (a
random direction per edge) and held there while the GRU iterates; the target error after each iteration is
written to JSON. A perfect operator reports about 0 for every offset within its correlation radius; one that
trusts the correspondences it is fed reports about the offset itself.

    python launch_scripts/bench_flow_contraction.py --weights checkpoints/stage1/last.pt --clips 12
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from frontend.clip_solver import held_revisions
from frontend.evaluate_clips import settings_for_checkpoint, synthetic_clips
from frontend.train.trainer import load_model

OFFSETS_GRID_PX = (0.0, 0.25, 0.5, 1.0, 2.0)
REPORTED_ITERS = (0, 2, 5, 9)
DIRECTION_SEED = 1


def contraction(model, clips, offsets, iters: int) -> dict:
    """{offset: [mean target error (grid px) after iteration k for k < iters]} over the clips."""
    gen = torch.Generator().manual_seed(DIRECTION_SEED)
    out = {}
    for off in offsets:
        errs = np.zeros((len(clips), iters))
        for n, c in enumerate(clips):
            with torch.no_grad():
                d = torch.randn(c.coords_gt.shape[0], 1, 1, 2, generator=gen)
                coords1 = c.coords_gt + off * d / d.norm(dim=-1, keepdim=True)
                v = c.valid_gt
                for it, (target, _) in enumerate(held_revisions(model, c.images, c.ii, c.jj, coords1, iters)):
                    e = (target - c.coords_gt).norm(dim=-1)
                    errs[n, it] = float((e * v).sum() / v.sum())
        out[str(off)] = errs.mean(0).round(4).tolist()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--clips", type=int, default=12)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="logs/flow_contraction.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, ck = load_model(args.weights)
    tc = ck.get("train_config", {})
    s = settings_for_checkpoint(ck, clips=args.clips)
    res = contraction(model, synthetic_clips(s), OFFSETS_GRID_PX, args.iters)
    out = {"weights": args.weights, "step": ck.get("step"), "stage": tc.get("stage"), "clips": args.clips,
           "target_err_grid_px_by_offset": res}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    for off, e in res.items():
        print(f"offset {off} grid px: target error " + " ".join(f"it{k}={e[k]:.3f}" for k in REPORTED_ITERS
                                                                  if k < len(e)))


if __name__ == "__main__":
    main()
