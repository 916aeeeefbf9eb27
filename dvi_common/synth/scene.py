"""Random indoor scenes: a textured room with boxes (furniture, panels, floating objects) and a light.

World frame: z up, floor at z = 0, room centred on the origin in x-y. Every object is an oriented box;
the room itself is a box seen from inside. The camera path is confined to a "flight zone" cylinder
(radius ``flight_radius`` around the origin, heights ``flight_z``) that no object intrudes into.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .textures import TextureBank

FACES_PER_BOX = 6
OBJECT_CLEARANCE_M = 0.45  # free space between the flight zone and any object
ROOM_MARGIN_M = (1.2, 3.0)  # the standard room's extra half-extent beyond the flight zone and its clearance


@dataclass
class Scene:
    """Boxes and lighting.

    Attributes:
        center: (B,3) box centres (world). Box 0 is the room (seen from inside).
        half: (B,3) half extents along the box axes.
        R: (B,3,3) world-from-box rotations.
        face_tex: (B*6,) texture id per face, face index = box*6 + axis*2 + (1 if +axis side else 0).
        face_scale: (B*6,) metres per texture tile.
        face_offset: (B*6,2) texture offset in tiles.
        face_albedo: (B*6,) reflectance multiplier.
        light_pos: (3,) point light position; ambient, diffuse: light strengths.
        flight_radius, flight_z: the zone the camera may occupy.
    """

    center: np.ndarray
    half: np.ndarray
    R: np.ndarray
    face_tex: np.ndarray
    face_scale: np.ndarray
    face_offset: np.ndarray
    face_albedo: np.ndarray
    light_pos: np.ndarray
    ambient: float
    diffuse: float
    flight_radius: float
    flight_z: tuple[float, float]

    @property
    def n_boxes(self) -> int:
        return len(self.center)


def _footprint_radius(half: np.ndarray) -> float:
    return float(np.hypot(half[0], half[1]))


def random_scene(rng: np.random.Generator, bank: TextureBank, flight_radius: float,
                 flight_z: tuple[float, float] = (0.9, 1.9), low_texture_prob: float = 0.12,
                 room_margin: tuple[float, float] = ROOM_MARGIN_M) -> Scene:
    """Sample a room whose free central zone fits a camera path of radius ``flight_radius``.

    Args:
        rng: random generator (the only source of randomness: same state, same scene).
        bank: textures to draw from.
        flight_radius: radius (m) of the cylinder the camera path stays in.
        flight_z: (low, high) heights of that cylinder.
        low_texture_prob: chance that a face gets a near-uniform texture.
        room_margin: range (m) of the walls' distance beyond the flight zone and its clearance.
    """
    inner = flight_radius + OBJECT_CLEARANCE_M
    hx = inner + rng.uniform(*room_margin)
    hy = inner + rng.uniform(*room_margin)
    hz = rng.uniform(1.35, 1.8)
    hz = max(hz, 0.5 * (flight_z[1] + OBJECT_CLEARANCE_M))  # a tall flight (a replay) raises the ceiling
    centers = [np.array([0.0, 0.0, hz])]
    halves = [np.array([hx, hy, hz])]
    rots = [np.eye(3)]

    def free(c, h, R):
        # bounding circle outside the flight zone (or the object entirely above/below it)
        r = _footprint_radius(h) if np.allclose(R[2], [0, 0, 1]) else float(np.linalg.norm(h))
        below = c[2] + np.linalg.norm(h) < flight_z[0] - OBJECT_CLEARANCE_M
        return np.hypot(c[0], c[1]) - r > inner or below

    n_floor = int(rng.integers(5, 12))
    for _ in range(200):
        if len(centers) - 1 >= n_floor:
            break
        h = np.array([rng.uniform(0.15, 0.8), rng.uniform(0.15, 0.8), rng.uniform(0.15, 1.1)])
        c = np.array([rng.uniform(-hx + h[0], hx - h[0]), rng.uniform(-hy + h[1], hy - h[1]), h[2]])
        R = Rotation.from_euler("z", rng.uniform(0, np.pi)).as_matrix()
        if free(c, h, R):
            centers.append(c), halves.append(h), rots.append(R)
    # thin panels on the walls (pictures, doors, shelves): strong edges at many scales
    for _ in range(int(rng.integers(3, 8))):
        wall = int(rng.integers(0, 4))
        w, hgt = rng.uniform(0.3, 1.4), rng.uniform(0.3, 1.2)
        z = rng.uniform(hgt + 0.1, 2 * hz - 0.1)
        depth = rng.uniform(0.02, 0.12)
        if wall < 2:
            x = (hx - depth) * (1 if wall == 0 else -1)
            c, h = np.array([x, rng.uniform(-hy + w, hy - w), z - hgt]), np.array([depth, w, hgt])
        else:
            y = (hy - depth) * (1 if wall == 2 else -1)
            c, h = np.array([rng.uniform(-hx + w, hx - w), y, z - hgt]), np.array([w, depth, hgt])
        centers.append(c), halves.append(h), rots.append(np.eye(3))
    # a few floating, arbitrarily rotated objects above the flight zone or beside it
    for _ in range(60):
        if len(centers) >= n_floor + 12:
            break
        h = rng.uniform(0.1, 0.4, 3)
        c = np.array([rng.uniform(-hx + 0.5, hx - 0.5), rng.uniform(-hy + 0.5, hy - 0.5), rng.uniform(0.4, 2 * hz - 0.4)])
        R = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
        if free(c, h, R) and rng.random() < 0.5:
            centers.append(c), halves.append(h), rots.append(R)

    B = len(centers)
    n_faces = B * FACES_PER_BOX
    tex = rng.integers(0, bank.count, n_faces)
    low_ids = np.nonzero(bank.is_low_texture)[0]
    if len(low_ids):
        low = rng.random(n_faces) < low_texture_prob
        tex[low] = rng.choice(low_ids, int(low.sum()))
    # texture scale: metres per tile; log-uniform gives detail at several scales
    scale = np.exp(rng.uniform(np.log(0.4), np.log(3.0), n_faces))
    light = np.array([rng.uniform(-hx / 2, hx / 2), rng.uniform(-hy / 2, hy / 2), 2 * hz - 0.2])
    return Scene(
        center=np.asarray(centers), half=np.asarray(halves), R=np.asarray(rots),
        face_tex=tex.astype(np.int64), face_scale=scale, face_offset=rng.random((n_faces, 2)),
        face_albedo=rng.uniform(0.55, 1.0, n_faces), light_pos=light,
        ambient=float(rng.uniform(0.35, 0.6)), diffuse=float(rng.uniform(0.4, 0.9)),
        flight_radius=flight_radius, flight_z=flight_z,
    )
