"""Batched SE(3) operations on 4x4 torch matrices, differentiable.

Tangent order here is ``[translation, rotation]`` (the pypose / lietorch convention); GTSAM uses
``[rotation, translation]``: convert with ``dvi_common.geometry.tangent_torch_to_gtsam``.
Retraction is on the left: ``T <- exp(xi) @ T``. We keep plain 4x4 matrices (rather than a Lie-tensor
class) so the same arrays move between numpy, GTSAM and torch without conversion.
"""

from __future__ import annotations

import torch

_SMALL_ANGLE = 1e-4  # below this, use Taylor expansions (avoids 0/0 in Rodrigues)


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew matrices (...,3,3) of vectors (...,3)."""
    z = torch.zeros_like(w[..., 0])
    return torch.stack([
        torch.stack([z, -w[..., 2], w[..., 1]], -1),
        torch.stack([w[..., 2], z, -w[..., 0]], -1),
        torch.stack([-w[..., 1], w[..., 0], z], -1),
    ], -2)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (...,3,3) from axis-angle vectors (...,3)."""
    th2 = (w * w).sum(-1, keepdim=True)[..., None]
    th = torch.sqrt(th2.clamp_min(1e-24))
    small = th < _SMALL_ANGLE
    a = torch.where(small, 1 - th2 / 6, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2.clamp_min(1e-24))
    K = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand(K.shape)
    return eye + a * K + b * (K @ K)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """4x4 transforms (...,4,4) from tangents (...,6) = [rho (translation part), phi (rotation)]."""
    rho, phi = xi[..., :3], xi[..., 3:]
    T = torch.zeros(xi.shape[:-1] + (4, 4), dtype=xi.dtype, device=xi.device)
    T[..., :3, :3] = so3_exp(phi)
    T[..., :3, 3] = (so3_left_jacobian(phi) @ rho[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def so3_left_jacobian(phi: torch.Tensor) -> torch.Tensor:
    """(...,3,3) left Jacobian of SO(3) at axis-angle ``phi`` (...,3) (the V matrix of se3_exp)."""
    th2 = (phi * phi).sum(-1, keepdim=True)[..., None]
    th = torch.sqrt(th2.clamp_min(1e-24))
    small = th < _SMALL_ANGLE
    b = torch.where(small, 0.5 - th2 / 24, (1 - torch.cos(th)) / th2.clamp_min(1e-24))
    c = torch.where(small, 1.0 / 6 - th2 / 120, (th - torch.sin(th)) / (th2 * th).clamp_min(1e-24))
    K = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(K.shape)
    return eye + b * K + c * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (...,3) of rotations (...,3,3) (angles below pi)."""
    cos = ((R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2).clamp(-1 + 1e-7, 1 - 1e-7)
    th = torch.acos(cos)
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    scale = torch.where(th < _SMALL_ANGLE, 0.5 + th**2 / 12, th / (2 * torch.sin(th)))
    return v * scale[..., None]


def inv(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms (...,4,4)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    out = torch.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def adjoint(T: torch.Tensor) -> torch.Tensor:
    """(...,6,6) adjoint for [trans, rot] tangents: exp(Ad(T) xi) = T exp(xi) T^-1."""
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    A = torch.zeros(T.shape[:-2] + (6, 6), dtype=T.dtype, device=T.device)
    A[..., :3, :3] = R
    A[..., :3, 3:] = hat(t) @ R
    A[..., 3:, 3:] = R
    return A


def retract(T: torch.Tensor, xi: torch.Tensor) -> torch.Tensor:
    """Left retraction ``exp(xi) @ T``."""
    return se3_exp(xi) @ T
