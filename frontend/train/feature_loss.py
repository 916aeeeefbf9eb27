"""A Gauss-Newton loss for the appearance features (auxiliary, not in the paper; GN-Net's idea).

Why: the paper's ``L_metric`` (the feature residual ``|F_i(x_i) - F_j(x_j)|`` at the estimated
correspondences) is smallest for constant features, and our U-Net collapsed to exactly that: after stage 2
its maps' spatial spread was about 0.0016 per channel against 0.13 between the channels' means
(``launch_scripts/bench_fm_optimum.py``, ``logs/fm_optimum_stage3_320b.json``), so the feature-metric factor
held almost no information. This loss asks instead for what the DBA needs of the features: from a
correspondence shifted off the ground truth, one Gauss-Newton step on the feature residual (the same
residual, bilinear samples and central-difference gradients as :func:`frontend.dba.linearise`) should land
on the ground truth. Constant features cannot move the point, so they score the shift itself; informative
ones can land nearer (or, outside their basin, further: the raw image lands about 6 px away from a 3 px
shift on 320x192 clips).

Limits: the step is scale-free (the damping is relative), so the loss does not resist a shrinking
amplitude, which the DBA's rows do feel; and ``valid_gt`` marks points inside frame j, not occlusion, so
occluded points are trained to match their occluder.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..dba import FM_BASIN_PX, appearance_maps, grid_to_full, sample_at_grid, sample_frames

MAX_OFFSET_PX = FM_BASIN_PX
"""Largest shift (full-resolution pixels, each axis) of the starting correspondence: half a grid cell, about
the flow error the loop leaves (0.2-0.5 grid pixels). The DBA's feature-metric gate uses the same radius."""
RELATIVE_DAMPING = 0.01  # of the mean diagonal of each point's 2x2 Gauss-Newton matrix (scale-free step)
HUBER_PX = 1.0  # quadratic below, linear above (full-resolution pixels)
CAP_FACTOR = 3.0  # landing errors above CAP_FACTOR * MAX_OFFSET_PX count as that (a wild step adds nothing)


@dataclass
class FeatureGnResult:
    """loss: scalar; start_px / landing_px: mean distance (full-resolution pixels) of the shifted start and
    of the point after one step from the ground-truth correspondence, over the points used."""

    loss: torch.Tensor
    start_px: float
    landing_px: float

    def metrics(self) -> dict[str, float]:
        """The training log's columns of this loss."""
        return {"feature_gn": float(self.loss.detach()), "feature_start_px": self.start_px,
                "feature_landing_px": self.landing_px}


def feature_gn_loss(app: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, coords_gt: torch.Tensor,
                    valid_gt: torch.Tensor, gen: torch.Generator,
                    max_offset: float = MAX_OFFSET_PX) -> FeatureGnResult:
    """One Gauss-Newton step per grid point of every edge, from a shifted ground-truth correspondence.

    Args:
        app: (N,C,H,W) full-resolution appearance features; ii, jj: (E,) edges (source i, target j).
        coords_gt: (E,h,w,2) ground-truth correspondences in frame j (grid pixels); valid_gt: (E,h,w) 1 where
            the point has a depth and projects inside frame j (occlusion is not checked).
        gen: the shifts' random generator (seeded by the clip, so the loss is part of the data stream).
        max_offset: shifts are uniform in [-max_offset, max_offset] full-resolution pixels per axis.
    Returns:
        :class:`FeatureGnResult`; the loss is the mean Huber landing error (capped) over the valid points.
    """
    N, C, H, W = app.shape
    E, h, w = coords_gt.shape[:3]
    maps = appearance_maps(app)
    fi = sample_at_grid(maps.stacked, ii, h, w)[..., :C]  # (E,h,w,C) the DBA's source side
    x_gt = grid_to_full(coords_gt)
    shift = (torch.rand(E, h, w, 2, generator=gen, dtype=app.dtype) * 2 - 1).to(app.device) * max_offset
    x0 = x_gt + shift
    inside = ((x0[..., 0] >= 0) & (x0[..., 0] <= W - 1) & (x0[..., 1] >= 0) & (x0[..., 1] <= H - 1))
    use = (valid_gt > 0) & inside
    at_j = sample_frames(maps.stacked, jj, x0)
    r = fi - at_j[..., :C]  # residual F_i(x_i) - F_j(x), as in the DBA
    g = torch.stack([at_j[..., C:2 * C], at_j[..., 2 * C:]], -1)  # (E,h,w,C,2) dF_j/dx
    A = g.transpose(-1, -2) @ g  # (E,h,w,2,2) Gauss-Newton matrix of the point (residual Jacobian is -g)
    lam = RELATIVE_DAMPING * A.diagonal(dim1=-2, dim2=-1).mean(-1) + torch.finfo(app.dtype).tiny ** 0.5
    A = A + lam[..., None, None] * torch.eye(2, dtype=app.dtype, device=app.device)
    b = (g.transpose(-1, -2) @ r[..., None])[..., 0]  # minimise |r - g dx|^2: A dx = g^T r
    step = torch.linalg.solve(A, b[..., None])[..., 0]
    err = (x0 + step - x_gt).norm(dim=-1)
    huber = torch.where(err < HUBER_PX, 0.5 * err ** 2 / HUBER_PX, err - 0.5 * HUBER_PX)
    cap = CAP_FACTOR * max_offset - 0.5 * HUBER_PX
    per_point = torch.minimum(huber, huber.new_tensor(cap))
    m = use.to(app.dtype)
    n = m.sum().clamp_min(1.0)
    loss = (per_point * m).sum() / n
    return FeatureGnResult(loss, float((shift.norm(dim=-1) * m).sum() / n), float((err.detach() * m).sum() / n))
