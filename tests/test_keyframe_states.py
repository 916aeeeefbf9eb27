"""Keyframe states (velocity, IMU biases) beside keyframes.tum: the file, and the run metrics scored from it."""

from __future__ import annotations

import numpy as np
import pytest

from dvi_common.data.types import Trajectory
from dvi_common.errors import DataError
from dvi_common.evaluation import bias_errors
from dvi_common.trajectory_io import STATES_FILE, read_states, write_keyframes, write_states
from dvi_slam.run import KEYFRAMES_FILE, METRICS_FILE, clear_outputs


def _poses(n: int) -> np.ndarray:
    return np.repeat(np.eye(4)[None], n, 0)


def _states(t: np.ndarray, seed: int = 3) -> Trajectory:
    rng = np.random.default_rng(seed)
    n = len(t)
    return Trajectory(t, _poses(n), rng.normal(size=(n, 3)), 1e-3 * rng.normal(size=(n, 3)),
                      1e-2 * rng.normal(size=(n, 3)))


def test_keyframe_states_round_trip(tmp_path):
    est = _states(1.0 + 0.1 * np.arange(5))
    write_keyframes(tmp_path, est)
    back = read_states(tmp_path / STATES_FILE)
    assert (tmp_path / "keyframes.tum").is_file()
    assert np.allclose(back.t, est.t)
    for a, b in ((back.velocity, est.velocity), (back.gyro_bias, est.gyro_bias), (back.accel_bias, est.accel_bias)):
        assert np.allclose(a, b, atol=1e-9)


def test_keyframe_states_refuse_what_they_cannot_hold(tmp_path):
    with pytest.raises(ValueError, match="no velocities"):
        write_states(tmp_path / "s.csv", Trajectory(np.zeros(2), _poses(2)))
    write_keyframes(tmp_path / "vo", Trajectory(np.arange(2.0), _poses(2)))  # visual-only: poses, no states
    assert (tmp_path / "vo" / "keyframes.tum").is_file() and not (tmp_path / "vo" / STATES_FILE).exists()
    bad = tmp_path / "bad.csv"
    zeros = ",".join(["0"] * 9)
    bad.write_text(f"2.0,{zeros}\n1.0,{zeros}\n")
    with pytest.raises(DataError, match="time-ordered"):
        read_states(bad)
    bad.write_text("1.0,nan," + ",".join(["0"] * 8) + "\n")
    with pytest.raises(DataError, match="NaN or infinite"):
        read_states(bad)
    bad.write_text("1.0,0,0\n")
    with pytest.raises(DataError, match="columns"):
        read_states(bad)


def test_bias_errors_read_a_steady_offset_and_ignore_keyframes_outside_the_truth():
    gt = _states(np.linspace(0.0, 10.0, 101), seed=1)
    offset_g, offset_a = np.array([0.0, 0.0, 3e-3]), np.array([0.02, 0.0, -0.01])
    t = np.array([1.05, 2.5, 7.25, 12.0])  # the last lies after the truth ends
    ref_g = np.stack([np.interp(t, gt.t, gt.gyro_bias[:, a]) for a in range(3)], -1)
    ref_a = np.stack([np.interp(t, gt.t, gt.accel_bias[:, a]) for a in range(3)], -1)
    ref_g[-1] += 1.0  # far off, but outside the truth's range: not scored
    est = Trajectory(t, _poses(4), np.zeros((4, 3)), ref_g + offset_g, ref_a + offset_a)
    e = bias_errors(est, gt)
    assert e["gyro_bias_rmse"] == pytest.approx(3e-3)
    assert np.allclose(e["gyro_bias_mean_err"], offset_g)
    assert e["accel_bias_rmse"] == pytest.approx(np.linalg.norm(offset_a))
    assert np.allclose(e["accel_bias_mean_err"], offset_a)
    assert bias_errors(Trajectory(t, _poses(4)), gt) is None  # no estimated biases
    assert bias_errors(est, Trajectory(gt.t, _poses(len(gt.t)))) is None  # truth without biases
    assert bias_errors(Trajectory(t + 100.0, _poses(4), est.velocity, est.gyro_bias, est.accel_bias), gt) is None


def test_a_run_clears_the_previous_runs_end_files(tmp_path):
    for name in (KEYFRAMES_FILE, STATES_FILE, METRICS_FILE, "keep.txt"):
        (tmp_path / name).write_text("old\n")
    clear_outputs(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
    clear_outputs(tmp_path / "missing")  # a fresh folder: nothing to clear, no error
