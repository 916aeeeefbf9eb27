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


def _dense_reduced_diagonal(G, disps, intr, ii, jj, target, weight, maps, fweight, s, keep_rows):
    """The same quantity built densely: one Jacobian over (free poses, all inverse depths), then the Schur
    complement by a dense solve; rows outside ``keep_rows`` dropped. Returns its diagonal (nf,6)."""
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
    return torch.diagonal(A - B @ torch.linalg.solve(C, B.T)).reshape(nf, 6)


def test_pose_information_traces_match_a_dense_schur_complement():
    G, disps, intr, ii, jj, target, weight, maps, fweight = _problem()
    s = DbaSettings()
    i_r, i_f = pose_information_traces(G, disps, intr, ii, jj, N_FIXED, target, weight, maps, fweight, s)
    K = REPROJECTION_ROWS + maps.channels
    for info, rows in ((i_r, slice(0, REPROJECTION_ROWS)), (i_f, slice(REPROJECTION_ROWS, K))):
        d = _dense_reduced_diagonal(G, disps, intr, ii, jj, target, weight, maps, fweight, s, rows)
        assert info.translation == pytest.approx(float(d[:, :3].sum()), rel=1e-9)
        assert info.rotation == pytest.approx(float(d[:, 3:].sum()), rel=1e-9)
        assert info.translation > 0 and info.rotation > 0
        assert info.total == pytest.approx(info.translation + info.rotation)
    # the feature-metric information follows its scale and is zero when the factor is off
    j_r, j_f = pose_information_traces(G, disps, intr, ii, jj, N_FIXED, target, weight, maps, fweight,
                                       replace(s, fm_scale=0.0))
    assert j_r.total == pytest.approx(i_r.total) and j_f.total == 0.0
    with pytest.raises(ValueError, match="re-projection term"):
        pose_information_traces(G, disps, intr, ii, jj, N_FIXED, None, None, maps, fweight, s)


def _intr_full(intr):
    return torch.stack([intr[0] * GRID_STRIDE, intr[1] * GRID_STRIDE, (intr[2] + 0.5) * GRID_STRIDE - 0.5,
                        (intr[3] + 0.5) * GRID_STRIDE - 0.5])


def test_feature_metric_share_per_iteration_uses_the_iteration_start_and_its_scale():
    G0, disps0, intr, ii, jj, target, weight, maps, fweight = _problem(1)
    app = maps.stacked[:, :maps.channels]
    g = torch.Generator().manual_seed(7)
    # three iterations ending at different states; iteration k must be evaluated where k-1 ended
    ends = []
    for k in range(3):
        xi = torch.cat([0.02 * torch.randn(N, 3, generator=g), 0.02 * torch.randn(N, 3, generator=g)], -1)
        xi[:N_FIXED] = 0
        ends.append((lie.se3_exp(xi) @ G0, disps0 * (1.0 + 0.2 * (k + 1))))
    scales = (1.0, 0.0, 1.0)
    states = []
    for (G, d), scale in zip(ends, scales):
        coords, valid = projective_transform(G, d, intr, ii, jj)
        states.append(IterationState(G, d, coords, valid, target, weight, fweight, torch.ones(len(ii)), scale,
                                     coords, valid))
    shares = feature_metric_information_share(ClipResult(states, app), G0, disps0, _intr_full(intr), ii, jj,
                                              N_FIXED)
    starts = [(G0, disps0)] + ends[:-1]
    for k, ((G, d), scale) in enumerate(zip(starts, scales)):
        i_r, i_f = pose_information_traces(G, d, intr, ii, jj, N_FIXED, target, weight, maps, fweight,
                                           replace(DbaSettings(), fm_scale=scale))
        assert shares["fm_information_share"][k] == pytest.approx(i_f.total / (i_r.total + i_f.total) if scale else 0.0)
        assert shares["fm_information_share_rotation"][k] == pytest.approx(
            i_f.rotation / (i_r.rotation + i_f.rotation) if scale else 0.0)
        assert shares["fm_information_share_translation"][k] == pytest.approx(
            i_f.translation / (i_r.translation + i_f.translation) if scale else 0.0)
    assert shares["fm_information_share"][1] == 0.0
    assert 0.0 < shares["fm_information_share"][0] < 1.0 and shares["fm_information_share"][0] != pytest.approx(
        shares["fm_information_share"][2])
    with pytest.raises(ValueError, match="without the feature-metric factor"):
        feature_metric_information_share(ClipResult(states, None), G0, disps0, _intr_full(intr), ii, jj, N_FIXED)
