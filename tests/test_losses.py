"""The training losses' pose term: translation and weighted rotation error of the relative poses."""

from __future__ import annotations

import pytest
import torch

from frontend import lie_torch as lie
from frontend.clip_solver import IterationState
from frontend.train.losses import LossWeights, clip_loss

N_FRAMES, GRID_H, GRID_W = 3, 4, 5
TURN_RAD = 0.02  # the last frame's extra rotation about its optical axis


def _state(G: torch.Tensor, coords: torch.Tensor) -> IterationState:
    E = coords.shape[0]
    ones = torch.ones(E, GRID_H, GRID_W)
    return IterationState(G, torch.ones(N_FRAMES, GRID_H, GRID_W), coords, ones, coords.clone(),
                          torch.ones(E, GRID_H, GRID_W, 2), ones, torch.ones(E), 0.0, coords.clone(), ones)


@pytest.mark.parametrize("rotation", [0.0, 1.0, 10.0])
def test_the_rotation_weight_scales_the_rotation_part_of_the_pose_loss(rotation):
    G_gt = torch.eye(4).repeat(N_FRAMES, 1, 1)
    G_gt[:, :3, 3] = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]])
    G = G_gt.clone()
    G[2, :3, :3] = lie.so3_exp(torch.tensor([0.0, 0.0, TURN_RAD])) @ G[2, :3, :3]
    ii, jj = torch.tensor([0, 1, 2]), torch.tensor([2, 2, 0])
    coords = torch.zeros(len(ii), GRID_H, GRID_W, 2)
    weights = LossWeights(flow=0.0, repro=0.0, metric=0.0, target_flow=0.0, rotation=rotation)
    loss, metrics = clip_loss([_state(G, coords)], G_gt, coords, torch.ones(len(ii), GRID_H, GRID_W), ii, jj,
                              weights=weights)
    # every edge touches frame 2, so each edge's relative rotation is off by the turn
    assert metrics["rot_err"] == pytest.approx(TURN_RAD, rel=1e-4)
    assert metrics["pose"] == pytest.approx(metrics["trans_err"] + rotation * metrics["rot_err"], rel=1e-5)
    assert float(loss) == pytest.approx(weights.pose * metrics["pose"], rel=1e-5)
