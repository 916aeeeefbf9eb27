"""IMU synthesis from an analytic trajectory, with EuRoC-style white noise and bias random walks."""

from __future__ import annotations

import numpy as np

from ..data.types import ImuData, ImuNoise
from ..geometry import GRAVITY_MAGNITUDE
from .trajectory import SmoothTrajectory

GRAVITY_W = np.array([0.0, 0.0, -GRAVITY_MAGNITUDE])
"""Gravity in the synthetic world frame (z up)."""
INITIAL_GYRO_BIAS_STD = 0.003  # rad/s, spread of the bias the sequence starts with
INITIAL_ACCEL_BIAS_STD = 0.03  # m/s^2


def ideal_imu(traj: SmoothTrajectory, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free gyro (N,3) rad/s and accelerometer specific force (N,3) m/s^2, both in body.

    Specific force f_b = R_wb^T (a_w - g_w): at rest it reads +9.81 along body up.
    """
    R = traj.rotation(t)
    acc_w = traj.position(t, order=2)
    f_b = np.einsum("nji,nj->ni", R, acc_w - GRAVITY_W)
    return traj.angular_velocity_body(t), f_b


def simulate_imu(traj: SmoothTrajectory, t: np.ndarray, noise: ImuNoise | None,
                 rng: np.random.Generator) -> tuple[ImuData, np.ndarray, np.ndarray]:
    """Sample IMU measurements at times ``t`` (N,), uniformly spaced.

    Discrete noise from continuous densities: white std = density * sqrt(rate); bias random-walk step std =
    random_walk * sqrt(dt). ``noise=None`` gives exact measurements and zero biases.

    Returns:
        the ImuData, and the true gyro / accel biases (N,3) added to the measurements.
    """
    gyro, acc = ideal_imu(traj, t)
    n = len(t)
    if noise is None:
        z = np.zeros((n, 3))
        return ImuData(t.copy(), gyro, acc), z, z.copy()
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0 / noise.rate_hz
    bg0 = rng.normal(0.0, INITIAL_GYRO_BIAS_STD, 3)
    ba0 = rng.normal(0.0, INITIAL_ACCEL_BIAS_STD, 3)
    bg = bg0 + np.cumsum(rng.normal(0.0, noise.gyro_random_walk * np.sqrt(dt), (n, 3)), axis=0)
    ba = ba0 + np.cumsum(rng.normal(0.0, noise.accel_random_walk * np.sqrt(dt), (n, 3)), axis=0)
    gyro_m = gyro + bg + rng.normal(0.0, noise.gyro_noise_density / np.sqrt(dt), (n, 3))
    acc_m = acc + ba + rng.normal(0.0, noise.accel_noise_density / np.sqrt(dt), (n, 3))
    return ImuData(t.copy(), gyro_m, acc_m), bg, ba
