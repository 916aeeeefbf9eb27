"""All-pairs correlation pyramid with lookup at projected coordinates (DROID / RAFT style)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def correlation_volume(f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
    """All-pairs dot products: f1, f2 (E,C,h,w) -> (E*h*w, 1, h, w), scaled by 1/sqrt(C)."""
    E, C, h, w = f1.shape
    corr = torch.einsum("ecp,ecq->epq", f1.reshape(E, C, h * w), f2.reshape(E, C, h * w)) / C**0.5
    return corr.reshape(E * h * w, 1, h, w)


def window_lookup(vol: torch.Tensor, centre: torch.Tensor, radius: int) -> torch.Tensor:
    """Bilinear samples of each map on a square window of integer offsets around a point.

    Equivalent to ``grid_sample(..., mode="bilinear", padding_mode="zeros", align_corners=True)`` at the
    points ``centre + (dx, dy)``, ``dx, dy`` in ``-radius..radius``, but the window's offsets are whole
    pixels, so all its points share one pair of bilinear weights. One gather of a (2r+2)^2 patch and two
    blends replace (2r+1)^2 independent four-corner samples (and a scatter of that patch their backward).
    (On a map one pixel wide or tall, ``grid_sample`` with ``align_corners=True`` cannot normalise that axis
    and reads the one column everywhere; here that map, like any, reads zeros beside it.)

    Args:
        vol: (B,H,W) maps; centre: (B,2) points ``(x, y)`` in the maps' pixels.
    Returns:
        (B,(2r+1)^2) samples, ``dy``-major; zero outside the map. Differentiable in ``vol`` and ``centre``.
    """
    B, H, W = vol.shape
    n = 2 * radius + 2  # integer positions the window's bilinear samples touch, per axis
    # far outside, the whole window reads zeros: clamp there so floor() stays a small integer (NaN included)
    far = float(n + 1)
    x = torch.nan_to_num(centre[:, 0], nan=-far).clamp(-far, W - 1 + far)
    y = torch.nan_to_num(centre[:, 1], nan=-far).clamp(-far, H - 1 + far)
    x0, y0 = torch.floor(x), torch.floor(y)
    ax, ay = (x - x0)[:, None, None], (y - y0)[:, None, None]
    offs = torch.arange(-radius, radius + 2, device=vol.device)
    xs = x0.long()[:, None] + offs  # (B,n)
    ys = y0.long()[:, None] + offs
    inside = (((ys >= 0) & (ys < H))[:, :, None] & ((xs >= 0) & (xs < W))[:, None, :]).to(vol.dtype)
    idx = ys.clamp(0, H - 1)[:, :, None] * W + xs.clamp(0, W - 1)[:, None, :]  # (B,n,n)
    patch = vol.reshape(B, H * W).gather(1, idx.reshape(B, n * n)).reshape(B, n, n) * inside
    rows = (1 - ay) * patch[:, :-1] + ay * patch[:, 1:]  # (B,n-1,n)
    return ((1 - ax) * rows[:, :, :-1] + ax * rows[:, :, 1:]).reshape(B, (n - 1) ** 2)


class CorrPyramid:
    """Correlation volumes between source and target feature maps of each edge, pooled into levels.

    Args:
        f1, f2: (E,C,h,w) features of the edge sources and targets.
        levels, radius: pyramid depth and lookup radius (window (2r+1)^2 per level).
    """

    def __init__(self, f1: torch.Tensor, f2: torch.Tensor, levels: int, radius: int):
        self.E, _, self.h, self.w = f1.shape
        self.radius = radius
        vol = correlation_volume(f1, f2)
        self.pyramid = [vol[:, 0]]
        for _ in range(levels - 1):
            vol = F.avg_pool2d(vol, 2, stride=2, ceil_mode=True)
            self.pyramid.append(vol[:, 0])

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        """Look up at ``coords`` (E,h,w,2) grid pixel coordinates -> (E, levels*(2r+1)^2, h, w)."""
        E, h, w = self.E, self.h, self.w
        c = coords.reshape(E * h * w, 2)
        out = [window_lookup(vol, c / 2**lvl, self.radius) for lvl, vol in enumerate(self.pyramid)]
        return torch.cat(out, -1).reshape(E, h, w, -1).permute(0, 3, 1, 2).contiguous()
