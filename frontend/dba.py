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
FM_BASIN_PX = 4.0
"""Full-resolution px within which the feature-metric step is trained to pull a correspondence to the truth
(the feature loss's largest shift) and so the radius of the feature-metric gate."""


@dataclass
class DbaSettings:
    """Damping and weighting of one DBA step.

    Attributes:
        lm: multiplicative Levenberg-Marquardt damping on the reduced pose system's diagonal.
        ep: additive pose damping.
        eta: additive inverse-depth damping (keeps unobserved depths put).
        fm_scale: global multiplier of the feature-metric weights (0 disables the factor).
        fm_gate_px: basin (full-resolution px) of the feature-metric gate on the re-projection misfit
            (:func:`fm_gate`); 0 turns the gate off (the factor then pulls wherever the flow is).
    """

    lm: float = 1e-4
    ep: float = 0.1
    eta: float = 1e-3
    fm_scale: float = 1.0
    fm_gate_px: float = FM_BASIN_PX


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


def sample_frames(maps: torch.Tensor, frame: torch.Tensor, coords_full: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of per-frame maps for each edge: ``sample_features(maps[frame], coords_full)``.

    Args:
        maps: (N,C,H,W) full-resolution maps of N frames; frame: (E,) frame index of each edge;
        coords_full: (E,h,w,2) full-resolution pixel coordinates in that frame.
    Returns:
        (E,h,w,C), the same values as indexing first. Indexing would copy one full-resolution map per
        edge (and scatter its gradient back per edge), which dominated the feature-metric step; instead
        the edges are grouped by frame (padded to the busiest frame) into one sampling batch of N maps.
    """
    N = maps.shape[0]
    E, h, w, _ = coords_full.shape
    counts = torch.bincount(frame, minlength=N)
    order = torch.argsort(frame, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.empty_like(frame)
    slot[order] = torch.arange(E, device=frame.device) - starts[frame[order]]  # rank of an edge in its frame
    K = max(int(counts.max()), 1)
    grid = coords_full.new_zeros(N, K, h, w, 2).index_put((frame, slot), coords_full)
    out = sample_features(maps, grid.reshape(N, K * h, w, 2))  # (N,K*h,w,C)
    return out.reshape(N, K, h, w, -1)[frame, slot]


def sample_at_grid(maps: torch.Tensor, frame: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """Samples of per-frame maps (N,C,H,W) at the 1/8-grid points of an (h,w) grid, for each edge's frame
    ``frame`` (E,): (E,h,w,C). Sampled once per frame, then indexed (the source side of every residual)."""
    src = grid_to_full(coords_grid(h, w, maps.dtype, maps.device))
    return sample_features(maps, src.expand(maps.shape[0], h, w, 2))[frame]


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


@dataclass
class AppearanceMaps:
    """Appearance features and their image gradients, stacked for one sampling pass per edge set.

    ``stacked``: (N,3C,H,W) = [F, dF/dx, dF/dy] (central differences, :func:`image_gradients`). The
    features are fixed within a clip, so building this once per clip (:func:`appearance_maps`) saves the
    gradient maps and the concatenation at every iteration.
    """

    stacked: torch.Tensor

    @property
    def channels(self) -> int:
        return self.stacked.shape[1] // 3



def appearance_maps(feats: torch.Tensor) -> AppearanceMaps:
    """(N,C,H,W) full-resolution appearance features -> :class:`AppearanceMaps` (differentiable)."""
    gx, gy = image_gradients(feats)
    return AppearanceMaps(torch.cat([feats, gx, gy], 1))


def basin_weight(m: torch.Tensor, basin_px: float) -> torch.Tensor:
    """Tukey's biweight ``(1 - (m / basin)^2)^2`` of misfits ``m`` (full-resolution px), 0 from ``basin`` on."""
    return (1.0 - (m / basin_px) ** 2).clamp(min=0.0) ** 2


def fm_gate(target: torch.Tensor, coords: torch.Tensor, valid: torch.Tensor, basin_px: float) -> torch.Tensor:
    """Per-point weight of the feature-metric factor from the re-projection misfit ``m = |target - coords|``.

    The feature-metric residual is linearised around the current projection and only pulls toward the truth
    within the basin its features were trained for (the feature loss shifts correspondences by up to
    ``FM_BASIN_PX``). Where the flow is further off than that, the features' gradient points into an
    arbitrary neighbouring basin, and an early, consistent pull there can drag a frame off (a pose lost
    while the flow is still converging). Two factors, each Tukey's biweight of a misfit
    (:func:`basin_weight`: 1 at 0, 0.56 at half the basin, exactly 0 from the basin on):
    - the point's own misfit: the network still moves this correspondence;
    - the median misfit of the edge's valid points: the edge as a whole has not converged. A pose error
      moves every point of an edge, but the network's revision can be small at points where it is wrong
      (a point it is stuck on), which the point factor alone lets through.
    The support is compact because a heavy tail is not harmless: at the second iteration the network's
    re-projection confidence is still low, and with the Cauchy weight used before (0.2 at twice the basin)
    the feature-metric rows of a held-out clip carried as much pose information as its re-projection rows,
    enough to hold the clip in a wrong-scale minimum. Constant in the step (detached), like the weights of IRLS.

    Args:
        target, coords: (E,h,w,2) grid coordinates; valid: (E,h,w) projection validity (> 0: valid);
        basin_px: the basin radius (> 0), full-resolution px.
    Returns:
        (E,h,w) gate in [0, 1].
    """
    m = ((target.detach() - coords.detach()) * GRID_STRIDE).norm(dim=-1)
    E = m.shape[0]
    used = torch.where(valid.detach() > 0, m, torch.full_like(m, float("nan"))).reshape(E, -1)
    edge = torch.nan_to_num(torch.nanquantile(used, 0.5, dim=1), nan=0.0)  # no valid point: nothing to gate
    return basin_weight(m, basin_px) * basin_weight(edge, basin_px)[:, None, None]


def feature_metric_weight(fweight: torch.Tensor, target: torch.Tensor | None, coords: torch.Tensor,
                          valid: torch.Tensor, shape_full, settings: DbaSettings) -> torch.Tensor:
    """Per-point weight of the feature-metric rows at projection ``coords`` (E,h,w,2) (grid px):
    ``fm_scale`` x ``fweight`` (E,h,w) x ``valid`` (E,h,w) x inside the full-resolution image of
    ``shape_full`` (H, W) x the basin gate (:func:`fm_gate` on the misfit to ``target`` (E,h,w,2), when the
    settings' ``fm_gate_px`` > 0 and there is a target). Returns (E,h,w)."""
    cf = grid_to_full(coords)
    H, W = shape_full
    inside = ((cf[..., 0] >= 0) & (cf[..., 0] <= W - 1) & (cf[..., 1] >= 0) & (cf[..., 1] <= H - 1)).to(coords.dtype)
    wf = settings.fm_scale * fweight * valid * inside
    if settings.fm_gate_px > 0 and target is not None:
        wf = wf * fm_gate(target, coords, valid, settings.fm_gate_px)
    return wf


def linearise(G, disps, intr, ii, jj, target=None, weight=None, feats=None, fweight=None,
              settings: DbaSettings | None = None):
    """Stack all residual rows with their Jacobians.

    Args:
        G (N,4,4), disps (N,h,w), intr (4,) grid intrinsics, ii/jj (E,).
        target (E,h,w,2), weight (E,h,w,2): re-projection term (omit both to disable).
        feats (N,C,H,W) or their :class:`AppearanceMaps`, fweight (E,h,w): feature-metric term (omit to
            disable).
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
        maps = feats if isinstance(feats, AppearanceMaps) else appearance_maps(feats)
        C = maps.channels
        fi = sample_at_grid(maps.stacked, ii, h, w)[..., :C]
        cf = grid_to_full(coords)
        at_j = sample_frames(maps.stacked, jj, cf)  # one sampling pass: values, d/dx, d/dy
        fj = at_j[..., :C]
        grad = torch.stack([at_j[..., C:2 * C], at_j[..., 2 * C:]], -1)  # (E,h,w,C,2)
        grad = grad * GRID_STRIDE  # d(full coords)/d(grid coords)
        res = fi - fj
        wf = feature_metric_weight(fweight, target, coords, valid, maps.stacked.shape[-2:], s)
        rs.append(res)
        Ws.append(wf[..., None].expand(E, h, w, C))
        Jis.append(grad @ Ji), Jjs.append(grad @ Jj)
        Jzs.append((grad @ Jz[..., None])[..., 0])
    r = torch.cat(rs, -1).reshape(E, h * w, -1)
    Wt = torch.cat(Ws, -1).reshape(E, h * w, -1)
    Ji = torch.cat(Jis, -2).reshape(E, h * w, -1, 6)
    Jj = torch.cat(Jjs, -2).reshape(E, h * w, -1, 6)
    Jz = torch.cat(Jzs, -1).reshape(E, h * w, -1)
    return r, Wt, Ji, Jj, Jz


def normal_equations(r, Wt, Ji, Jj, Jz, ii: torch.Tensor, jj: torch.Tensor, N: int, eta: float,
                     disp_prior: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None):
    """Gauss-Newton normal equations of the stacked residual rows (from :func:`linearise`), per keyframe.

    Args:
        r, Wt (E,P,K); Ji, Jj (E,P,K,6); Jz (E,P,K); ii, jj (E,) edges; N keyframes; eta: depth damping.
        disp_prior: RGB-D inverse-depth prior rows ``disp_obs - d``: (disps, disp_obs, disp_weight), each
            (N,h,w), the information 0 where nothing was measured; None without a depth sensor.
    Returns:
        H (N,N,6,6) pose blocks, v (N,6) pose gradient, Eb (N,N,6,P) pose x inverse-depth blocks (pose
        ``a``, depths of keyframe ``b``), C (N,P) inverse-depth diagonal (plus ``eta``), wv (N,P) its gradient.
    """
    P = r.shape[1]
    J = torch.cat([Ji, Jj], -1)  # both poses of an edge in one (12-column) block: three products, not seven
    WJ = Wt[..., None] * J
    Hb = torch.einsum("epki,epkj->eij", WJ, J)  # (E,12,12)
    vb = torch.einsum("epki,epk->ei", WJ, r)  # (E,12)
    Ez = torch.einsum("epki,epk->eip", WJ, Jz)  # (E,12,P): poses of i and j x depths of i
    rows, cols = torch.cat([ii, ii, jj, jj]), torch.cat([ii, jj, ii, jj])
    blocks = torch.cat([Hb[:, :6, :6], Hb[:, :6, 6:], Hb[:, 6:, :6], Hb[:, 6:, 6:]])
    zeros = r.new_zeros
    H = zeros(N, N, 6, 6).index_put((rows, cols), blocks, accumulate=True)
    v = zeros(N, 6).index_put((torch.cat([ii, jj]),), torch.cat([vb[:, :6], vb[:, 6:]]), accumulate=True)
    Eb = zeros(N, N, 6, P).index_put((torch.cat([ii, jj]), torch.cat([ii, ii])), torch.cat([Ez[:, :6], Ez[:, 6:]]),
                                     accumulate=True)
    C = zeros(N, P).index_put((ii,), (Wt * Jz * Jz).sum(-1), accumulate=True) + eta
    wv = zeros(N, P).index_put((ii,), (Wt * Jz * r).sum(-1), accumulate=True)
    if disp_prior is not None:
        disps, disp_obs, disp_weight = disp_prior
        C = C + disp_weight.reshape(N, P)
        wv = wv + (disp_weight * (disp_obs - disps)).reshape(N, P)
    return H, v, Eb, C, wv


def dba_step(G: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor,
             n_fixed: int, target=None, weight=None, feats=None, fweight=None,
             settings: DbaSettings | None = None, disp_obs=None, disp_weight=None) -> tuple[torch.Tensor, torch.Tensor]:
    """One damped Gauss-Newton step on poses and inverse depths; returns the updated (G, disps).

    Poses ``0 .. n_fixed-1`` are held fixed (the gauge: first two poses fixed to ground truth in training).
    ``disp_obs`` (N,h,w) measured inverse depths (RGB-D) with information ``disp_weight`` (N,h,w) (0 where
    nothing was measured) add the prior rows ``disp_obs - d``.
    """
    s = settings or DbaSettings()
    N, h, w = disps.shape
    r, Wt, Ji, Jj, Jz = linearise(G, disps, intr, ii, jj, target, weight, feats, fweight, s)
    prior = None if disp_obs is None else (disps, disp_obs, disp_weight)
    H, v, Eb, C, wv = normal_equations(r, Wt, Ji, Jj, Jz, ii, jj, N, s.eta, prior)

    nf = N - n_fixed
    S, y, depth_step = depth_reduced_system(H, v, Eb, C, wv, n_fixed)
    S = S + s.lm * torch.diag_embed(torch.diagonal(S)) + s.ep * torch.eye(6 * nf, dtype=S.dtype, device=S.device)
    dx = _spd_solve(S, y)
    dz = depth_step(dx)
    G_new = torch.cat([G[:n_fixed], lie.retract(G[n_fixed:], dx.reshape(nf, 6))], 0)
    disps_new = (disps + dz.reshape(N, h, w)).clamp_min(MIN_DISP)
    return G_new, disps_new


def depth_reduced_system(H: torch.Tensor, v: torch.Tensor, Eb: torch.Tensor, C: torch.Tensor, wv: torch.Tensor,
                         n_fixed: int):
    """The free poses' system with the inverse depths eliminated (Schur complement), from
    :func:`normal_equations`' H (N,N,6,6), v (N,6), Eb (N,N,6,P), C (N,P), wv (N,P); poses ``0 .. n_fixed-1``
    held fixed. Returns S (6nf,6nf) and y (6nf,) with nf = N - n_fixed, and ``depth_step(dx) -> dz`` (N*P,),
    the inverse-depth step that goes with a pose step dx (6nf,)."""
    N = H.shape[0]
    nf = N - n_fixed
    Hf = H[n_fixed:, n_fixed:].permute(0, 2, 1, 3).reshape(6 * nf, 6 * nf)
    Ef = Eb[n_fixed:].permute(0, 2, 1, 3).reshape(6 * nf, -1)
    Cinv = 1.0 / C.reshape(-1)
    wf = wv.reshape(-1)
    S = Hf - (Ef * Cinv) @ Ef.T
    y = v[n_fixed:].reshape(-1) - Ef @ (Cinv * wf)
    return S, y, lambda dx: Cinv * (wf - Ef.T @ dx)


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


@dataclass
class ImuTerms:
    """Visual-inertial inputs of the DBA step (all float64).

    Attributes:
        deltas: N-1 preintegrated measurements between consecutive frames k -> k+1.
        T_bc: (4,4) body-from-camera; gravity: (3,) in the clip's world frame.
        weight: (N-1,) IMU confidence w^u per consecutive pair (scales the information).
        bias_prior_sigma: (6,) std of a weak prior on every frame's bias ([gyro, accel]) around
            ``bias_prior_mean`` (6,) (zero: a calibrated IMU); short clips barely separate accelerometer
            bias from scale and gravity, and the prior settles that direction.
    """

    deltas: list
    T_bc: torch.Tensor
    gravity: torch.Tensor
    weight: torch.Tensor
    bias_prior_sigma: torch.Tensor
    bias_prior_mean: torch.Tensor | None = None

    def to(self, device) -> "ImuTerms":
        """A copy with every tensor (and every preintegrated delta) on ``device``."""
        return ImuTerms([d.to(device) for d in self.deltas], self.T_bc.to(device), self.gravity.to(device),
                        self.weight.to(device), self.bias_prior_sigma.to(device),
                        None if self.bias_prior_mean is None else self.bias_prior_mean.to(device))


def _imu_linearisation(G, vel, bias, imu: ImuTerms, n_fixed: int):
    """IMU residuals r (15(N-1),), Jacobian J w.r.t. [free pose tangents | all (v, b)] and block information.

    Jacobians come from torch.func.jacrev of the exact residual on detached states (gradients reach w^u
    through the information scaling, not through the Jacobian).
    """
    from .imu_torch import imu_information, imu_residual

    N = G.shape[0]
    T_cb = lie.inv(imu.T_bc)
    G0, v0, b0 = G.detach().double(), vel.detach().double(), bias.detach().double()

    def residuals(delta: torch.Tensor) -> torch.Tensor:
        nf = N - n_fixed
        xi = torch.cat([delta.new_zeros(n_fixed, 6), delta[: 6 * nf].reshape(nf, 6)])
        vb = delta[6 * nf:].reshape(N, 9)
        T_wb = lie.inv(lie.se3_exp(xi) @ G0) @ T_cb
        v = v0 + vb[:, :3]
        b = b0 + vb[:, 3:]
        return torch.cat([imu_residual(d, T_wb[k], v[k], b[k], T_wb[k + 1], v[k + 1], b[k + 1], imu.gravity)
                          for k, d in enumerate(imu.deltas)])

    dim = 6 * (N - n_fixed) + 9 * N
    zero = G0.new_zeros(dim)
    with torch.no_grad():
        r = residuals(zero)
    J = torch.func.jacrev(residuals)(zero)
    infos = [imu_information(d) for d in imu.deltas]
    return r, J, infos


def vi_dba_step(G, disps, vel, bias, intr, ii, jj, n_fixed: int, imu: ImuTerms, target=None, weight=None,
                feats=None, fweight=None, settings: DbaSettings | None = None, disp_obs=None, disp_weight=None):
    """One damped Gauss-Newton step over poses, velocities (N,3), biases (N,6) and inverse depths.

    Same visual residuals as :func:`dba_step`, plus the preintegrated IMU residual between consecutive
    frames weighted by ``imu.weight[k] * information_k``. Poses 0..n_fixed-1 are fixed; velocities and
    biases of every frame are free. Returns (G, disps, vel, bias).
    """
    s = settings or DbaSettings()
    N, h, w = disps.shape
    P = h * w
    nf = N - n_fixed
    dt = G.dtype
    # --- visual normal equations on the pose block (as dba_step) ---
    r, Wt, Ji, Jj, Jz = linearise(G, disps, intr, ii, jj, target, weight, feats, fweight, s)
    prior = None if disp_obs is None else (disps, disp_obs, disp_weight)
    H, v, Eb, C, wv = normal_equations(r, Wt, Ji, Jj, Jz, ii, jj, N, s.eta, prior)
    dim = 6 * nf + 9 * N
    Hfull = G.new_zeros(dim, dim)
    Hfull[: 6 * nf, : 6 * nf] = H[n_fixed:, n_fixed:].permute(0, 2, 1, 3).reshape(6 * nf, 6 * nf)
    vfull = torch.cat([v[n_fixed:].reshape(-1), G.new_zeros(9 * N)])
    Ef = torch.cat([Eb[n_fixed:].permute(0, 2, 1, 3).reshape(6 * nf, N * P), G.new_zeros(9 * N, N * P)])
    # multiplicative LM damping from the visual pose block only: the IMU information is orders of
    # magnitude larger, and scaling the damping by it would freeze the weakly observed (scale) direction
    vis_diag = torch.diagonal(Hfull).clone()
    # --- IMU terms: minimise r^T (w info) r with r(x) = r0 + J dx  ->  (J^T W J) dx = -J^T W r0 ---
    r_imu, J_imu, infos = _imu_linearisation(G, vel, bias, imu, n_fixed)
    J_imu = J_imu.to(dt)
    r_imu = r_imu.to(dt)
    Hi, gi = [], []
    for k, info in enumerate(infos):
        Jk = J_imu[15 * k: 15 * (k + 1)]
        Wk = imu.weight[k].to(dt) * info.to(dt)
        Hi.append(Jk.T @ Wk @ Jk)
        gi.append(-Jk.T @ (Wk @ r_imu[15 * k: 15 * (k + 1)]))
    Hfull = Hfull + torch.stack(Hi).sum(0)
    vfull = vfull + torch.stack(gi).sum(0)
    # weak bias prior: residual (b - mean) / sigma on every frame
    prior = (1.0 / imu.bias_prior_sigma.to(dt) ** 2).repeat(N)
    mean = G.new_zeros(6) if imu.bias_prior_mean is None else imu.bias_prior_mean.to(dt)
    idx_b = torch.cat([6 * nf + 9 * k + 3 + torch.arange(6, device=G.device) for k in range(N)])
    Hfull = Hfull + torch.zeros_like(Hfull).index_put((idx_b, idx_b), prior)
    vfull = vfull - torch.zeros_like(vfull).index_put((idx_b,), prior * (bias - mean).reshape(-1))
    # --- Schur complement over inverse depth, damped solve, back-substitution ---
    Cinv = 1.0 / C.reshape(-1)
    wf = wv.reshape(-1)
    S = Hfull - (Ef * Cinv) @ Ef.T
    y = vfull - Ef @ (Cinv * wf)
    S = S + torch.diag_embed(s.lm * vis_diag + s.ep)
    dx = _spd_solve(S, y)
    dz = Cinv * (wf - Ef.T @ dx)
    G_new = torch.cat([G[:n_fixed], lie.retract(G[n_fixed:], dx[: 6 * nf].reshape(nf, 6))], 0)
    vb = dx[6 * nf:].reshape(N, 9)
    disps_new = (disps + dz.reshape(N, h, w)).clamp_min(MIN_DISP)
    return G_new, disps_new, vel + vb[:, :3], bias + vb[:, 3:]
