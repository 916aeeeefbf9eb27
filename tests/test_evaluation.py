"""Tests for dvi_common.evaluation (ATE / RPE via evo) and dvi_common.plotting."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dvi_common.data.types import Trajectory
from dvi_common.errors import DataError
from dvi_common.evaluation import EvalResult, evaluate, from_evo, heading_errors_deg, load_trajectory, to_evo
from dvi_common.geometry import make_T, pos_quat_from_T
from dvi_common.plotting import plot_trajectories
from dvi_common.trajectory_io import read_tum, write_tum

REPO_ROOT = Path(__file__).resolve().parents[1]
EUROC_EXCERPT = REPO_ROOT.parent / "shared" / "data" / "euroc_V1_01_excerpt"
EUROC_VICON_TUM = EUROC_EXCERPT / "mav0" / "state_groundtruth_estimate0" / "original_vicon_groundtruth_tum.txt"

N_POSES = 300
DURATION_S = 30.0  # 10 Hz
EXACT_TOL = 1e-6  # "ATE ~ 0" after an exact alignment
KNOWN_TOL = 1e-9  # errors that are known in closed form
TUM_TOL = 1e-9  # TUM files carry 9 decimals: stamps, positions and quaternions are rounded by <= 5e-10
TUM_ROT_TOL = 4e-9  # rotation matrices are quadratic in q: |dR| <~ 4 |dq| (measured ~1.5e-9)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- helpers

def smooth_trajectory(rng: np.random.Generator, n: int = N_POSES, duration: float = DURATION_S) -> Trajectory:
    """Random smooth T_wb (n,4,4): positions and Euler angles are sums of random sinusoids."""
    t = np.linspace(0.0, duration, n, endpoint=False)

    def sinusoids(n_terms: int, amp: tuple[float, float], dims: int) -> np.ndarray:
        out = np.zeros((n, dims))
        for d in range(dims):
            for _ in range(n_terms):
                a, f, ph = rng.uniform(*amp), rng.uniform(0.02, 0.2), rng.uniform(0, 2 * np.pi)
                out[:, d] += a * np.sin(2 * np.pi * f * t + ph)
        return out

    pos = sinusoids(3, (0.5, 3.0), 3)
    R = Rotation.from_euler("zyx", sinusoids(2, (0.1, 0.8), 3)).as_matrix()
    return Trajectory(t, make_T(R, pos))


def random_sim3(rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """(4,4) matrix [s R | t; 0 1] with a random rotation and translation."""
    S = make_T(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(scale=5.0, size=3))
    S[:3, :3] *= scale
    return S


def apply_sim3(traj: Trajectory, S: np.ndarray) -> Trajectory:
    """World change by a similarity: R -> R_S R, p -> s R_S p + t (rotations stay orthonormal)."""
    s = np.cbrt(np.linalg.det(S[:3, :3]))
    R_S = S[:3, :3] / s
    R = np.einsum("ij,njk->nik", R_S, traj.T[:, :3, :3])
    p = traj.positions @ S[:3, :3].T + S[:3, 3]
    return Trajectory(traj.t.copy(), make_T(R, p))


def with_offsets(traj: Trajectory, offsets: np.ndarray) -> Trajectory:
    """Copy of ``traj`` with (N,3) (or (3,)) added to its positions."""
    T = traj.T.copy()
    T[:, :3, 3] += offsets
    return Trajectory(traj.t.copy(), T)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


@pytest.fixture
def gt(rng) -> Trajectory:
    return smooth_trajectory(rng)


# ----------------------------------------------------------------------------- conversion

def test_evo_round_trip(gt):
    ev = to_evo(gt)
    assert ev.num_poses == len(gt)
    back = from_evo(ev)
    np.testing.assert_array_equal(back.t, gt.t)
    np.testing.assert_allclose(back.T, gt.T, atol=1e-12)
    # evo mutates poses in place when aligning; the source trajectory must not change
    ev.transform(random_sim3(np.random.default_rng(1)))
    np.testing.assert_allclose(from_evo(to_evo(gt)).T, gt.T, atol=0)


# ----------------------------------------------------------------------------- (a) SE(3)

def test_se3_moved_gt_gives_zero_error(rng, gt):
    est = apply_sim3(gt, random_sim3(rng))
    r = evaluate(est, gt, align="se3")
    assert r.ate_rmse < EXACT_TOL and r.ate_max < EXACT_TOL
    assert r.rpe_trans_rmse < EXACT_TOL and r.rpe_rot_rmse_deg < EXACT_TOL
    assert r.n_matched == r.n_est == r.n_gt == N_POSES
    assert r.scale == 1.0 and r.align == "se3"
    assert (r.rpe_delta, r.rpe_unit, r.rpe_fallback) == (1.0, "m", False)
    np.testing.assert_allclose(r.est_aligned.T, r.gt_matched.T, atol=EXACT_TOL)


def test_unaligned_se3_error_is_large(rng, gt):
    est = apply_sim3(gt, random_sim3(rng))
    assert evaluate(est, gt, align="none").ate_rmse > 1.0
    # RPE is invariant to a world change even without alignment
    assert evaluate(est, gt, align="none").rpe_trans_rmse < EXACT_TOL


def test_origin_alignment(rng, gt):
    est = apply_sim3(gt, random_sim3(rng))
    r = evaluate(est, gt, align="origin")
    assert r.ate_rmse < EXACT_TOL


# ----------------------------------------------------------------------------- (b) Sim(3)

@pytest.mark.parametrize("scale", [0.5, 0.73, 1.6, 2.0])
def test_sim3_needs_scale_alignment(rng, gt, scale):
    est = apply_sim3(gt, random_sim3(rng, scale))
    r = evaluate(est, gt, align="sim3")
    assert r.ate_rmse < EXACT_TOL
    assert r.rpe_trans_rmse < EXACT_TOL and r.rpe_rot_rmse_deg < EXACT_TOL
    assert r.scale == pytest.approx(1.0 / scale, rel=1e-9)
    r_se3 = evaluate(est, gt, align="se3")
    assert r_se3.ate_rmse > 0.1
    assert r_se3.scale == 1.0


# ----------------------------------------------------------------------------- (c) known perturbations

def test_constant_offset_without_alignment(gt):
    est = with_offsets(gt, np.array([0.1, 0.0, 0.0]))
    r = evaluate(est, gt, align="none")
    for v in (r.ate_rmse, r.ate_mean, r.ate_median, r.ate_max):
        assert v == pytest.approx(0.1, abs=KNOWN_TOL)
    assert r.rpe_trans_rmse < KNOWN_TOL  # a constant shift cancels in relative poses
    # se3 alignment removes the shift entirely
    assert evaluate(est, gt, align="se3").ate_rmse < EXACT_TOL


def test_alternating_offset(gt):
    amplitude = 0.05
    signs = np.where(np.arange(len(gt)) % 2 == 0, 1.0, -1.0)  # N even: zero mean
    offsets = np.zeros((len(gt), 3))
    offsets[:, 2] = amplitude * signs
    est = with_offsets(gt, offsets)

    r_none = evaluate(est, gt, align="none", rpe_delta=1, rpe_unit="f")
    assert r_none.ate_rmse == pytest.approx(amplitude, abs=KNOWN_TOL)
    # consecutive poses differ by 2 * amplitude: E_i translation = R_j^T (d_j - d_i)
    assert r_none.rpe_trans_rmse == pytest.approx(2 * amplitude, abs=KNOWN_TOL)
    assert r_none.rpe_rot_rmse_deg < KNOWN_TOL

    # zero-mean noise barely moves the Umeyama fit
    r_se3 = evaluate(est, gt, align="se3")
    assert r_se3.ate_rmse == pytest.approx(amplitude, abs=1e-3)
    assert r_se3.ate_rmse <= r_none.ate_rmse + KNOWN_TOL  # the fit can only reduce the RMSE


# ----------------------------------------------------------------------------- (d) association

def test_association_subset_with_jitter(rng, gt):
    step, jitter = 3, 0.005  # gt at 10 Hz, jitter well inside max_diff = 0.02 s
    idx = np.arange(0, len(gt), step)
    t_est = gt.t[idx] + rng.uniform(-jitter, jitter, size=len(idx))
    S = random_sim3(rng)
    est_T = apply_sim3(gt, S).T[idx]
    # poses that must not match: half-way between gt stamps (0.05 s off) and outside the gt time range
    t_bad = np.concatenate([gt.t[[10, 50]] + 0.05, gt.t[-1] + [1.0, 2.0, 3.0]])
    T_bad = np.repeat(np.eye(4)[None], len(t_bad), axis=0)
    order = np.argsort(np.concatenate([t_est, t_bad]))
    est = Trajectory(np.concatenate([t_est, t_bad])[order], np.concatenate([est_T, T_bad])[order])

    r = evaluate(est, gt, align="se3", max_diff=0.02)
    assert r.n_matched == len(idx)
    assert (r.n_est, r.n_gt) == (len(idx) + len(t_bad), len(gt))
    assert r.ate_rmse < EXACT_TOL
    np.testing.assert_array_equal(r.gt_matched.t, gt.t[idx])
    np.testing.assert_allclose(r.est_aligned.t, t_est)


def test_association_sparse_ground_truth(rng, gt):
    """The denser trajectory may be the estimate as well."""
    idx = np.arange(0, len(gt), 4)
    sparse_gt = Trajectory(gt.t[idx], gt.T[idx])
    est = apply_sim3(gt, random_sim3(rng))
    r = evaluate(est, sparse_gt)
    assert r.n_matched == len(idx) and r.ate_rmse < EXACT_TOL
    np.testing.assert_array_equal(r.gt_matched.t, sparse_gt.t)


def test_max_diff_excludes_far_stamps(gt):
    est = Trajectory(gt.t + 0.03, gt.T.copy())
    with pytest.raises(DataError):
        evaluate(est, gt, max_diff=0.02)
    assert evaluate(est, gt, max_diff=0.04).n_matched == len(gt)


# ----------------------------------------------------------------------------- (e) too few matches

def test_disjoint_time_ranges_raise(gt):
    est = Trajectory(gt.t + 1000.0, gt.T.copy())
    with pytest.raises(DataError) as exc:
        evaluate(est, gt)
    msg = str(exc.value)
    assert "0 pose(s) matched" in msg
    assert "[1000.000000, 1029.900000]" in msg and "[0.000000, 29.900000]" in msg


def test_two_matches_raise(gt):
    est = Trajectory(gt.t[[5, 6]], gt.T[[5, 6]])
    with pytest.raises(DataError, match=r"only 2 pose\(s\) matched"):
        evaluate(est, gt)


def test_degenerate_alignment_raises(gt):
    static = Trajectory(gt.t.copy(), np.repeat(np.eye(4)[None], len(gt), axis=0))
    with pytest.raises(DataError, match="degenerate"):
        evaluate(static, gt, align="se3")


@pytest.mark.parametrize("kwargs", [
    {"align": "sim2"}, {"rpe_unit": "s"}, {"rpe_delta": 0.0}, {"rpe_delta": 1.5, "rpe_unit": "f"},
    {"max_diff": -1.0},
])
def test_bad_arguments(gt, kwargs):
    with pytest.raises(ValueError):
        evaluate(gt, gt, **kwargs)


# ----------------------------------------------------------------------------- RPE delta handling

def test_rpe_falls_back_to_one_frame_when_too_short(gt):
    short = Trajectory(gt.t[:5], gt.T[:5])
    assert short.length() < 100.0
    r = evaluate(short, short, rpe_delta=100.0, rpe_unit="m")
    assert r.rpe_fallback and (r.rpe_delta, r.rpe_unit) == (1.0, "f")
    assert r.rpe_trans_rmse < EXACT_TOL


def test_rpe_frames_delta(gt):
    r = evaluate(gt, gt, rpe_delta=10, rpe_unit="f")
    assert not r.rpe_fallback and (r.rpe_delta, r.rpe_unit) == (10.0, "f")


def test_to_dict_is_json_safe(gt):
    d = evaluate(gt, gt).to_dict()
    assert "est_aligned" not in d and "gt_matched" not in d
    assert json.loads(json.dumps(d)) == d
    assert set(d) >= {"ate_rmse", "ate_mean", "ate_median", "ate_max", "rpe_trans_rmse", "rpe_rot_rmse_deg",
                      "yaw_rmse_deg", "yaw_max_deg", "n_matched", "n_est", "n_gt", "align", "scale", "rpe_delta",
                      "rpe_unit"}
    assert isinstance(d["n_matched"], int) and isinstance(d["ate_rmse"], float)


def test_heading_error_reads_yaw_and_ignores_tilt(rng, gt):
    """Orientations perturbed about world z by +-d (positions unchanged, so the alignment is the identity)
    read d of heading error; perturbed about world x by as much they read none."""
    d_deg = 2.0
    signs = np.where(np.arange(len(gt)) % 2 == 0, 1.0, -1.0)
    for axis, want in (("z", d_deg), ("x", 0.0)):
        dR = Rotation.from_euler(axis, (signs * d_deg)[:, None], degrees=True).as_matrix()
        est = Trajectory(gt.t, make_T(dR @ gt.T[:, :3, :3], gt.T[:, :3, 3]))
        r = evaluate(est, gt)
        assert r.yaw_rmse_deg == pytest.approx(want, abs=1e-6) and r.yaw_max_deg == pytest.approx(want, abs=1e-6)
    # signed, either quaternion sign, and right through +-180 deg
    angles = np.array([-179.0, -30.0, 0.0, 45.0, 179.0])
    R_gt = Rotation.from_rotvec(rng.normal(size=(len(angles), 3))).as_matrix()
    R_est = Rotation.from_euler("z", angles[:, None], degrees=True).as_matrix() @ R_gt
    assert heading_errors_deg(R_est, R_gt) == pytest.approx(angles, abs=1e-9)


def test_heading_is_undefined_where_the_positions_do_not_fix_the_alignment(rng, gt):
    """A body at rest (positions within a few mm) with a millimetre-level estimate: the SE(3) alignment's heading
    is set by noise, so no yaw error is reported (NaN; None in the dict); alignment by the first pose keeps it."""
    n = 60
    t = np.arange(n) * 0.05
    R = np.repeat(Rotation.from_euler("z", 30.0, degrees=True).as_matrix()[None], n, axis=0)
    p_gt = np.array([1.0, 2.0, 0.5]) + rng.normal(scale=1e-3, size=(n, 3))
    standing = Trajectory(t, make_T(R, p_gt))
    est = Trajectory(t, make_T(R, p_gt + rng.normal(scale=2e-3, size=(n, 3))))
    r = evaluate(est, standing)
    assert np.isnan(r.yaw_rmse_deg) and np.isnan(r.yaw_max_deg) and r.ate_rmse < 0.01
    d = r.to_dict()
    assert d["yaw_rmse_deg"] is None and json.loads(json.dumps(d)) == d
    assert evaluate(est, standing, align="origin").yaw_rmse_deg == pytest.approx(0.0, abs=1e-9)
    # the same estimate error on a moving body: the positions fix the heading and it is reported
    p_est = gt.T[:, :3, 3] + rng.normal(scale=2e-3, size=(len(gt), 3))
    moving = evaluate(Trajectory(gt.t, make_T(gt.T[:, :3, :3], p_est)), gt)
    assert np.isfinite(moving.yaw_rmse_deg) and moving.yaw_rmse_deg < 0.5


# ----------------------------------------------------------------------------- (f) plotting

def test_plot_writes_png(rng, gt, tmp_path):
    est = with_offsets(apply_sim3(gt, random_sim3(rng)), rng.normal(scale=0.02, size=(len(gt), 3)))
    r = evaluate(est, gt)
    out = plot_trajectories(r, tmp_path / "plots" / "traj.png", title="test")
    assert out.is_file() and out.stat().st_size > 1000
    assert out.read_bytes()[:8] == PNG_MAGIC


def test_plot_needs_trajectories(tmp_path):
    r = EvalResult(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3, 3, 3, "se3", 1.0, 1.0, "m")
    with pytest.raises(ValueError):
        plot_trajectories(r, tmp_path / "x.png")


# ----------------------------------------------------------------------------- (g) TUM I/O and loading

def test_tum_round_trip(gt, tmp_path):
    path = tmp_path / "traj.txt"
    write_tum(path, gt)
    back = read_tum(path)
    assert len(back) == len(gt)
    np.testing.assert_allclose(back.t, gt.t, atol=TUM_TOL, rtol=0)
    np.testing.assert_allclose(back.positions, gt.positions, atol=TUM_TOL, rtol=0)
    _, q_back = pos_quat_from_T(back.T)
    _, q_gt = pos_quat_from_T(gt.T)
    np.testing.assert_allclose(q_back, q_gt, atol=TUM_TOL, rtol=0)
    np.testing.assert_allclose(back.T[:, :3, :3], gt.T[:, :3, :3], atol=TUM_ROT_TOL, rtol=0)
    assert evaluate(back, gt, align="none").ate_max < TUM_TOL


def test_load_trajectory_tum_file(gt, tmp_path):
    path = tmp_path / "traj.txt"
    write_tum(path, gt)
    loaded = load_trajectory(path)
    np.testing.assert_allclose(loaded.T, read_tum(path).T, atol=0)


def test_load_trajectory_missing_path(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        load_trajectory(tmp_path / "nothing_here")


def _stub_open_module(monkeypatch, open_sequence) -> None:
    module = types.ModuleType("dvi_common.data.open")
    module.open_sequence = open_sequence
    monkeypatch.setitem(sys.modules, "dvi_common.data.open", module)


def _ensure_open_sequence(monkeypatch) -> None:
    """Use dvi_common.data.open if it exists yet, else a stand-in that opens EuRoC folders."""
    try:
        import dvi_common.data.open  # noqa: F401
    except ModuleNotFoundError as exc:
        if exc.name != "dvi_common.data.open":
            raise
        from dvi_common.data.euroc import EurocSequence

        _stub_open_module(monkeypatch, EurocSequence)


def test_load_trajectory_folder_without_ground_truth(monkeypatch, tmp_path):
    _stub_open_module(monkeypatch, lambda path: types.SimpleNamespace(ground_truth=None))
    with pytest.raises(DataError, match="no ground-truth"):
        load_trajectory(tmp_path)


@pytest.mark.skipif(not EUROC_EXCERPT.is_dir(), reason=f"EuRoC excerpt not found at {EUROC_EXCERPT}")
def test_load_trajectory_euroc_folder(monkeypatch):
    _ensure_open_sequence(monkeypatch)
    gt = load_trajectory(EUROC_EXCERPT)
    assert len(gt) > 1000
    assert np.all(np.diff(gt.t) > 0)
    np.testing.assert_allclose(gt.T[:, :3, :3] @ np.swapaxes(gt.T[:, :3, :3], 1, 2),
                               np.broadcast_to(np.eye(3), (len(gt), 3, 3)), atol=1e-9)
    if EUROC_VICON_TUM.is_file():
        # the re-computed (vicon2gt) ground truth against the original vicon one: same motion, cm-level ATE
        r = evaluate(load_trajectory(EUROC_VICON_TUM), gt, align="se3")
        assert r.n_matched > 1000
        assert r.ate_rmse < 0.1  # measured 0.036 m
