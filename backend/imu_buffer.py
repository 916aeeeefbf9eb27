"""A growing, trimmable buffer of IMU samples for streaming use (the backend's ``add_imu``)."""

from __future__ import annotations

import logging

import numpy as np

from dvi_common.data.types import ImuData

from .imu import GAP_RATIO

log = logging.getLogger(__name__)

_INITIAL_CAPACITY = 4096


class ImuBuffer:
    """Time-ordered body-frame IMU samples; out-of-order samples are dropped with a warning.

    Args:
        rate_hz: nominal rate, for gap detection (a gap is logged once, when it is closed).
    """

    def __init__(self, rate_hz: float):
        self.rate_hz = rate_hz
        self._t = np.empty(_INITIAL_CAPACITY)
        self._w = np.empty((_INITIAL_CAPACITY, 3))
        self._a = np.empty((_INITIAL_CAPACITY, 3))
        self._n = 0
        self.gaps: list[tuple[float, float]] = []

    def __len__(self) -> int:
        return self._n

    @property
    def t_last(self) -> float:
        """Time of the newest sample (-inf when empty)."""
        return float(self._t[self._n - 1]) if self._n else -np.inf

    def add(self, t: float, gyro, accel) -> bool:
        """Append one sample (gyro (3,) rad/s, accel (3,) m/s^2); False if it was out of order."""
        if self._n and t <= self._t[self._n - 1]:
            log.warning("IMU sample at t=%.6f is not after the previous one (%.6f): dropped", t, self.t_last)
            return False
        if self._n and t - self._t[self._n - 1] > GAP_RATIO / self.rate_hz:
            log.warning("IMU gap of %.3f s after t=%.6f", t - self.t_last, self.t_last)
            self.gaps.append((self.t_last, float(t)))
        if self._n == len(self._t):
            self._t = np.concatenate([self._t, np.empty_like(self._t)])
            self._w = np.concatenate([self._w, np.empty_like(self._w)])
            self._a = np.concatenate([self._a, np.empty_like(self._a)])
        self._t[self._n], self._w[self._n], self._a[self._n] = t, gyro, accel
        self._n += 1
        return True

    def data(self) -> ImuData:
        """All buffered samples as :class:`ImuData` (views, do not modify)."""
        n = self._n
        return ImuData(self._t[:n], self._w[:n], self._a[:n], list(self.gaps))

    def trim_before(self, t: float) -> None:
        """Forget samples older than the last one at or before ``t`` (it is kept for interpolation)."""
        i = max(int(np.searchsorted(self._t[:self._n], t, side="right")) - 2, 0)
        if i <= 0:
            return
        m = self._n - i
        self._t[:m], self._w[:m], self._a[:m] = self._t[i:self._n], self._w[i:self._n], self._a[i:self._n]
        self._n = m
        self.gaps = [g for g in self.gaps if g[1] >= self._t[0]]
