"""Stage 0 (optional warm-up, not in the paper): the update operator refines its own targets, RAFT style.

Why: in the DBA loop the correspondences fed back to the GRU are those induced by the solver's poses and
depths, so at CPU budgets (a few thousand clips) the operator learns to trust them: from ground-truth
correspondences shifted by 1 grid px, the first revision of a stage-1 operator moved its targets only about
a third of the way back (``launch_scripts/bench_flow_contraction.py``), and the DBA then settled on the
wrong poses. Here the starting correspondences are induced by perturbed
ground-truth poses and depths (and, for a share of the edges' clips, by the training initialisation), each
iteration starts from the previous targets (no solver), and every iteration's targets are supervised against
the ground truth. Stage 1 then trains the whole loop through the DBA mirror from these weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import lie_torch as lie
from ..clip_solver import DISP_INIT, grid_intrinsics, in_precision, motion_input
from ..net.model import DVINet
from ..projective import coords_grid, projective_transform
from .data import ClipTensors
from .losses import ITER_DECAY, flow_epe

TRAIN_INIT_SHARE = 0.3
"""Share of clips that start from the training initialisation (free poses at the last fixed one, constant
inverse depth), as stage 1 does; the rest start from perturbed ground truth."""
POSE_JITTER_M = 0.08  # std of the translation perturbation of every non-first frame (metres)
POSE_JITTER_RAD = 0.02  # std of the rotation perturbation (about 1 degree)
DISP_LOG_JITTER = 0.3  # std of the log-factor applied to each cell's inverse depth


@dataclass
class FlowPretrainSettings:
    iters: int = 15
    train_init_share: float = TRAIN_INIT_SHARE
    net_dtype: torch.dtype | None = None  # see frontend.clip_solver.NET_DTYPES


def start_coords(clip: ClipTensors, gen: torch.Generator, share: float = TRAIN_INIT_SHARE
                 ) -> torch.Tensor:
    """Starting correspondences (E,h,w,2) induced by perturbed ground truth (or by the training init).

    Frame 0 stays put (its pose only sets the gauge); the others get an SE(3) jitter; every cell's inverse
    depth a log-normal factor (cells without ground-truth depth start at ``DISP_INIT``)."""
    intr = grid_intrinsics(clip.intr)
    if float(torch.rand((), generator=gen)) < share:
        G, d = clip.G0, clip.disps0
    else:
        n = clip.G_gt.shape[0]
        xi = torch.cat([POSE_JITTER_M * torch.randn(n, 3, generator=gen),
                        POSE_JITTER_RAD * torch.randn(n, 3, generator=gen)], -1).to(clip.G_gt.dtype)
        xi[0] = 0.0
        G = lie.retract(clip.G_gt, xi)
        base = torch.where(clip.disps_gt > 0, clip.disps_gt, torch.full_like(clip.disps_gt, DISP_INIT))
        d = base * torch.exp(DISP_LOG_JITTER * torch.randn(base.shape, generator=gen)).to(base.dtype)
    coords, _ = projective_transform(G, d, intr, clip.ii, clip.jj)
    return coords


def flow_refine_loss(model: DVINet, clip: ClipTensors, gen: torch.Generator,
                     s: FlowPretrainSettings | None = None) -> tuple[torch.Tensor, dict]:
    """Decayed sum over iterations of the targets' end-point error (grid px) against the ground truth.

    Returns (loss, metrics): ``start_epe`` of the starting correspondences, ``target_epe`` after the last
    iteration (both over ground-truth-valid points)."""
    s = s or FlowPretrainSettings()
    if clip.coords_gt is None:
        raise ValueError("flow pre-training needs ground-truth depth (correspondences)")
    enc = in_precision(s.net_dtype, clip.images.dtype, model.encode, clip.images, appearance=False)
    corr_fn = model.correlation(enc, clip.ii, clip.jj)
    E, h, w = clip.coords_gt.shape[:3]
    coords0 = coords_grid(h, w, clip.images.dtype, clip.images.device).expand(E, h, w, 2)
    coords1 = start_coords(clip, gen, s.train_init_share).to(clip.images.device)
    v = clip.valid_gt
    start = flow_epe(coords1, clip.coords_gt, v)
    net, inp = enc.net0[clip.ii], enc.inp[clip.ii]
    static = in_precision(s.net_dtype, inp.dtype, model.update.static_terms, inp)
    total = clip.coords_gt.new_zeros(())
    for it in range(s.iters):
        coords1 = coords1.detach()
        # no solver: each iteration starts at the previous targets, so the residual input is zero
        net, delta, _, _, _ = in_precision(s.net_dtype, clip.images.dtype, model.update, net, inp, corr_fn(coords1),
                                           motion_input(coords0, coords1), static)
        target = coords1 + delta.permute(0, 2, 3, 1)
        err = flow_epe(target, clip.coords_gt, v)
        total = total + ITER_DECAY ** (s.iters - 1 - it) * err
        coords1 = target
    return total, {"start_epe": float(start), "target_epe": float(err.detach())}
