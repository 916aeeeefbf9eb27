"""Vectorised numpy ray casting of a :class:`Scene` into grey images and z-depth maps.

Rays go through pixel centres of a pinhole camera. Shading is view-independent (ambient + Lambertian point
light with distance fall-off), so a surface point has the same intensity in every frame: the brightness
constancy that flow and photometric/feature-metric factors rely on holds up to image noise and exposure.
Textures are sampled trilinearly from mip maps to avoid aliasing at distance.
"""

from __future__ import annotations

import numpy as np

from .scene import FACES_PER_BOX, Scene
from .textures import TEXTURE_SIZE, TextureBank, sample_trilinear

_EPS_T = 1e-4  # ignore intersections this close to the ray origin (m along the unnormalised ray)
_DIR_EPS = 1e-12
LIGHT_FALLOFF_M = 4.0  # distance at which the point light's contribution halves


def pixel_rays(width: int, height: int, K: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions (H*W,3) with unit z (so ray parameter = z-depth)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x = (u.ravel() - K[0, 2]) / K[0, 0]
    y = (v.ravel() - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=1)


_UNIT_CORNERS = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1)  # (3,8)
_WINDOW_MARGIN_PX = 2


def _screen_window(scene: Scene, b: int, T_wc: np.ndarray, K: np.ndarray, width: int,
                   height: int) -> tuple[slice, slice] | None:
    """Pixel rectangle (rows, cols) that box ``b`` can cover, None if it is off screen or behind.

    A box with corners behind the camera may still cover any pixel, so it gets the whole image.
    """
    R, c, h = scene.R[b], scene.center[b], scene.half[b]
    cw = c[:, None] + R @ (h[:, None] * _UNIT_CORNERS)
    pc = T_wc[:3, :3].T @ (cw - T_wc[:3, 3:4])
    z = pc[2]
    if np.all(z <= 0):
        return None
    if np.any(z <= _EPS_T):
        return slice(None), slice(None)
    u = K[0, 0] * pc[0] / z + K[0, 2]
    v = K[1, 1] * pc[1] / z + K[1, 2]
    u0 = max(int(np.floor(u.min())) - _WINDOW_MARGIN_PX, 0)
    u1 = min(int(np.ceil(u.max())) + _WINDOW_MARGIN_PX + 1, width)
    v0 = max(int(np.floor(v.min())) - _WINDOW_MARGIN_PX, 0)
    v1 = min(int(np.ceil(v.max())) + _WINDOW_MARGIN_PX + 1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return slice(v0, v1), slice(u0, u1)


def render(scene: Scene, bank: TextureBank, T_wc: np.ndarray, K: np.ndarray, width: int, height: int,
           rays_c: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Render one view.

    Args:
        scene, bank: what to draw.
        T_wc: (4,4) world-from-camera pose (OpenCV optical camera frame).
        K: (3,3) intrinsics; width, height: image size.
        rays_c: optional cached :func:`pixel_rays` output.
    Returns:
        radiance (H,W) float32 (about 0..1 before exposure) and depth (H,W) float32 z-depth in metres.
    """
    if rays_c is None:
        rays_c = pixel_rays(width, height, K)
    R_wc, o = T_wc[:3, :3], T_wc[:3, 3]
    dT = (R_wc @ rays_c.T).reshape(3, height, width)  # world directions, unnormalised (camera z = 1)
    best_t = np.full((height, width), np.inf)
    best_box = np.full((height, width), -1, dtype=np.int64)
    best_axis = np.zeros((height, width), dtype=np.int64)
    best_pos = np.zeros((height, width), dtype=bool)

    for b in range(scene.n_boxes):
        Rb = scene.R[b]
        h = scene.half[b]
        win = (slice(None), slice(None)) if b == 0 else _screen_window(scene, b, T_wc, K, width, height)
        if win is None:
            continue
        ol = Rb.T @ (o - scene.center[b])
        sub = dT[(slice(None),) + win]
        dl = np.einsum("ji,jhw->ihw", Rb, sub)  # Rb^T d, component-major keeps every row contiguous
        dl[np.abs(dl) < _DIR_EPS] = _DIR_EPS
        inv = 1.0 / dl
        t1 = (-h - ol)[:, None, None] * inv
        t2 = (h - ol)[:, None, None] * inv
        if b == 0:  # the room: we are inside, take the exit point
            cand = np.maximum(t1, t2)
            t = np.minimum(np.minimum(cand[0], cand[1]), cand[2])
            hit = t > _EPS_T
        else:
            cand = np.minimum(t1, t2)
            t = np.maximum(np.maximum(cand[0], cand[1]), cand[2])
            t_out = np.minimum(np.minimum(np.maximum(t1[0], t2[0]), np.maximum(t1[1], t2[1])),
                               np.maximum(t1[2], t2[2]))
            hit = (t <= t_out) & (t > _EPS_T)
        bt = best_t[win]
        better = hit & (t < bt)
        if not better.any():
            continue
        ti = t[better]
        # the face axis is the one whose slab distance equals the hit distance
        axis = np.where(cand[0][better] == ti, 0, np.where(cand[1][better] == ti, 1, 2))
        bt[better] = ti
        best_box[win][better] = b
        best_axis[win][better] = axis
        dax = np.where(axis == 0, dl[0][better], np.where(axis == 1, dl[1][better], dl[2][better]))
        # which face of that axis: for the exit face the ray moves towards it, for the entry face away
        best_pos[win][better] = (dax > 0) if b == 0 else (dax < 0)

    best_t, best_box, best_axis, best_pos = (a.ravel() for a in (best_t, best_box, best_axis, best_pos))
    n = best_t.size
    d = dT.reshape(3, -1).T
    miss = best_box < 0
    if miss.any():  # cannot happen inside a closed room; guard against a camera placed outside
        best_t[miss] = 1e3
        best_box[miss] = 0
    p = o + best_t[:, None] * d
    face = best_box * FACES_PER_BOX + best_axis * 2 + best_pos
    # local coordinates of the hit on its face -> texture coordinates
    Rb = scene.R[best_box]  # (N,3,3)
    pl = np.einsum("nji,nj->ni", Rb, p - scene.center[best_box])
    ua = (best_axis + 1) % 3
    va = (best_axis + 2) % 3
    ar = np.arange(n)
    su = pl[ar, ua]
    sv = pl[ar, va]
    scale = scene.face_scale[face]
    u = su / scale + scene.face_offset[face, 0]
    v = sv / scale + scene.face_offset[face, 1]
    # world normal of the face, pointing towards the viewer side
    sign = np.where(best_pos, 1.0, -1.0) * np.where(best_box == 0, -1.0, 1.0)
    normal = Rb[ar, :, best_axis] * sign[:, None]
    ray_len = np.linalg.norm(d, axis=1)
    cos_view = np.abs(np.einsum("ni,ni->n", normal, d)) / ray_len
    # mip level from the pixel footprint in texels (grazing angles stretch it)
    footprint_m = best_t * ray_len / K[0, 0] / np.sqrt(np.maximum(cos_view, 0.05))
    level = np.log2(np.maximum(footprint_m / scale * TEXTURE_SIZE, 1e-6))
    tex = sample_trilinear(bank, scene.face_tex[face], u, v, level)
    to_light = scene.light_pos - p
    dist = np.linalg.norm(to_light, axis=1)
    lambert = np.maximum(np.einsum("ni,ni->n", normal, to_light) / dist, 0.0)
    shade = scene.ambient + scene.diffuse * lambert / (1.0 + (dist / LIGHT_FALLOFF_M) ** 2)
    radiance = (scene.face_albedo[face] * tex * shade).astype(np.float32)
    return radiance.reshape(height, width), best_t.astype(np.float32).reshape(height, width)
