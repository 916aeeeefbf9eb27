"""All-pairs correlation pyramid with lookup at projected coordinates (DROID / RAFT style)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F


def correlation_volume(f1: torch.Tensor, f2: torch.Tensor) -> torch.Tensor:
    """All-pairs dot products: f1, f2 (E,C,h,w) -> (E*h*w, 1, h, w), scaled by 1/sqrt(C)."""
    E, C, h, w = f1.shape
    # scale the (small) features rather than the (h*w)^2 volume: one pass over the volume fewer
    corr = torch.bmm((f1.reshape(E, C, h * w) / C**0.5).transpose(1, 2), f2.reshape(E, C, h * w))
    return corr.reshape(E * h * w, 1, h, w)


def window_lookup(vol: torch.Tensor | Sequence[torch.Tensor], centre: torch.Tensor, radius: int) -> torch.Tensor:
    """Bilinear samples of each map on a square window of integer offsets around a point.

    Equivalent to ``grid_sample(..., mode="bilinear", padding_mode="zeros", align_corners=True)`` at the
    points ``centre + (dx, dy)``, ``dx, dy`` in ``-radius..radius``, but the window's offsets are whole
    pixels, so all its points share one pair of bilinear weights. One gather of a (2r+2)^2 patch and two
    blends replace (2r+1)^2 independent four-corner samples (and a scatter of that patch their backward).
    (On a map one pixel wide or tall, ``grid_sample`` with ``align_corners=True`` cannot normalise that axis
    and reads the one column everywhere; here that map, like any, reads zeros beside it.)

    Args:
        vol: (B,H,W) maps, or a sequence of (B_k,H,W) pieces of them (sum B_k = B; the maps of edges whose
            volumes are kept apart), read without joining them; centre: (B,2) points ``(x, y)`` in the maps'
            pixels.
    Returns:
        (B,(2r+1)^2) samples, ``dy``-major; zero outside the map. Differentiable in ``vol`` and ``centre``.
    """
    pieces = [vol] if isinstance(vol, torch.Tensor) else list(vol)
    H, W = pieces[0].shape[1:]
    B = centre.shape[0]
    if (maps := sum(p.shape[0] for p in pieces)) != B:
        raise ValueError(f"window lookup: {B} points for {maps} maps")
    n = 2 * radius + 2  # integer positions the window's bilinear samples touch, per axis
    # far outside, the whole window reads zeros: clamp there so floor() stays a small integer (NaN included)
    far = float(n + 1)
    x = torch.nan_to_num(centre[:, 0], nan=-far).clamp(-far, W - 1 + far)
    y = torch.nan_to_num(centre[:, 1], nan=-far).clamp(-far, H - 1 + far)
    x0, y0 = torch.floor(x), torch.floor(y)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    offs = torch.arange(-radius, radius + 2, device=centre.device)
    xs = x0.long()[:, None] + offs  # (B,n)
    ys = y0.long()[:, None] + offs
    # zero padding, folded into the per-axis bilinear weights: the mask is separable (row in x column in)
    dtype = pieces[0].dtype
    in_y, in_x = ((ys >= 0) & (ys < H)).to(dtype), ((xs >= 0) & (xs < W)).to(dtype)  # (B,n)
    wy0, wy1 = ((1 - ay) * in_y[:, :-1])[:, :, None], (ay * in_y[:, 1:])[:, :, None]  # (B,n-1,1)
    wx0, wx1 = ((1 - ax) * in_x[:, :-1])[:, None], (ax * in_x[:, 1:])[:, None]  # (B,1,n-1)
    idx = (ys.clamp(0, H - 1)[:, :, None] * W + xs.clamp(0, W - 1)[:, None, :]).reshape(B, n * n)
    parts, at = [], 0
    for p in pieces:
        parts.append(p.reshape(p.shape[0], H * W).gather(1, idx[at:at + p.shape[0]]))
        at += p.shape[0]
    patch = (parts[0] if len(parts) == 1 else torch.cat(parts)).reshape(B, n, n)
    rows = wy0 * patch[:, :-1] + wy1 * patch[:, 1:]  # (B,n-1,n)
    return (wx0 * rows[:, :, :-1] + wx1 * rows[:, :, 1:]).reshape(B, (n - 1) ** 2)


def _rows(pieces: list[torch.Tensor], start: int, count: int) -> torch.Tensor:
    """Rows ``start .. start+count`` of the maps split into ``pieces`` (a view: edges never straddle two)."""
    for p in pieces:
        if start < p.shape[0]:
            if start + count > p.shape[0]:
                raise IndexError("rows straddle two pieces of the pyramid's maps")
            return p[start:start + count]
        start -= p.shape[0]
    raise IndexError("rows beyond the pyramid's maps")


class CorrPyramid:
    """Correlation volumes between source and target feature maps of each edge, pooled into levels.

    Each level is kept as a list of pieces (edges' maps, in edge order): one piece when built, one per
    source pyramid when :meth:`join` puts kept single-edge pyramids together (no copy of their volumes).

    Args:
        f1, f2: (E,C,h,w) features of the edge sources and targets.
        levels, radius: pyramid depth and lookup radius (window (2r+1)^2 per level).
    """

    def __init__(self, f1: torch.Tensor, f2: torch.Tensor, levels: int, radius: int):
        E, _, h, w = f1.shape
        vol = correlation_volume(f1, f2)
        maps = [vol[:, 0]]
        for _ in range(levels - 1):
            vol = F.avg_pool2d(vol, 2, stride=2, ceil_mode=True)
            maps.append(vol[:, 0])
        self._set(E, h, w, radius, [[m] for m in maps])

    def _set(self, E: int, h: int, w: int, radius: int, levels: list[list[torch.Tensor]]) -> None:
        """``levels[l]``: pieces (E_k*h*w, ceil(h/2^l), ceil(w/2^l)), sum E_k = E, the maps of source pixel
        ``p`` of edge ``e`` at row ``e*h*w + p``."""
        self.E, self.h, self.w, self.radius = E, h, w, radius
        self.levels = levels

    @classmethod
    def _of(cls, E: int, h: int, w: int, radius: int, levels: list[list[torch.Tensor]]) -> CorrPyramid:
        """A pyramid over given levels (see :meth:`_set`), without building volumes."""
        out = object.__new__(cls)
        out._set(E, h, w, radius, levels)
        return out

    @property
    def nbytes(self) -> int:
        """Memory the pyramid's levels hold."""
        return sum(p.numel() * p.element_size() for lv in self.levels for p in lv)

    def edge(self, k: int) -> CorrPyramid:
        """The pyramid of edge ``k`` alone (E=1; views of this one's levels, no copy)."""
        if not 0 <= k < self.E:
            raise IndexError(f"edge {k} of a pyramid over {self.E}")
        n = self.h * self.w
        return self._of(1, self.h, self.w, self.radius, [[_rows(lv, k * n, n)] for lv in self.levels])

    def copy(self) -> CorrPyramid:
        """A pyramid with its own copy of the levels (a view's copy no longer holds its base alive)."""
        return self._of(self.E, self.h, self.w, self.radius, [[p.clone() for p in lv] for lv in self.levels])

    @classmethod
    def join(cls, pyramids: Sequence[CorrPyramid]) -> CorrPyramid:
        """One pyramid over the edges of ``pyramids``, in order (same grid, levels and radius)."""
        first = pyramids[0]
        if any((p.h, p.w, p.radius, len(p.levels)) != (first.h, first.w, first.radius, len(first.levels))
               for p in pyramids):
            raise ValueError("correlation pyramids to join differ in grid, levels or radius")
        return cls._of(sum(p.E for p in pyramids), first.h, first.w, first.radius,
                       [[piece for p in pyramids for piece in p.levels[lvl]] for lvl in range(len(first.levels))])

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        """Look up at ``coords`` (E,h,w,2) grid pixel coordinates -> (E, levels*(2r+1)^2, h, w)."""
        E, h, w = self.E, self.h, self.w
        c = coords.reshape(E * h * w, 2)
        out = [window_lookup(lv, c / 2**lvl, self.radius) for lvl, lv in enumerate(self.levels)]
        return torch.cat(out, -1).reshape(E, h, w, -1).permute(0, 3, 1, 2).contiguous()
