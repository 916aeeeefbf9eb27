"""Smooth random body trajectories with analytic derivatives (for exact IMU synthesis).

Position is an orbit around the room centre plus a sum of sinusoids; attitude is ZYX Euler angles
(yaw about world z, then pitch, then roll), each a sum of sinusoids (yaw also turns with the orbit).
Everything is C-infinity, so velocity, acceleration and body angular rate are closed-form.
Body frame: x forward, y left, z up (the camera looks along body x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import make_T

MOTION_PROFILES = {
    # speed (m/s) of the orbit, amplitude of position wiggles (m), attitude wiggle amplitudes (rad)
    "slow": dict(speed=(0.25, 0.5), wiggle=0.25, wiggle_freq=(0.05, 0.3), yaw_amp=0.35, pitch_amp=0.12,
                 roll_amp=0.08, att_freq=(0.05, 0.3)),
    "fast": dict(speed=(0.8, 1.4), wiggle=0.45, wiggle_freq=(0.15, 0.8), yaw_amp=0.6, pitch_amp=0.25,
                 roll_amp=0.2, att_freq=(0.15, 0.8)),
}
N_SINUSOIDS = 3


@dataclass
class SumOfSines:
    """f(t) = c + r*t + sum_k a_k sin(w_k t + p_k), with exact derivatives."""

    c: float
    rate: float
    a: np.ndarray
    w: np.ndarray
    p: np.ndarray

    def __call__(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)[..., None]
        arg = self.w * t + self.p
        if order == 0:
            return self.c + self.rate * t[..., 0] + (self.a * np.sin(arg)).sum(-1)
        if order == 1:
            return self.rate + (self.a * self.w * np.cos(arg)).sum(-1)
        if order == 2:
            return -(self.a * self.w**2 * np.sin(arg)).sum(-1)
        raise ValueError("order must be 0, 1 or 2")


class SmoothTrajectory:
    """A random smooth trajectory inside a cylinder of radius ``max_radius`` at heights ``z_range``."""

    def __init__(self, rng: np.random.Generator, motion: str = "slow", max_radius: float = 1.5,
                 z_range: tuple[float, float] = (0.9, 1.9)):
        if motion not in MOTION_PROFILES:
            raise ValueError(f"motion must be one of {sorted(MOTION_PROFILES)}, got {motion!r}")
        prof = MOTION_PROFILES[motion]
        wig = prof["wiggle"]
        orbit_r = max(max_radius - 2 * wig, 0.2) * rng.uniform(0.6, 1.0)
        speed = rng.uniform(*prof["speed"])
        omega = speed / orbit_r * rng.choice([-1.0, 1.0])
        phase = rng.uniform(0, 2 * np.pi)

        def sines(amp_total: float, freq: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            a = rng.dirichlet(np.ones(N_SINUSOIDS)) * amp_total  # sum of |a| bounds the excursion
            return a, 2 * np.pi * rng.uniform(*freq, N_SINUSOIDS), rng.uniform(0, 2 * np.pi, N_SINUSOIDS)

        # x = r cos(omega t + phase) is a sinusoid with amplitude r: append it as one more term
        ax, wx, px = sines(wig, prof["wiggle_freq"])
        ay, wy, py = sines(wig, prof["wiggle_freq"])
        self.x = SumOfSines(0.0, 0.0, np.append(ax, orbit_r), np.append(wx, omega), np.append(px, phase + np.pi / 2))
        self.y = SumOfSines(0.0, 0.0, np.append(ay, orbit_r), np.append(wy, omega), np.append(py, phase))
        zc = 0.5 * (z_range[0] + z_range[1])
        zamp = min(0.5 * (z_range[1] - z_range[0]), wig)
        self.z = SumOfSines(zc, 0.0, *sines(zamp, prof["wiggle_freq"]))
        # the camera looks at a random fixed angle relative to the orbit direction (outwards, along, across)
        yaw0 = phase + rng.uniform(-np.pi, np.pi)
        self.yaw = SumOfSines(yaw0, omega, *sines(prof["yaw_amp"], prof["att_freq"]))
        self.pitch = SumOfSines(rng.uniform(-0.1, 0.1), 0.0, *sines(prof["pitch_amp"], prof["att_freq"]))
        self.roll = SumOfSines(0.0, 0.0, *sines(prof["roll_amp"], prof["att_freq"]))
        self.max_radius = max_radius

    def position(self, t: np.ndarray, order: int = 0) -> np.ndarray:
        """(N,3) world position (order 0), velocity (1) or acceleration (2) of the body."""
        return np.stack([self.x(t, order), self.y(t, order), self.z(t, order)], axis=-1)

    def rotation(self, t: np.ndarray) -> np.ndarray:
        """(N,3,3) world-from-body rotations R = Rz(yaw) Ry(pitch) Rx(roll)."""
        e = np.stack([self.yaw(t), self.pitch(t), self.roll(t)], axis=-1).reshape(-1, 3)
        return Rotation.from_euler("ZYX", e).as_matrix().reshape(np.shape(t) + (3, 3))

    def pose(self, t: np.ndarray) -> np.ndarray:
        """(N,4,4) world-from-body ``T_wb``."""
        return make_T(self.rotation(t), self.position(t))

    def angular_velocity_body(self, t: np.ndarray) -> np.ndarray:
        """(N,3) body angular rate (rad/s, in body), from the ZYX Euler-rate relation."""
        yd, pd, rd = self.yaw(t, 1), self.pitch(t, 1), self.roll(t, 1)
        p, r = self.pitch(t), self.roll(t)
        wx = rd - yd * np.sin(p)
        wy = pd * np.cos(r) + yd * np.cos(p) * np.sin(r)
        wz = -pd * np.sin(r) + yd * np.cos(p) * np.cos(r)
        return np.stack([wx, wy, wz], axis=-1)
