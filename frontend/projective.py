"""Dense projective geometry on the 1/8-resolution grid, with analytic Jacobians (DROID style).

Poses are camera-from-world ``G = T_cw`` (N,4,4). A grid point ``x_i = (u, v)`` of keyframe i with inverse
depth ``d`` is the homogeneous point ``X = (x, y, 1, d)`` with normalised ``x = (u - cx)/fx``; then
``X_j = G_j G_i^-1 X`` and ``x_j = proj(X_j)``. Jacobians are for left perturbations ``G <- exp(xi) G``
with tangents ``[translation, rotation]``.
"""

from __future__ import annotations

import torch

from . import lie_torch as lie

MIN_Z = 0.1
"""Points whose homogeneous z falls below this in the target camera are invalid (behind / too close)."""
MIN_ABS_Z = 1e-6
"""Projection divides by at least this |z| (invalid points, masked by ``valid``, still get finite values)."""


def coords_grid(h: int, w: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """(h,w,2) pixel coordinates ``(u, v)`` of the grid."""
    v, u = torch.meshgrid(torch.arange(h, dtype=dtype, device=device),
                          torch.arange(w, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u, v], -1)


def iproj(disps: torch.Tensor, intr: torch.Tensor) -> torch.Tensor:
    """Homogeneous points (...,h,w,4) from inverse depths (...,h,w); ``intr`` = (fx, fy, cx, cy)."""
    h, w = disps.shape[-2:]
    g = coords_grid(h, w, disps.dtype, disps.device)
    x = (g[..., 0] - intr[2]) / intr[0]
    y = (g[..., 1] - intr[3]) / intr[1]
    ones = torch.ones_like(disps)
    return torch.stack([x.expand_as(disps), y.expand_as(disps), ones, disps], -1)


def proj(X: torch.Tensor, intr: torch.Tensor, iz: torch.Tensor | None = None) -> torch.Tensor:
    """Pixel coordinates (...,2) of homogeneous points (...,4); ``iz`` (...) is :func:`inverse_z` of ``X`` when
    the caller has it already."""
    iz = inverse_z(X) if iz is None else iz
    return torch.stack([intr[0] * X[..., 0] * iz + intr[2], intr[1] * X[..., 1] * iz + intr[3]], -1)


def inverse_z(X: torch.Tensor) -> torch.Tensor:
    """1 / z of homogeneous points X (...,4), with |z| below ``MIN_ABS_Z`` replaced by ``MIN_ABS_Z`` (finite)."""
    z = X[..., 2]
    return 1.0 / torch.where(z.abs() < MIN_ABS_Z, torch.full_like(z, MIN_ABS_Z), z)


def pose_jacobian(X: torch.Tensor, intr: torch.Tensor, iz: torch.Tensor | None = None) -> torch.Tensor:
    """(...,2,6) derivative of ``proj(exp(xi) X)`` at xi = 0, in closed form.

    The product of d proj / d X (2x4) and d(exp(xi) X)/d xi = ``[[W I, -[X]x], [0, 0]]`` (4x6), written out
    (DROID's form) rather than multiplied per point: on a training step's small grids the op count, not the
    arithmetic, is the cost. Checked against numerical differentiation in the tests. ``iz``: as :func:`proj`.
    """
    iz = inverse_z(X) if iz is None else iz
    x, y, W = X[..., 0] * iz, X[..., 1] * iz, X[..., 3] * iz  # normalised point, inverse depth over z
    zero = torch.zeros_like(x)
    fx, fy = intr[0], intr[1]
    r0 = torch.stack([W, zero, -x * W, -x * y, 1 + x * x, -y], -1) * fx
    r1 = torch.stack([zero, W, -y * W, -1 - y * y, x * y, x], -1) * fy
    return torch.stack([r0, r1], -2)


def projective_transform(G: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, ii: torch.Tensor,
                         jj: torch.Tensor, jacobian: bool = False):
    """Project every grid point of keyframes ``ii`` into keyframes ``jj``.

    Args:
        G: (N,4,4) camera-from-world poses; disps: (N,h,w) inverse depths; intr: (4,) grid intrinsics.
        ii, jj: (E,) edge source / target indices.
    Returns:
        coords (E,h,w,2), valid (E,h,w) float mask, and if ``jacobian``: Ji, Jj (E,h,w,2,6), Jz (E,h,w,2)
        (derivatives of coords w.r.t. the pose of i, the pose of j, and the inverse depth of i).
    """
    X0 = iproj(disps[ii], intr)
    Gij = G[jj] @ lie.inv(G[ii])
    X1 = torch.einsum("eab,ehwb->ehwa", Gij, X0)
    iz = inverse_z(X1)  # shared by the projection and its Jacobians
    coords = proj(X1, intr, iz)
    valid = ((X1[..., 2] > MIN_Z) & (X0[..., 2] > MIN_Z)).to(disps.dtype)
    if not jacobian:
        return coords, valid
    Jj = pose_jacobian(X1, intr, iz)  # (E,h,w,2,6)
    # G_j G_i^-1 exp(-xi_i) = exp(-Ad(G_ij) xi_i) G_j G_i^-1
    Ji = -torch.einsum("ehwab,ebc->ehwac", Jj, lie.adjoint(Gij))
    # d X1 / d d_i is G_ij's last column (t_ij, 1), through d proj / d X
    t = Gij[:, None, None, :3, 3]
    Jz = torch.stack([intr[0] * iz * (t[..., 0] - X1[..., 0] * iz * t[..., 2]),
                      intr[1] * iz * (t[..., 1] - X1[..., 1] * iz * t[..., 2])], -1)
    return coords, valid, Ji, Jj, Jz
