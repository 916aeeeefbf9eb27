"""Training augmentation: random kicks to the solver's state inside the iteration loop (not in the paper).

Why: with the solver in the loop the GRU's hidden state learns that, after a few iterations, the
correspondences it is fed are right, and it stops correcting them. Held-out clips then settle where the
network's targets agree with a wrong state (``launch_scripts/bench_flow_contraction.py``: holding shifted
correspondences fixed, the target error *grew* with the iterations). Kicking the free poses and the inverse
depths at random iterations makes "the state can be wrong at any iteration" true in training, so the
operator has to keep reading the correlation volume. Evaluation and inference never kick.

A kick retracts each free pose by a Gaussian twist and scales each inverse depth by a log-normal factor;
the size of each kick is drawn log-uniformly between ``min_scale`` and 1 times the standard deviations, so
sub-pixel errors (where the anchoring hurts) are sampled as often as large ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import lie_torch as lie

KICK_POSE_M = 0.08  # translation std of a full-size kick (metres), as the stage-0 starts
KICK_POSE_RAD = 0.02  # rotation std (about 1 degree)
KICK_DISP_LOG = 0.3  # std of the log-factor on each inverse depth
KICK_MIN_SCALE = 0.1  # smallest kick, relative to the stds above
KICK_QUIET_LAST = 4  # no kicks in the last iterations: the final state is scored on convergence


@dataclass
class StateKicks:
    """Per-iteration state perturbation for :func:`frontend.clip_solver.run_clip` (its ``perturb`` hook).

    Attributes:
        prob: probability of a kick at each eligible iteration (iterations 1 .. iters-1-quiet_last).
        n_fixed: poses never kicked (the gauge).
        iters: the clip's iteration count; gen: the random source (seeded per clip, so resume is exact).
    """

    prob: float
    n_fixed: int
    iters: int
    gen: torch.Generator
    min_scale: float = KICK_MIN_SCALE
    quiet_last: int = KICK_QUIET_LAST

    def __call__(self, it: int, G: torch.Tensor, disps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """State at the start of iteration ``it``: G (N,4,4) camera-from-world, disps (N,h,w) -> kicked copies
        (the inputs themselves when there is no kick). Each eligible iteration takes two uniform draws (kick or
        not, size) and a kick its twists and depth factors: the stream never depends on the state."""
        if it < 1 or it >= self.iters - self.quiet_last:
            return G, disps
        draw = torch.rand(2, generator=self.gen)
        if float(draw[0]) >= self.prob:
            return G, disps
        scale = math.exp(math.log(self.min_scale) * float(draw[1]))
        return kick_state(G, disps, self.n_fixed, self.gen, scale)


def kick_state(G: torch.Tensor, disps: torch.Tensor, n_fixed: int, gen: torch.Generator, scale: float
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Free poses (index >= ``n_fixed``) retracted by N(0, scale*KICK_POSE_*) twists; every inverse depth times
    exp(N(0, scale*KICK_DISP_LOG)). Returns new (G (N,4,4), disps (N,h,w)); the inputs are not modified."""
    n = G.shape[0]
    xi = torch.cat([KICK_POSE_M * torch.randn(n, 3, generator=gen),
                    KICK_POSE_RAD * torch.randn(n, 3, generator=gen)], -1) * scale
    xi[:n_fixed] = 0.0
    G_new = lie.retract(G, xi.to(device=G.device, dtype=G.dtype))
    factor = torch.exp(scale * KICK_DISP_LOG * torch.randn(disps.shape, generator=gen))
    return G_new, disps * factor.to(device=disps.device, dtype=disps.dtype)
