"""Texture bank for the synthetic renderer: procedural patterns plus real photographs.

Real photographs come from the images bundled inside the scikit-image wheel (read from the package folder
with OpenCV, never through scikit-image's downloader). Procedural textures cover multi-scale noise, bricks,
tiles, stripes, posters and near-uniform (low-texture) surfaces, so the learned confidences see both
well-textured and ambiguous regions. All textures are stored as a mip pyramid for anti-aliased sampling.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

TEXTURE_SIZE = 256
"""Side of every texture at mip level 0 (texels)."""
MIP_LEVELS = 6  # 256 .. 8 texels
PHOTO_EXTENSIONS = (".png", ".jpg")
PROCEDURAL_KINDS = ("noise", "bricks", "tiles", "stripes", "posters", "blobs", "plain")


@dataclass
class TextureBank:
    """Mip-mapped grey textures in one flat buffer.

    Attributes:
        flat: (sum_l K*S_l*S_l,) float32 texel values in [0,1], level-major then texture then row.
        level_offset: (MIP_LEVELS,) start of each level in ``flat``.
        names: K texture names (``photo:brick``, ``noise``, ...).
        is_low_texture: (K,) bool, True for near-uniform textures.
    """

    flat: np.ndarray
    level_offset: np.ndarray
    names: list[str]
    is_low_texture: np.ndarray

    @property
    def count(self) -> int:
        return len(self.names)


def _photo_dir() -> Path | None:
    try:
        import skimage
    except ImportError:  # the generator still works with procedural textures only
        return None
    d = Path(skimage.__file__).parent / "data"
    return d if d.is_dir() else None


def load_photographs(size: int = TEXTURE_SIZE) -> list[tuple[str, np.ndarray]]:
    """Real photographs bundled with scikit-image, grey float32 (size,size) in [0,1]."""
    d = _photo_dir()
    out = []
    if d is None:
        return out
    for p in sorted(d.iterdir()):
        if p.suffix.lower() not in PHOTO_EXTENSIONS:
            continue
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None or min(img.shape) < 64:
            continue
        s = min(img.shape)  # centre square crop keeps the aspect ratio of the content
        y0, x0 = (img.shape[0] - s) // 2, (img.shape[1] - s) // 2
        img = cv2.resize(img[y0:y0 + s, x0:x0 + s], (size, size), interpolation=cv2.INTER_AREA)
        out.append((f"photo:{p.stem}", _normalise(img.astype(np.float32) / 255.0)))
    return out


def _normalise(img: np.ndarray, lo: float = 0.08, hi: float = 0.92) -> np.ndarray:
    """Stretch to [lo, hi] so no texture saturates after shading."""
    a, b = np.percentile(img, 1), np.percentile(img, 99)
    if b - a < 1e-6:
        return np.full_like(img, 0.5 * (lo + hi))
    return np.clip(lo + (hi - lo) * (img - a) / (b - a), 0.0, 1.0).astype(np.float32)


def _value_noise(rng: np.random.Generator, size: int, octaves: int) -> np.ndarray:
    """Tileable multi-octave value noise (size,size)."""
    img = np.zeros((size, size), np.float32)
    amp = 1.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        grid = rng.random((cells, cells)).astype(np.float32)
        # wrap-pad then resize: periodic at the texture border, so tiling shows no seam
        padded = np.pad(grid, ((0, 1), (0, 1)), mode="wrap")
        up = cv2.resize(padded, (size + size // cells, size + size // cells), interpolation=cv2.INTER_CUBIC)
        img += amp * up[:size, :size]
        amp *= rng.uniform(0.45, 0.7)
    return img


def _procedural(kind: str, rng: np.random.Generator, size: int) -> np.ndarray:
    if kind == "noise":
        return _value_noise(rng, size, int(rng.integers(4, 7)))
    if kind == "bricks":
        rows = int(rng.integers(4, 12))
        cols = int(rng.integers(2, 6))
        img = np.zeros((size, size), np.float32)
        bh = size // rows
        mortar = max(1, int(bh * rng.uniform(0.08, 0.2)))
        for r in range(rows):
            shift = (size // cols // 2) * (r % 2)
            for c in range(cols + 1):
                x0 = c * (size // cols) - shift
                v = rng.uniform(0.35, 0.85)
                img[r * bh + mortar: (r + 1) * bh, max(0, x0 + mortar): max(0, x0 + size // cols)] = v
        return img + 0.15 * _value_noise(rng, size, 5)
    if kind == "tiles":
        n = int(rng.integers(2, 9))
        yy, xx = np.mgrid[0:size, 0:size]
        img = (((yy * n // size) + (xx * n // size)) % 2).astype(np.float32)
        img = 0.3 + 0.4 * img
        return img + 0.1 * _value_noise(rng, size, 5)
    if kind == "stripes":
        yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
        freq = int(rng.integers(3, 16))
        ang = rng.uniform(0, np.pi)
        # integer cycles per tile along both axes keep the texture periodic
        fx, fy = np.round(freq * np.cos(ang)), np.round(freq * np.sin(ang))
        img = 0.5 + 0.4 * np.sign(np.sin(2 * np.pi * (fx * xx + fy * yy) / size))
        return img + 0.15 * _value_noise(rng, size, 5)
    if kind == "posters":
        img = np.full((size, size), rng.uniform(0.3, 0.7), np.float32)
        for _ in range(int(rng.integers(5, 25))):
            x0, y0 = rng.integers(0, size, 2)
            w, h = rng.integers(size // 16, size // 3, 2)
            img[y0:y0 + h, x0:x0 + w] = rng.uniform(0.05, 0.95)
            if rng.random() < 0.5:
                cv2.circle(img, (int(rng.integers(0, size)), int(rng.integers(0, size))),
                           int(rng.integers(4, size // 6)), float(rng.uniform(0, 1)), -1)
        return img
    if kind == "blobs":
        n = _value_noise(rng, size, 3)
        return (n > np.median(n)).astype(np.float32) * 0.5 + 0.25 + 0.1 * _value_noise(rng, size, 6)
    if kind == "plain":
        # low texture: faint large-scale shading only
        return 0.5 + 0.03 * _value_noise(rng, size, 2)
    raise ValueError(f"unknown procedural texture {kind!r}")


def _pyramid(img: np.ndarray) -> list[np.ndarray]:
    levels = [img.astype(np.float32)]
    for _ in range(1, MIP_LEVELS):
        prev = levels[-1]
        levels.append(0.25 * (prev[0::2, 0::2] + prev[1::2, 0::2] + prev[0::2, 1::2] + prev[1::2, 1::2]))
    return levels


@functools.lru_cache(maxsize=4)
def build_texture_bank(seed: int = 0, n_procedural: int = 28, use_photos: bool = True) -> TextureBank:
    """Build (and cache per process) the texture bank.

    Args:
        seed: seed of the procedural textures (photos are fixed).
        n_procedural: number of procedural textures, cycling through PROCEDURAL_KINDS.
        use_photos: include the scikit-image photographs.
    """
    rng = np.random.default_rng(seed)
    texs: list[tuple[str, np.ndarray]] = []
    for i in range(n_procedural):
        kind = PROCEDURAL_KINDS[i % len(PROCEDURAL_KINDS)]
        img = _procedural(kind, rng, TEXTURE_SIZE)
        if kind != "plain":
            img = _normalise(img)
        texs.append((kind, np.clip(img, 0, 1).astype(np.float32)))
    if use_photos:
        texs.extend(load_photographs(TEXTURE_SIZE))
    pyramids = [_pyramid(t) for _, t in texs]
    chunks, offsets, off = [], [], 0
    for lvl in range(MIP_LEVELS):
        offsets.append(off)
        block = np.stack([p[lvl] for p in pyramids]).ravel()
        chunks.append(block)
        off += block.size
    low = np.array([n == "plain" for n, _ in texs])
    return TextureBank(np.concatenate(chunks), np.asarray(offsets, np.int64), [n for n, _ in texs], low)


def sample_trilinear(bank: TextureBank, tex_id: np.ndarray, u: np.ndarray, v: np.ndarray,
                     level: np.ndarray) -> np.ndarray:
    """Sample textures with wrap-around, bilinear within and linear between mip levels.

    Args:
        tex_id: (N,) int texture index.
        u, v: (N,) texture coordinates in tiles (1.0 = one texture width), any real value (wraps).
        level: (N,) float mip level (0 = full resolution), clipped to the pyramid.
    Returns:
        (N,) float32 texel values.
    """
    level = np.clip(level, 0.0, MIP_LEVELS - 1.0)
    l0 = np.floor(level).astype(np.int64)
    l1 = np.minimum(l0 + 1, MIP_LEVELS - 1)
    wl = (level - l0).astype(np.float32)
    return (1 - wl) * _sample_level(bank, tex_id, u, v, l0) + wl * _sample_level(bank, tex_id, u, v, l1)


def _sample_level(bank: TextureBank, tex_id, u, v, lvl) -> np.ndarray:
    size = (TEXTURE_SIZE >> lvl).astype(np.int64) if isinstance(lvl, np.ndarray) else TEXTURE_SIZE >> lvl
    x = (u - np.floor(u)) * size - 0.5
    y = (v - np.floor(v)) * size - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(np.float32)
    fy = (y - y0).astype(np.float32)
    x0 = x0.astype(np.int64) % size
    y0 = y0.astype(np.int64) % size
    x1 = (x0 + 1) % size
    y1 = (y0 + 1) % size
    base = bank.level_offset[lvl] + tex_id * size * size
    f = bank.flat
    a = f[base + y0 * size + x0]
    b = f[base + y0 * size + x1]
    c = f[base + y1 * size + x0]
    d = f[base + y1 * size + x1]
    return (1 - fy) * ((1 - fx) * a + fx * b) + fy * ((1 - fx) * c + fx * d)
