"""Training losses: 10 L_pose + 0.05 L_flow + 0.01 L_repro + 0.01 L_metric (DESIGN.md section 5).

``L_flow`` is DROID's: the end-point error of the correspondences *induced* by the DBA's poses and depths,
so the network's targets are supervised only through the solver. Optionally (``target_flow`` > 0, off by
default) the targets themselves are also supervised against the ground truth, RAFT style: on CPU budgets
that speeds up learning the flow, which the induced loss constrains weakly across the epipolar line.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import lie_torch as lie
from ..clip_solver import IterationState
from ..dba import grid_to_full, sample_at_grid, sample_frames

ITER_DECAY = 0.9  # later iterations weigh more: gamma^(K-1-k)


@dataclass
class LossWeights:
    pose: float = 10.0
    # L_pose = translation error (m) + rotation * rotation error (rad); 1 is DROID's (and the paper's) sum.
    # A clip's rotation error is a fifth of its L_pose at 1, while a VIO turns every later position by it
    rotation: float = 1.0
    flow: float = 0.05
    repro: float = 0.01
    metric: float = 0.01
    target_flow: float = 0.0  # auxiliary, not in the paper (see the module notes)
    feature_gn: float = 0.0  # stage 2, auxiliary, not in the paper: see frontend.train.feature_loss


def relative_pose_error(G: torch.Tensor, G_gt: torch.Tensor, ii, jj) -> tuple[torch.Tensor, torch.Tensor]:
    """Translation (m) and rotation (rad) error (E,) of relative poses G_j G_i^-1 against ground truth."""
    Gij = G[jj] @ lie.inv(G[ii])
    Tij = G_gt[jj] @ lie.inv(G_gt[ii])
    D = Tij @ lie.inv(Gij)
    return D[:, :3, 3].norm(dim=-1), lie.so3_log(D[:, :3, :3]).norm(dim=-1)


def camera_centre_errors(G: torch.Tensor, G_gt: torch.Tensor) -> torch.Tensor:
    """(N,) camera-centre error (m) of each frame, poses camera-from-world (N,4,4)."""
    return (lie.inv(G)[:, :3, 3] - lie.inv(G_gt)[:, :3, 3]).norm(dim=-1)


def free_pose_translation_error(G: torch.Tensor, G_gt: torch.Tensor, n_fixed: int) -> torch.Tensor:
    """Mean camera-centre error (m) of the free frames (absolute, the gauge is fixed by the first poses)."""
    return camera_centre_errors(G, G_gt)[n_fixed:].mean()


def flow_epe(coords: torch.Tensor, coords_gt: torch.Tensor, valid_gt: torch.Tensor) -> torch.Tensor:
    """Mean end-point error (grid pixels) over ground-truth-valid points."""
    epe = (coords - coords_gt).norm(dim=-1)
    return (epe * valid_gt).sum() / valid_gt.sum().clamp_min(1.0)


def clip_loss(states: list[IterationState], G_gt, coords_gt, valid_gt, ii, jj, app=None,
              weights: LossWeights | None = None) -> tuple[torch.Tensor, dict]:
    """Decayed sum over iterations of the weighted losses; returns (loss, metrics of the last iteration)."""
    wts = weights or LossWeights()
    K = len(states)
    total = coords_gt.new_zeros(())
    metrics = {}
    h, w = coords_gt.shape[1:3]
    use_metric = app is not None and wts.metric > 0
    fi = sample_at_grid(app, ii, h, w) if use_metric else None  # the source side is the same every iteration
    for k, st in enumerate(states):
        g = ITER_DECAY ** (K - 1 - k)
        te, re = relative_pose_error(st.G, G_gt, ii, jj)
        l_pose = (te + wts.rotation * re).mean()
        l_flow = flow_epe(st.coords, coords_gt, valid_gt * st.valid)
        l_repro = ((st.target - st.coords).norm(dim=-1) * st.valid).sum() / st.valid.sum().clamp_min(1.0)
        l_metric = coords_gt.new_zeros(())
        if use_metric:
            fj = sample_frames(app, jj, grid_to_full(st.coords))
            l_metric = ((fi - fj).abs().mean(-1) * st.valid).sum() / st.valid.sum().clamp_min(1.0)
        loss = wts.pose * l_pose + wts.flow * l_flow + wts.repro * l_repro + wts.metric * l_metric
        l_target = coords_gt.new_zeros(())
        if wts.target_flow > 0:
            l_target = flow_epe(st.target, coords_gt, valid_gt)
            loss = loss + wts.target_flow * l_target
        total = total + g * loss
        if k == K - 1:
            metrics = {k: float(v.detach()) for k, v in (("pose", l_pose), ("flow_epe", l_flow), ("repro", l_repro),
                       ("metric", l_metric), ("trans_err", te.mean()), ("rot_err", re.mean()),
                       ("target_epe", l_target))}
    return total, metrics
