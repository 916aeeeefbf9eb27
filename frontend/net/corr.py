"""All-pairs correlation pyramid with lookup at projected coordinates (DROID / RAFT style)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def correlation_volume(f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
    """All-pairs dot products: f1, f2 (E,C,h,w) -> (E*h*w, 1, h, w), scaled by 1/sqrt(C)."""
    E, C, h, w = f1.shape
    corr = torch.einsum("ecp,ecq->epq", f1.reshape(E, C, h * w), f2.reshape(E, C, h * w)) / C**0.5
    return corr.reshape(E * h * w, 1, h, w)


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
        self.pyramid = [vol]
        for _ in range(levels - 1):
            vol = F.avg_pool2d(vol, 2, stride=2, ceil_mode=True)
            self.pyramid.append(vol)
        r = torch.arange(-radius, radius + 1, dtype=f1.dtype, device=f1.device)
        dy, dx = torch.meshgrid(r, r, indexing="ij")
        self.delta = torch.stack([dx, dy], -1).reshape(1, (2 * radius + 1) ** 2, 1, 2)

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        """Look up at ``coords`` (E,h,w,2) grid pixel coordinates -> (E, levels*(2r+1)^2, h, w)."""
        E, h, w = self.E, self.h, self.w
        out = []
        c = coords.reshape(E * h * w, 1, 1, 2)
        for lvl, vol in enumerate(self.pyramid):
            H, W = vol.shape[-2:]
            pts = c / 2**lvl + self.delta  # (EHW, K, 1, 2)
            gx = 2 * pts[..., 0] / max(W - 1, 1) - 1
            gy = 2 * pts[..., 1] / max(H - 1, 1) - 1
            s = F.grid_sample(vol, torch.stack([gx, gy], -1), mode="bilinear", padding_mode="zeros",
                              align_corners=True)  # (EHW,1,K,1)
            out.append(s.reshape(E, h, w, -1))
        return torch.cat(out, -1).permute(0, 3, 1, 2).contiguous()
