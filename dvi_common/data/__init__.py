"""Dataset readers behind one :class:`Sequence` interface; :func:`open_sequence` picks the reader."""

from .open import open_sequence
from .sequence import Sequence
from .types import EUROC_IMU_NOISE, Frame, ImuData, ImuNoise, PinholeCamera, Trajectory

__all__ = ["open_sequence", "Sequence", "Frame", "ImuData", "ImuNoise", "PinholeCamera", "Trajectory",
           "EUROC_IMU_NOISE"]
