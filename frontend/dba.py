"""Torch differentiable dense bundle adjustment (the training-side mirror of the GTSAM dense factors).

Residuals (DESIGN.md section 3), over edges (i -> j) of a keyframe graph, at every 1/8-grid point x_i:
- re-projection: ``r = x*_ij - proj(G_j G_i^-1 X(x_i, d_i))`` (2 rows), weighted by ``w^r`` (2 per point);
- feature-metric: ``r = F_i(x_i) - F_j(proj(...))`` (C rows, full-resolution appearance features sampled
  bilinearly), weighted by ``w^f`` (1 per point, shared by the C channels) times a global scale.

One Gauss-Newton / Levenberg-Marquardt step linearises all residuals, eliminates the (diagonal) inverse-
depth block by Schur complement, solves the reduced pose system, retracts the poses (left, camera-from-
world) and back-substitutes the depths. Every operation is a torch op, so gradients flow to the targets,
weights and features (and through repeated steps).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from . import lie_torch as lie
from .projective import coords_grid, projective_transform

GRID_STRIDE = 8
"""Full-resolution pixels per grid cell: full = STRIDE * grid + GRID_OFFSET."""
GRID_OFFSET = (GRID_STRIDE - 1) / 2.0
MIN_DISP = 1e-3  # inverse depth floor after an update (points at most 1 km away)


@dataclass
class DbaSettings:
    """Damping and weighting of one DBA step.

    Attributes:
        lm: multiplicative Levenberg-Marquardt damping on the reduced pose system's diagonal.
        ep: additive pose damping.
        eta: additive inverse-depth damping (keeps unobserved depths put).
        fm_scale: global multiplier of the feature-metric weights (0 disables the factor).
    """

    lm: float = 1e-4
    ep: float = 0.1
    eta: float = 1e-3
    fm_scale: float = 1.0


def grid_to_full(coords: torch.Tensor) -> torch.Tensor:
    """Grid pixel coordinates (...,2) -> full-resolution pixel coordinates."""
    return coords * GRID_STRIDE + GRID_OFFSET


def sample_features(feat: torch.Tensor, coords_full: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of feature maps.

    Args:
        feat: (E,C,H,W) full-resolution maps; coords_full: (E,h,w,2) full-resolution pixel coordinates.
    Returns:
        (E,h,w,C); points outside the image read the border value.
    """
    H, W = feat.shape[-2:]
    gx = 2 * coords_full[..., 0] / (W - 1) - 1
    gy = 2 * coords_full[..., 1] / (H - 1) - 1
    out = F.grid_sample(feat, torch.stack([gx, gy], -1), mode="bilinear", padding_mode="border",
                        align_corners=True)
    return out.permute(0, 2, 3, 1)


def image_gradients(feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Central-difference x / y gradients (same shape) of maps (...,C,H,W), one-sided at the border."""
    gx = torch.zeros_like(feat)
    gy = torch.zeros_like(feat)
    gx[..., 1:-1] = 0.5 * (feat[..., 2:] - feat[..., :-2])
    gx[..., 0] = feat[..., 1] - feat[..., 0]
    gx[..., -1] = feat[..., -1] - feat[..., -2]
    gy[..., 1:-1, :] = 0.5 * (feat[..., 2:, :] - feat[..., :-2, :])
    gy[..., 0, :] = feat[..., 1, :] - feat[..., 0, :]
    gy[..., -1, :] = feat[..., -1, :] - feat[..., -2, :]
    return gx, gy


def linearise(G, disps, intr, ii, jj, target=None, weight=None, feats=None, fweight=None,
              settings: DbaSettings | None = None):
    """Stack all residual rows with their Jacobians.

    Args:
        G (N,4,4), disps (N,h,w), intr (4,) grid intrinsics, ii/jj (E,).
        target (E,h,w,2), weight (E,h,w,2): re-projection term (omit both to disable).
        feats (N,C,H,W), fweight (E,h,w): feature-metric term (omit to disable).
    Returns:
        r (E,P,K), W (E,P,K), Ji (E,P,K,6), Jj (E,P,K,6), Jz (E,P,K) with P = h*w grid points and K rows.
    """
    s = settings or DbaSettings()
    coords, valid, Ji, Jj, Jz = projective_transform(G, disps, intr, ii, jj, jacobian=True)
    E, h, w = coords.shape[:3]
    rs, Ws, Jis, Jjs, Jzs = [], [], [], [], []
    if target is not None:
        rs.append(target - coords)
        Ws.append(weight * valid[..., None])
        Jis.append(Ji), Jjs.append(Jj), Jzs.append(Jz)
    if feats is not None and fweight is not None and s.fm_scale > 0:
        C = feats.shape[1]
        src = grid_to_full(coords_grid(h, w, coords.dtype, coords.device))
        fi = sample_features(feats[ii], src.expand(E, h, w, 2))
        cf = grid_to_full(coords)
        fj = sample_features(feats[jj], cf)
        gx, gy = image_gradients(feats)
        grad = torch.stack([sample_features(gx[jj], cf), sample_features(gy[jj], cf)], -1)  # (E,h,w,C,2)
        grad = grad * GRID_STRIDE  # d(full coords)/d(grid coords)
        inside = ((cf[..., 0] >= 0) & (cf[..., 0] <= feats.shape[-1] - 1) & (cf[..., 1] >= 0)
                  & (cf[..., 1] <= feats.shape[-2] - 1)).to(coords.dtype)
        rs.append(fi - fj)
        Ws.append((s.fm_scale * fweight * valid * inside)[..., None].expand(E, h, w, C))
        Jis.append(grad @ Ji), Jjs.append(grad @ Jj)
        Jzs.append((grad @ Jz[..., None])[..., 0])
    r = torch.cat(rs, -1).reshape(E, h * w, -1)
    Wt = torch.cat(Ws, -1).reshape(E, h * w, -1)
    Ji = torch.cat(Jis, -2).reshape(E, h * w, -1, 6)
    Jj = torch.cat(Jjs, -2).reshape(E, h * w, -1, 6)
    Jz = torch.cat(Jzs, -1).reshape(E, h * w, -1)
    return r, Wt, Ji, Jj, Jz


def dba_step(G: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor,
             n_fixed: int, target=None, weight=None, feats=None, fweight=None,
             settings: DbaSettings | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """One damped Gauss-Newton step on poses and inverse depths; returns the updated (G, disps).

    Poses ``0 .. n_fixed-1`` are held fixed (the gauge: first two poses fixed to ground truth in training).
    """
    s = settings or DbaSettings()
    N, h, w = disps.shape
    P = h * w
    r, Wt, Ji, Jj, Jz = linearise(G, disps, intr, ii, jj, target, weight, feats, fweight, s)
    WJi = Wt[..., None] * Ji
    WJj = Wt[..., None] * Jj
    Hii = torch.einsum("epki,epkj->eij", WJi, Ji)
    Hij = torch.einsum("epki,epkj->eij", WJi, Jj)
    Hjj = torch.einsum("epki,epkj->eij", WJj, Jj)
    vi = torch.einsum("epki,epk->ei", WJi, r)
    vj = torch.einsum("epki,epk->ei", WJj, r)
    Ei = torch.einsum("epki,epk->eip", WJi, Jz)  # pose i x depth of i
    Ej = torch.einsum("epki,epk->eip", WJj, Jz)  # pose j x depth of i
    Cz = (Wt * Jz * Jz).sum(-1)  # (E,P) depth diagonal
    wz = (Wt * Jz * r).sum(-1)

    zeros = G.new_zeros
    H = zeros(N, N, 6, 6).index_put((ii, ii), Hii, accumulate=True)
    H = H.index_put((ii, jj), Hij, accumulate=True)
    H = H.index_put((jj, ii), Hij.transpose(-1, -2), accumulate=True)
    H = H.index_put((jj, jj), Hjj, accumulate=True)
    v = zeros(N, 6).index_put((ii,), vi, accumulate=True).index_put((jj,), vj, accumulate=True)
    Eb = zeros(N, N, 6, P).index_put((ii, ii), Ei, accumulate=True).index_put((jj, ii), Ej, accumulate=True)
    C = zeros(N, P).index_put((ii,), Cz, accumulate=True) + s.eta
    wv = zeros(N, P).index_put((ii,), wz, accumulate=True)

    nf = N - n_fixed
    Hf = H[n_fixed:, n_fixed:].permute(0, 2, 1, 3).reshape(6 * nf, 6 * nf)
    Ef = Eb[n_fixed:].permute(0, 2, 1, 3).reshape(6 * nf, N * P)
    vf = v[n_fixed:].reshape(-1)
    Cinv = 1.0 / C.reshape(-1)
    wf = wv.reshape(-1)
    S = Hf - (Ef * Cinv) @ Ef.T
    y = vf - Ef @ (Cinv * wf)
    S = S + s.lm * torch.diag_embed(torch.diagonal(S)) + s.ep * torch.eye(6 * nf, dtype=S.dtype, device=S.device)
    dx = _spd_solve(S, y)
    dz = Cinv * (wf - Ef.T @ dx)
    G_new = torch.cat([G[:n_fixed], lie.retract(G[n_fixed:], dx.reshape(nf, 6))], 0)
    disps_new = (disps + dz.reshape(N, h, w)).clamp_min(MIN_DISP)
    return G_new, disps_new


def _spd_solve(S: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Solve S x = y for symmetric positive definite S (Cholesky; LU if round-off breaks definiteness)."""
    S = 0.5 * (S + S.T)
    L, info = torch.linalg.cholesky_ex(S)
    if int(info) == 0:
        return torch.cholesky_solve(y[:, None], L)[:, 0]
    return torch.linalg.solve(S, y)


def reprojection_cost(G, disps, intr, ii, jj, target, weight) -> torch.Tensor:
    """Weighted squared re-projection residual summed over all edges (a scalar)."""
    coords, valid = projective_transform(G, disps, intr, ii, jj)
    r = target - coords
    return (weight * valid[..., None] * r * r).sum()
