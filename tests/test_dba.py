"""Torch DBA mirror: analytic Jacobians vs numerical differentiation, convergence, gradcheck."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from frontend import lie_torch as lie
from frontend.dba import FM_BASIN_PX, GRID_STRIDE, DbaSettings, dba_step, linearise, reprojection_cost
from frontend.projective import projective_transform

pytestmark = pytest.mark.usefixtures("float64")  # these checks need float64 (tests/conftest.py)


def _problem(seed=0, n=4, h=6, w=8, noise=0.0):
    g = torch.Generator().manual_seed(seed)
    intr = torch.tensor([6.0, 6.0, (w - 1) / 2, (h - 1) / 2])
    xi = torch.cat([0.15 * torch.randn(n, 3, generator=g), 0.05 * torch.randn(n, 3, generator=g)], -1)
    xi[0] = 0
    G = lie.se3_exp(xi)
    disps = 0.3 + 0.4 * torch.rand(n, h, w, generator=g)
    ii, jj = zip(*[(i, j) for i in range(n) for j in range(n) if i != j])
    return G, disps, intr, torch.tensor(ii), torch.tensor(jj), g


def test_se3_exp_log_and_adjoint():
    g = torch.Generator().manual_seed(1)
    xi = 0.3 * torch.randn(5, 6, generator=g)
    T = lie.se3_exp(xi)
    assert torch.allclose(lie.so3_log(T[:, :3, :3]), xi[:, 3:], atol=1e-9)
    assert torch.allclose(lie.inv(T) @ T, torch.eye(4).expand(5, 4, 4), atol=1e-12)
    eta = 0.1 * torch.randn(5, 6, generator=g)
    lhs = T @ lie.se3_exp(eta) @ lie.inv(T)
    rhs = lie.se3_exp((lie.adjoint(T) @ eta[..., None])[..., 0])
    assert torch.allclose(lhs, rhs, atol=1e-10)
    tiny = lie.se3_exp(torch.full((1, 6), 1e-9))
    assert torch.isfinite(tiny).all()


def test_projective_jacobians_match_numerical():
    G, disps, intr, ii, jj, _ = _problem()
    coords, _, Ji, Jj, Jz = projective_transform(G, disps, intr, ii, jj, jacobian=True)
    eps = 1e-6
    for k in range(6):
        d = torch.zeros(6)
        d[k] = eps
        for which, J in (("i", Ji), ("j", Jj)):
            Gp, Gm = G.clone(), G.clone()
            idx = ii if which == "i" else jj
            # perturb each edge's own pose: do one edge at a time to keep poses shared correctly
            for e in range(len(ii)):
                Gp, Gm = G.clone(), G.clone()
                Gp[idx[e]] = lie.se3_exp(d) @ G[idx[e]]
                Gm[idx[e]] = lie.se3_exp(-d) @ G[idx[e]]
                cp, _ = projective_transform(Gp, disps, intr, ii[e:e + 1], jj[e:e + 1])
                cm, _ = projective_transform(Gm, disps, intr, ii[e:e + 1], jj[e:e + 1])
                num = (cp - cm)[0] / (2 * eps)
                assert torch.allclose(J[e, ..., k], num, atol=1e-6), (which, k, e)
    dp, dm = disps + 1e-6, disps - 1e-6
    num = (projective_transform(G, dp, intr, ii, jj)[0] - projective_transform(G, dm, intr, ii, jj)[0]) / 2e-6
    assert torch.allclose(Jz, num, atol=1e-6)


def _fm_numeric_check(feats, seed):
    G, disps, intr, ii, jj, _ = _problem(seed=seed)
    fweight = torch.ones(len(ii), *disps.shape[1:])
    _, W, Ji, Jj, Jz = linearise(G, disps, intr, ii, jj, feats=feats, fweight=fweight)
    eps = 1e-6
    out = []
    for e in (0, 3, 7):
        for k in range(6):
            for which, J in (("i", Ji), ("j", Jj)):
                d = torch.zeros(6)
                d[k] = eps
                idx = int(ii[e] if which == "i" else jj[e])
                Gp, Gm = G.clone(), G.clone()
                Gp[idx] = lie.se3_exp(d) @ G[idx]
                Gm[idx] = lie.se3_exp(-d) @ G[idx]
                rp = linearise(Gp, disps, intr, ii[e:e + 1], jj[e:e + 1], feats=feats, fweight=fweight[:1])[0]
                rm = linearise(Gm, disps, intr, ii[e:e + 1], jj[e:e + 1], feats=feats, fweight=fweight[:1])[0]
                num = -(rp - rm)[0] / (2 * eps)  # J is the derivative of the subtracted prediction
                m = W[e] > 0
                out.append((J[e, ..., k][m], num[m]))
        dp, dm = disps.clone(), disps.clone()
        dp[ii[e]] += eps
        dm[ii[e]] -= eps
        rp = linearise(G, dp, intr, ii[e:e + 1], jj[e:e + 1], feats=feats, fweight=fweight[:1])[0]
        rm = linearise(G, dm, intr, ii[e:e + 1], jj[e:e + 1], feats=feats, fweight=fweight[:1])[0]
        m = W[e] > 0
        out.append((Jz[e][m], (-(rp - rm)[0] / (2 * eps))[m]))
    return out


def _full_res_grid(n, h, w):
    return torch.meshgrid(torch.arange(8 * h, dtype=torch.float64), torch.arange(8 * w, dtype=torch.float64),
                          indexing="ij")


def test_feature_metric_jacobians_exact_for_linear_features():
    """Affine feature maps: bilinear sampling and central differences are exact, so J must match 1e-6."""
    yy, xx = _full_res_grid(4, 6, 8)
    feats = torch.stack([torch.stack([0.02 * xx - 0.03 * yy + k, -0.01 * xx + 0.015 * yy]) for k in range(4)])
    for analytic, numeric in _fm_numeric_check(feats, seed=2):
        assert torch.allclose(analytic, numeric, atol=1e-6)


def test_feature_metric_jacobians_smooth_features():
    """Smooth non-linear features: agreement up to bilinear interpolation error (a few percent)."""
    yy, xx = _full_res_grid(4, 6, 8)
    feats = torch.stack([torch.stack([torch.sin(0.03 * xx + 0.02 * yy + k), torch.cos(0.015 * xx - 0.035 * yy + k)])
                         for k in range(4)])
    errs, scale = [], []
    for analytic, numeric in _fm_numeric_check(feats, seed=5):
        errs.append((analytic - numeric).abs())
        scale.append(numeric.abs())
    err, ref = torch.cat(errs), torch.cat(scale)
    assert err.median() < 0.05 * ref.median() and err.max() < 0.25 * ref.max()


def test_converges_to_ground_truth_noise_free():
    G_gt, d_gt, intr, ii, jj, g = _problem(seed=3, n=5, h=10, w=12)
    target, _ = projective_transform(G_gt, d_gt, intr, ii, jj)
    weight = torch.ones_like(target)
    xi = 0.03 * torch.randn(5, 6, generator=g)
    xi[:2] = 0
    G = lie.se3_exp(xi) @ G_gt
    disps = d_gt * (1 + 0.2 * torch.randn(d_gt.shape, generator=g)).clamp(0.5, 1.5)
    s = DbaSettings(lm=1e-4, ep=1e-6, eta=1e-8)
    c0 = reprojection_cost(G, disps, intr, ii, jj, target, weight)
    for _ in range(15):
        G, disps = dba_step(G, disps, intr, ii, jj, n_fixed=2, target=target, weight=weight, settings=s)
    assert reprojection_cost(G, disps, intr, ii, jj, target, weight) < 1e-12 * max(1.0, float(c0))
    assert torch.allclose(G, G_gt, atol=1e-7)
    assert torch.allclose(disps, d_gt, atol=1e-6)


def test_gradcheck_small_problem():
    G, disps, intr, ii, jj, g = _problem(seed=4, n=3, h=3, w=4)
    target, _ = projective_transform(G, disps, intr, ii, jj)
    target = (target + 0.05 * torch.randn(target.shape, generator=g)).requires_grad_()
    weight = (0.5 + torch.rand(target.shape, generator=g)).requires_grad_()

    def f(t, wgt):
        Gn, dn = dba_step(G, disps, intr, ii, jj, n_fixed=1, target=t, weight=wgt)
        Gn, dn = dba_step(Gn, dn, intr, ii, jj, n_fixed=1, target=t, weight=wgt)
        return Gn[1:, :3, :].reshape(-1), dn.reshape(-1)

    assert torch.autograd.gradcheck(f, (target, weight), eps=1e-6, atol=1e-5)


def test_sample_frames_equals_indexing_values_and_gradients():
    from frontend.dba import sample_features, sample_frames

    torch.manual_seed(3)
    maps = torch.randn(4, 3, 20, 28, dtype=torch.float64, requires_grad=True)
    frame = torch.tensor([2, 0, 2, 3, 2, 0])  # frame 1 has no edge, frame 2 three
    coords = (torch.rand(6, 2, 5, 2, dtype=torch.float64) * torch.tensor([30.0, 22.0]) - 1).requires_grad_()
    got = sample_frames(maps, frame, coords)
    want = sample_features(maps[frame], coords)
    assert got.shape == (6, 2, 5, 3)
    assert torch.allclose(got, want, atol=1e-12)
    probe = torch.randn_like(want)
    g_got = torch.autograd.grad((got * probe).sum(), (maps, coords))
    g_want = torch.autograd.grad((want * probe).sum(), (maps, coords))
    for a, b in zip(g_got, g_want):
        assert torch.allclose(a, b, atol=1e-10)


def _smooth_features(n, h, w):
    yy, xx = _full_res_grid(n, h, w)
    return torch.stack([torch.stack([torch.sin(0.03 * xx + 0.02 * yy + k), torch.cos(0.015 * xx - 0.035 * yy + k)])
                        for k in range(n)])


def test_feature_metric_gate_follows_reprojection_misfit():
    """The feature-metric rows' weight is w^f times the biweight (1 - (m/basin)^2)^2 of the point's
    re-projection misfit m (full-resolution px) times the same of the edge's median misfit, zero from the
    basin on; re-projection rows are untouched."""
    G, disps, intr, ii, jj, g = _problem(seed=6)
    feats = _smooth_features(4, 6, 8)
    coords, valid = projective_transform(G, disps, intr, ii, jj)
    fweight = 0.2 + torch.rand(coords.shape[:-1], generator=g)
    weight = torch.ones_like(coords)
    # a quarter of each edge's points half a basin off, an eighth a whole basin off: the edges' median
    # misfit is 0, so the point factor alone acts (9/16 at half the basin, 0 at the basin)
    E, h, w = coords.shape[:3]
    k = torch.arange(h * w).reshape(1, h, w).expand(E, h, w) % 8
    half, whole = k < 2, k == 2
    point_only = (torch.where(half, FM_BASIN_PX / 2, torch.where(whole, FM_BASIN_PX, 0.0)),
                  torch.where(half, 9 / 16, torch.where(whole, 0.0, 1.0)))
    # then every point half a basin off: point and edge factors 9/16 each
    everywhere = (torch.full(coords.shape[:-1], FM_BASIN_PX / 2), torch.full(coords.shape[:-1], (9 / 16) ** 2))
    for misfit_px, expected in (point_only, everywhere):
        target = coords + torch.stack([misfit_px, torch.zeros_like(misfit_px)], -1) / GRID_STRIDE
        _, W_gate, *_ = linearise(G, disps, intr, ii, jj, target, weight, feats, fweight, DbaSettings())
        _, W_free, *_ = linearise(G, disps, intr, ii, jj, target, weight, feats, fweight, DbaSettings(fm_gate_px=0))
        assert torch.equal(W_gate[..., :2], W_free[..., :2])
        used = W_free[..., 2:] > 0
        assert used.any()
        assert torch.allclose(W_gate[..., 2:][used], (W_free[..., 2:] * expected.reshape(len(ii), -1, 1))[used],
                              atol=1e-12)


def test_feature_metric_gate_keeps_unconverged_flow_from_following_features():
    """Targets outside the basin (every point 40 px off): the gated feature-metric factor leaves the step the
    re-projection-only one, while the ungated factor moves it."""
    G, disps, intr, ii, jj, g = _problem(seed=7)
    feats = _smooth_features(4, 6, 8)
    coords, _ = projective_transform(G, disps, intr, ii, jj)
    target = coords + 40.0 / GRID_STRIDE * torch.nn.functional.normalize(torch.randn(coords.shape, generator=g), dim=-1)
    weight = torch.full_like(target, 0.05)
    fweight = torch.ones(coords.shape[:-1])
    s = DbaSettings(lm=1e-4, ep=1e-6, eta=1e-6)
    G_rep, _ = dba_step(G, disps, intr, ii, jj, 1, target, weight, settings=s)
    G_gate, _ = dba_step(G, disps, intr, ii, jj, 1, target, weight, feats, fweight, s)
    G_free, _ = dba_step(G, disps, intr, ii, jj, 1, target, weight, feats, fweight, replace(s, fm_gate_px=0))
    d_gate = float((G_gate - G_rep).abs().max())
    d_free = float((G_free - G_rep).abs().max())
    assert d_free > 1e-3 and d_gate < 1e-12
