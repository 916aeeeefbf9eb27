"""The feature-metric factor's share of the pose information (frontend.factor_information)."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from frontend import lie_torch as lie
from frontend.clip_solver import ClipResult, IterationState
from frontend.dba import GRID_STRIDE, DbaSettings, appearance_maps, linearise
from frontend.factor_information import (REPROJECTION_ROWS, feature_metric_information_share,
                                         pose_information_traces)
from frontend.projective import projective_transform

pytestmark = pytest.mark.usefixtures("float64")

N, H, W, N_FIXED = 3, 4, 5, 1


def _problem(seed=0):
    g = torch.Generator().manual_seed(seed)
    intr = torch.tensor([5.0, 5.0, (W - 1) / 2, (H - 1) / 2])  # grid intrinsics
    xi = torch.cat([0.05 * torch.randn(N, 3, generator=g), 0.03 * torch.randn(N, 3, generator=g)], -1)
    xi[0] = 0
    G = lie.se3_exp(xi)
    disps = 0.4 + 0.3 * torch.rand(N, H, W, generator=g)
    ii, jj = map(torch.tensor, zip(*[(i, j) for i in range(N) for j in range(N) if i != j]))
    coords, _ = projective_transform(G, disps, intr, ii, jj)
    target = coords + 0.05 * torch.randn(coords.shape, generator=g)  # within the gate's basin
    weight = 0.2 + 0.8 * torch.rand(coords.shape, generator=g)
    yy, xx = torch.meshgrid(torch.arange(GRID_STRIDE * H, dtype=torch.float64),
                            torch.arange(GRID_STRIDE * W, dtype=torch.float64), indexing="ij")
    feats = torch.stack([torch.stack([torch.sin(0.09 * xx + 0.05 * yy + k), torch.cos(0.06 * xx - 0.08 * yy + k)])
                         for k in range(N)])
    fweight = 0.2 + 0.8 * torch.rand(coords.shape[:-1], generator=g)
    return G, disps, intr, ii, jj, target, weight, appearance_maps(feats), fweight


def _dense_reduced_trace(G, disps, intr, ii, jj, target, weight, maps, fweight, s, keep_rows):
    """The same quantity built densely: one Jacobian over (free poses, all inverse depths), then the Schur
    complement by a dense solve; rows outside ``keep_rows`` dropped."""
    r, Wt, Ji, Jj, Jz = linearise(G, disps, intr, ii, jj, target, weight, maps, fweight, s)
    E, P, K = Wt.shape
    nf = N - N_FIXED
    J = torch.zeros(E, P, K, 6 * nf + N * P)
    for e in range(E):
        i, j = int(ii[e]), int(jj[e])
        for blk, k in ((Ji[e], i), (Jj[e], j)):
            if k >= N_FIXED:
                J[e, :, :, 6 * (k - N_FIXED):6 * (k - N_FIXED + 1)] += blk
        for p in range(P):
            J[e, p, :, 6 * nf + i * P + p] = Jz[e, p]
    mask = torch.zeros(K)
    mask[keep_rows] = 1.0
    Jr = J.reshape(-1, J.shape[-1])
    w = (Wt * mask).reshape(-1)
    Hd = Jr.T @ (w[:, None] * Jr)
    Hd[6 * nf:, 6 * nf:] += s.eta * torch.eye(N * P)
    A, B, C = Hd[:6 * nf, :6 * nf], Hd[:6 * nf, 6 * nf:], Hd[6 * nf:, 6 * nf:]
    return float(torch.trace(A - B @ torch.linalg.solve(C, B.T)))


def test_pose_information_traces_match_a_dense_schur_complement():
    G, disps, intr, ii, jj, target, weight, maps, fweight = _problem()
    s = DbaSettings()
    t_r, t_f = pose_information_traces(G, disps, intr, ii, jj, N_FIXED, target, weight, maps, fweight, s)
    K = REPROJECTION_ROWS + maps.channels
    d_r = _dense_reduced_trace(G, disps, intr, ii, jj, target, weight, maps, fweight, s, slice(0, REPROJECTION_ROWS))
    d_f = _dense_reduced_trace(G, disps, intr, ii, jj, target, weight, maps, fweight, s, slice(REPROJECTION_ROWS, K))
    assert t_r > 0 and t_f > 0
    assert t_r == pytest.approx(d_r, rel=1e-9) and t_f == pytest.approx(d_f, rel=1e-9)
    # the feature-metric trace follows its scale and is zero when the factor is off
    t_r2, t_f2 = pose_information_traces(G, disps, intr, ii, jj, N_FIXED, target, weight, maps, fweight,
                                         replace(s, fm_scale=0.0))
    assert t_r2 == pytest.approx(t_r) and t_f2 == 0.0


def test_feature_metric_share_per_iteration_uses_the_iteration_start_and_its_scale():
    G, disps, intr, ii, jj, target, weight, maps, fweight = _problem(1)
    intr_full = torch.stack([intr[0] * GRID_STRIDE, intr[1] * GRID_STRIDE, (intr[2] + 0.5) * GRID_STRIDE - 0.5,
                             (intr[3] + 0.5) * GRID_STRIDE - 0.5])
    coords, valid = projective_transform(G, disps, intr, ii, jj)
    app = maps.stacked[:, :maps.channels]

    def state(scale):
        return IterationState(G, disps, coords, valid, target, weight, fweight, torch.ones(len(ii)), scale,
                              coords, valid)

    res = ClipResult([state(1.0), state(0.0), state(1.0)], app)
    shares = feature_metric_information_share(res, G, disps, intr_full, ii, jj, N_FIXED)
    t_r, t_f = pose_information_traces(G, disps, intr, ii, jj, N_FIXED, target, weight, maps, fweight,
                                       DbaSettings())
    assert shares[0] == pytest.approx(t_f / (t_r + t_f)) and shares[2] == pytest.approx(shares[0])
    assert shares[1] == 0.0 and 0.0 < shares[0] < 1.0
    with pytest.raises(ValueError, match="without the feature-metric factor"):
        feature_metric_information_share(ClipResult(res.states, None), G, disps, intr_full, ii, jj, N_FIXED)
