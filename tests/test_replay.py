"""Replaying a recorded flight (real EuRoC MH_03 trajectory + IMU) with rendered images."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dvi_common.data.euroc import EurocSequence, read_T_BS
from dvi_common.errors import DataError
from dvi_common.geometry import inv_T
from dvi_common.synth.asl_writer import write_asl
from dvi_common.synth.generator import SynthConfig, SyntheticWorld
from dvi_common.synth.replay import FLOOR_CLEARANCE_M, MAX_GT_GAP_S, RecordedTrajectory, load_recording

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MH03 = DATA / "euroc_MH_03_imu_gt"
CAM_YAML = DATA / "euroc_V1_01_excerpt" / "mav0" / "cam0" / "sensor.yaml"  # the same rig's cam0
if not (MH03 / "mav0").is_dir() or not CAM_YAML.is_file():
    pytest.skip("needs ../shared/data (euroc_MH_03_imu_gt and euroc_V1_01_excerpt)", allow_module_level=True)

SMALL = dict(width=160, height=96)


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    out = tmp_path_factory.mktemp("replay")
    cfg = SynthConfig(seed=3, duration=4.0, replay=str(MH03), replay_camera=str(CAM_YAML), **SMALL)
    write_asl(cfg, out, workers=2, progress=False)
    return cfg, EurocSequence(out)


def test_recording_keeps_real_times_imu_and_pose():
    rec = load_recording(MH03, CAM_YAML, duration=4.0)
    src = EurocSequence(MH03)
    gt = src.ground_truth
    assert rec.frame_times[0] >= gt.t[0] and rec.frame_times[-1] <= rec.frame_times[0] + 4.0 + 1e-9
    assert np.all(np.isin(rec.frame_times, src.frame_times))  # the recorded camera times, none invented
    m = (src.imu.t >= rec.imu.t[0]) & (src.imu.t <= rec.imu.t[-1])
    np.testing.assert_array_equal(rec.imu.accel, src.imu.accel[m])  # the real IMU, unchanged
    assert rec.imu.t[0] <= rec.frame_times[0] and rec.imu.t[-1] >= rec.frame_times[-1]
    # the room frame is the recorded one shifted: poses at a ground-truth sample match it exactly
    k = int(np.searchsorted(gt.t, rec.frame_times[5]))
    T = rec.trajectory.pose(np.array([gt.t[k]]))[0]
    np.testing.assert_allclose(T[:3, :3], gt.T[k, :3, :3], atol=1e-9)
    np.testing.assert_allclose(T[:3, 3] + rec.offset, gt.T[k, :3, 3], atol=1e-9)
    # between samples: interpolated, within the samples' spacing of motion
    t_mid = 0.5 * (gt.t[k] + gt.t[k + 1])
    p_mid = rec.trajectory.position(np.array([t_mid]))[0] + rec.offset
    np.testing.assert_allclose(p_mid, 0.5 * (gt.T[k, :3, 3] + gt.T[k + 1, :3, 3]), atol=1e-9)
    assert rec.flight_z[0] == pytest.approx(FLOOR_CLEARANCE_M)
    np.testing.assert_allclose(rec.T_bc, read_T_BS(CAM_YAML))
    with pytest.raises(DataError, match="outside the ground truth"):
        rec.trajectory.pose(np.array([gt.t[0] - 10.0]))


def test_room_encloses_the_flight():
    world = SyntheticWorld(SynthConfig(seed=1, duration=None, replay=str(MH03), replay_camera=str(CAM_YAML), **SMALL))
    room_c, room_h = world.scene.center[0], world.scene.half[0]
    p = world.trajectory.p
    assert np.all(np.abs(p[:, :2] - room_c[:2]) < room_h[:2])  # inside the walls
    assert p[:, 2].min() > 0.0 and p[:, 2].max() < 2 * room_h[2]  # above the floor, below the ceiling
    # every rendered frame sees surfaces at a finite depth
    for t in world.frame_times()[::500]:
        _, depth = world.render_view(float(t))
        assert np.isfinite(depth).all() and (depth > 0).all()


def test_replayed_sequence_reads_back_and_its_images_follow_the_poses(replayed):
    cfg, seq = replayed
    rec = load_recording(MH03, CAM_YAML, duration=cfg.duration)
    np.testing.assert_allclose(seq.frame_times, rec.frame_times, atol=1e-6)
    np.testing.assert_array_equal(seq.imu.gyro, rec.imu.gyro)  # written back exactly
    np.testing.assert_array_equal(seq.imu.accel, rec.imu.accel)
    assert seq.imu_noise == EurocSequence(MH03).imu_noise
    np.testing.assert_allclose(seq.camera.T_bc, rec.T_bc, atol=1e-9)
    gt = seq.ground_truth
    np.testing.assert_allclose(gt.positions, rec.trajectory.p, atol=1e-6)
    np.testing.assert_allclose(gt.T[:, :3, :3], rec.trajectory.rotation(gt.t), atol=1e-6)
    # consecutive frames warp onto each other through the written ground truth and depth
    f0, f1 = seq.frame(10), seq.frame(11)
    written = RecordedTrajectory(gt)  # interpolated from the file, not from the recording
    T0 = written.pose(np.array([f0.t]))[0] @ seq.camera.T_bc
    T1 = written.pose(np.array([f1.t]))[0] @ seq.camera.T_bc
    K = seq.camera.K
    v, u = np.mgrid[8:cfg.height - 8:4, 8:cfg.width - 8:4]
    X = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)]) * f0.depth[v, u].ravel()
    Xj = (inv_T(T1) @ T0)[:3, :3] @ X + (inv_T(T1) @ T0)[:3, 3:4]
    uv = (K @ (Xj / Xj[2]))[:2]
    inside = (uv[0] > 1) & (uv[0] < cfg.width - 2) & (uv[1] > 1) & (uv[1] < cfg.height - 2)
    assert inside.mean() > 0.5
    a = f0.images["cam0"][v.ravel(), u.ravel()][inside].astype(float)
    b = f1.images["cam0"][np.rint(uv[1][inside]).astype(int), np.rint(uv[0][inside]).astype(int)].astype(float)
    assert np.median(np.abs(a - b)) < np.median(np.abs(a - np.roll(b, 7))) * 0.5


def _copy_recording(dst: Path, imu: bool = True, gt: bool = True) -> Path:
    mav0 = dst / "mav0"
    mav0.mkdir(parents=True)
    shutil.copy(MH03 / "mav0" / "cam0_timestamps.txt", mav0 / "cam0_timestamps.txt")
    if imu:
        shutil.copytree(MH03 / "mav0" / "imu0", mav0 / "imu0")
    if gt:
        shutil.copytree(MH03 / "mav0" / "state_groundtruth_estimate0", mav0 / "state_groundtruth_estimate0")
    return dst


def test_replay_refuses_what_it_cannot_replay(tmp_path):
    with pytest.raises(DataError, match="camera yaml"):
        load_recording(MH03)  # no cam0 in the recording, none given
    with pytest.raises(DataError, match="not found"):
        load_recording(MH03, tmp_path / "missing.yaml")
    with pytest.raises(DataError, match="no ground truth"):
        load_recording(_copy_recording(tmp_path / "no_gt", gt=False), CAM_YAML)
    with pytest.raises(DataError, match="no imu0"):
        load_recording(_copy_recording(tmp_path / "no_imu", imu=False), CAM_YAML)
    with pytest.raises(DataError, match="positive"):
        load_recording(MH03, CAM_YAML, duration=0.0)
    # camera times that do not overlap the ground truth
    late = _copy_recording(tmp_path / "late")
    ts = late / "mav0" / "cam0_timestamps.txt"
    ts.write_text("".join(f"{int(line) + 10**12}\n" for line in ts.read_text().split() if line.isdigit()))
    with pytest.raises(DataError, match="share fewer than two frames"):
        load_recording(late, CAM_YAML)
    # a hole in the ground truth inside the frames is not interpolated over
    holed = _copy_recording(tmp_path / "holed")
    tum = holed / "mav0" / "state_groundtruth_estimate0" / "groundtruth_tum.txt"
    lines = tum.read_text().splitlines()
    hole = int(round(2 * MAX_GT_GAP_S / 0.005))  # twice the longest gap, at 200 Hz
    tum.write_text("\n".join(lines[:400] + lines[400 + hole:]) + "\n")
    with pytest.raises(DataError, match="gap"):
        load_recording(holed, CAM_YAML)
    load_recording(holed, CAM_YAML, duration=1.0)  # a duration that ends before the hole replays
    with pytest.raises(ValueError, match="real"):
        SyntheticWorld(SynthConfig(replay=str(MH03), replay_camera=str(CAM_YAML), duration=1.0, **SMALL)).imu(
            noisy=False)
    with pytest.raises(ValueError, match="duration"):
        SyntheticWorld(SynthConfig(duration=None, **SMALL))
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "synth", str(tmp_path / "x"), "--replay", str(MH03),
                        "--replay-camera", str(CAM_YAML), "--duration", "0"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "positive" in r.stderr


def test_camera_extrinsic_is_expressed_in_the_imu_frame(tmp_path):
    """A recording whose imu0 is not the body frame: the camera is re-expressed in the IMU frame, the frame
    of the recorded ground truth and IMU."""
    rec_dir = _copy_recording(tmp_path / "rig")
    yaml_path = rec_dir / "mav0" / "imu0" / "sensor.yaml"
    T_B_imu = np.eye(4)
    T_B_imu[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T_B_imu[:3, 3] = [0.05, -0.02, 0.01]
    text = yaml_path.read_text()
    body = "\n".join(line for line in text.splitlines() if not line.startswith(("T_BS", "  cols", "  rows", "  data",
                                                                                "         ")))
    yaml_path.write_text(body + "\nT_BS:\n  cols: 4\n  rows: 4\n  data: ["
                         + ", ".join(repr(float(v)) for v in T_B_imu.ravel()) + "]\n")
    np.testing.assert_allclose(read_T_BS(yaml_path), T_B_imu)
    rec = load_recording(rec_dir, CAM_YAML, duration=1.0)
    np.testing.assert_allclose(rec.T_bc, inv_T(T_B_imu) @ read_T_BS(CAM_YAML), atol=1e-12)


def test_classic_vio_on_a_replayed_take_off(tmp_path):
    """The first 12 s of MH_03 (standing, then take-off) at the classic system's resolution, real IMU."""
    seq = tmp_path / "mh03"
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "synth", str(seq), "--replay", str(MH03),
                        "--replay-camera", str(CAM_YAML), "--duration", "12", "--workers", "2", "--quiet"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", "run", str(seq), "--system", "classic", "--sensors",
                        "mono-imu", "--solver", "lm", "--sequential", "--out", str(tmp_path / "run"), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"classic mono-imu, replayed MH_03 take-off: ATE {m['ate_rmse'] * 100:.2f} cm over "
          f"{m['gt_length_m']:.2f} m, {m['n_matched']} of {m['frames']} frames")
    assert m["gt_length_m"] > 2.0  # it really flew
    assert m["ate_rmse"] < 0.05 and abs(m["sim3_scale"] - 1.0) < 0.05
