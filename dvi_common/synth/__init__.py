"""Synthetic visual-inertial data: random textured rooms, smooth trajectories, exact IMU, ASL output."""

from .generator import Clip, SynthConfig, SyntheticWorld, random_clip

__all__ = ["Clip", "SynthConfig", "SyntheticWorld", "random_clip"]
