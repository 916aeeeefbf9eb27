"""TartanAir reader: layout, timestamps, calibration, NED -> optical pose conversion, depth, bad input."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dvi_common.data import open_sequence
from dvi_common.data.open import detect_format
from dvi_common.data.tartanair import (
    TARTANAIR_BASELINE_M,
    TARTANAIR_HEIGHT,
    TARTANAIR_WIDTH,
    TartanAirOptions,
    TartanAirSequence,
    ned_to_optical,
)
from dvi_common.errors import DataError

N_FRAMES = 4
FORWARD_STEP_M = 0.5  # per-frame motion along NED x in the default fixture


def _image(i: int, colour: bool = False) -> np.ndarray:
    """Smooth 640x480 pattern (compresses well, so the fixture stays small and fast)."""
    x = np.linspace(0, 255, TARTANAIR_WIDTH, dtype=np.float32)
    img = np.tile(x, (TARTANAIR_HEIGHT, 1)).astype(np.uint8) // (i + 1)
    return np.dstack([img, img // 2, 255 - img]) if colour else img


def _pose_lines(positions: np.ndarray, quats_xyzw: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.9f}" for v in np.concatenate([p, q])) + "\n"
                   for p, q in zip(positions, quats_xyzw))


def make_tartanair(root: Path, n: int = N_FRAMES, stereo: bool = True, depth: bool = True,
                   positions: np.ndarray | None = None, quats: np.ndarray | None = None) -> Path:
    """Build a TartanAir folder: colour PNGs, optional right images and .npy depth, NED poses."""
    (root / "image_left").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(root / "image_left" / f"{i:06d}_left.png"), _image(i, colour=True))
    if stereo:
        (root / "image_right").mkdir()
        for i in range(n):
            cv2.imwrite(str(root / "image_right" / f"{i:06d}_right.png"), _image(i + 1, colour=True))
    if depth:
        (root / "depth_left").mkdir()
        for i in range(n):
            d = np.full((TARTANAIR_HEIGHT, TARTANAIR_WIDTH), 2.0 + i, dtype=np.float32)
            d[:, TARTANAIR_WIDTH // 2:] = 10.0 + i
            np.save(root / "depth_left" / f"{i:06d}_left_depth.npy", d)
    if positions is None:
        positions = np.stack([np.arange(n) * FORWARD_STEP_M, np.zeros(n), np.zeros(n)], axis=1)
    if quats is None:
        quats = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    (root / "pose_left.txt").write_text(_pose_lines(positions, quats))
    return root


@pytest.fixture
def tartan(tmp_path: Path) -> Path:
    return make_tartanair(tmp_path / "abandonedfactory_P000")


# ------------------------------------------------------------------ layout, timestamps, calibration
def test_counts_stamps_and_intrinsics(tartan: Path) -> None:
    seq = TartanAirSequence(tartan)
    assert seq.format == "tartanair" and seq.name == "abandonedfactory_P000"
    assert len(seq) == N_FRAMES
    assert seq.raw_camera_counts == {"image_left": N_FRAMES, "image_right": N_FRAMES}
    assert np.all(np.diff(seq.frame_times) > 0)
    np.testing.assert_allclose(seq.frame_times, np.arange(N_FRAMES) / 10.0)
    assert seq.imu is None and seq.has_depth and seq.is_stereo
    np.testing.assert_allclose(seq.camera.intrinsics, [320.0, 320.0, 320.0, 240.0])
    assert (seq.camera.width, seq.camera.height) == (640, 480)
    np.testing.assert_allclose(seq.cameras[0].T_bc, np.eye(4))
    right = seq.cameras[1]
    np.testing.assert_allclose(right.T_bc[:3, :3], np.eye(3))
    np.testing.assert_allclose(right.T_bc[:3, 3], [TARTANAIR_BASELINE_M, 0.0, 0.0])


def test_rate_option_and_mono(tartan: Path) -> None:
    seq = TartanAirSequence(tartan, TartanAirOptions(stereo=False, rate_hz=25.0))
    assert not seq.is_stereo and list(seq.frame(0).images) == ["image_left"]
    np.testing.assert_allclose(seq.frame_times, np.arange(N_FRAMES) / 25.0)
    np.testing.assert_allclose(seq.ground_truth.t, seq.frame_times)


def test_frames_are_grey_uint8_with_depth(tartan: Path) -> None:
    seq = TartanAirSequence(tartan)
    f = seq.frame(2)
    assert f.index == 2 and f.t == pytest.approx(0.2)
    for img in f.images.values():
        assert img.dtype == np.uint8 and img.shape == (480, 640)
    assert f.depth.dtype == np.float32 and f.depth.shape == (480, 640)
    assert f.depth[0, 0] == pytest.approx(4.0) and f.depth[0, -1] == pytest.approx(12.0)
    with pytest.raises(IndexError):
        seq.frame(N_FRAMES)


def test_non_finite_depth_becomes_zero(tartan: Path) -> None:
    p = tartan / "depth_left" / "000001_left_depth.npy"
    d = np.load(p)
    d[0, 0], d[0, 1] = np.nan, np.inf
    np.save(p, d)
    depth = TartanAirSequence(tartan).frame(1).depth
    assert depth[0, 0] == 0.0 and depth[0, 1] == 0.0 and np.all(np.isfinite(depth))


def test_resize_scales_intrinsics_and_depth(tartan: Path) -> None:
    seq = TartanAirSequence(tartan, TartanAirOptions(resolution=(320, 240)))
    cam = seq.camera
    assert (cam.width, cam.height) == (320, 240)
    np.testing.assert_allclose(cam.intrinsics, [160.0, 160.0, 159.75, 119.75])
    np.testing.assert_allclose(seq.cameras[1].T_bc[:3, 3], [TARTANAIR_BASELINE_M, 0, 0])
    f = seq.frame(0)
    assert all(img.shape == (240, 320) for img in f.images.values())
    assert f.depth.shape == (240, 320)
    assert set(np.unique(f.depth)) == {2.0, 10.0}  # nearest: no blended depths at the step


# ------------------------------------------------------------------ pose conversion
def test_forward_in_ned_is_optical_z(tartan: Path) -> None:
    gt = TartanAirSequence(tartan).ground_truth
    assert len(gt) == N_FRAMES
    p = gt.positions
    np.testing.assert_allclose(p[:, 2], np.arange(N_FRAMES) * FORWARD_STEP_M, atol=1e-9)
    np.testing.assert_allclose(p[:, :2], 0.0, atol=1e-9)
    for R in gt.T[:, :3, :3]:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_yawed_camera_looks_along_its_ned_heading(tmp_path: Path) -> None:
    # yaw +90 deg about NED z (down) turns the camera from north to east; east is our world x
    q = Rotation.from_euler("z", 90, degrees=True).as_quat()
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # one metre east
    root = make_tartanair(tmp_path / "yaw", n=2, stereo=False, depth=False, positions=pos, quats=np.tile(q, (2, 1)))
    T = TartanAirSequence(root).ground_truth.T
    R = T[0, :3, :3]
    np.testing.assert_allclose(R[:, 2], [1.0, 0.0, 0.0], atol=1e-9)  # optical z (forward) -> world x (east)
    np.testing.assert_allclose(R[:, 1], [0.0, 1.0, 0.0], atol=1e-9)  # optical y (down) -> world y (down)
    np.testing.assert_allclose(T[1, :3, 3], [1.0, 0.0, 0.0], atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_ned_to_optical_preserves_relative_motion() -> None:
    rng = np.random.default_rng(0)
    R = Rotation.random(2, random_state=1).as_matrix()
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = R, rng.normal(size=(2, 3))
    C = ned_to_optical(T)
    # distances and the rotation angle between the two poses do not depend on the axis convention
    assert np.linalg.norm(C[1, :3, 3] - C[0, :3, 3]) == pytest.approx(np.linalg.norm(T[1, :3, 3] - T[0, :3, 3]))
    ang = lambda A, B: Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).magnitude()  # noqa: E731
    assert ang(C[0], C[1]) == pytest.approx(ang(T[0], T[1]))


# ------------------------------------------------------------------ bad input
def test_missing_pose_file(tartan: Path) -> None:
    (tartan / "pose_left.txt").unlink()
    with pytest.raises(DataError) as e:
        TartanAirSequence(tartan)
    assert e.value.path.name == "pose_left.txt"


def test_pose_count_mismatch(tartan: Path) -> None:
    lines = (tartan / "pose_left.txt").read_text().splitlines(keepends=True)
    (tartan / "pose_left.txt").write_text("".join(lines[:-1]))
    with pytest.raises(DataError, match="3 poses for 4 images") as e:
        TartanAirSequence(tartan)
    assert e.value.path.name == "pose_left.txt"


def test_nan_in_pose_names_line(tartan: Path) -> None:
    lines = (tartan / "pose_left.txt").read_text().splitlines(keepends=True)
    lines[2] = "0 0 nan 0 0 0 1\n"
    (tartan / "pose_left.txt").write_text("".join(lines))
    with pytest.raises(DataError) as e:
        TartanAirSequence(tartan)
    assert e.value.path.name == "pose_left.txt" and e.value.line == 3


def test_bad_quaternion_names_line(tartan: Path) -> None:
    lines = (tartan / "pose_left.txt").read_text().splitlines(keepends=True)
    lines[1] = "0 0 0 0 0 0 0\n"
    (tartan / "pose_left.txt").write_text("".join(lines))
    with pytest.raises(DataError, match="quaternion") as e:
        TartanAirSequence(tartan)
    assert e.value.line == 2


def test_corrupt_image_names_file(tartan: Path) -> None:
    bad = tartan / "image_right" / "000002_right.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    seq = TartanAirSequence(tartan)
    seq.frame(1)
    with pytest.raises(DataError) as e:
        seq.frame(2)
    assert e.value.path == bad


def test_corrupt_first_image_fails_at_open(tartan: Path) -> None:
    bad = tartan / "image_left" / "000000_left.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(DataError) as e:
        TartanAirSequence(tartan)
    assert e.value.path == bad


def test_wrong_image_size(tartan: Path) -> None:
    cv2.imwrite(str(tartan / "image_left" / "000000_left.png"), np.zeros((240, 320), np.uint8))
    with pytest.raises(DataError, match="640x480"):
        TartanAirSequence(tartan)


def test_corrupt_depth_names_file(tartan: Path) -> None:
    bad = tartan / "depth_left" / "000003_left_depth.npy"
    bad.write_bytes(b"garbage")
    with pytest.raises(DataError) as e:
        TartanAirSequence(tartan).frame(3)
    assert e.value.path == bad


def test_gap_in_image_numbers(tartan: Path) -> None:
    (tartan / "image_left" / "000001_left.png").unlink()
    with pytest.raises(DataError, match="without gaps"):
        TartanAirSequence(tartan)


def test_missing_right_image_drops_frame(tartan: Path, caplog: pytest.LogCaptureFixture) -> None:
    (tartan / "image_right" / "000001_right.png").unlink()
    with caplog.at_level(logging.WARNING):
        seq = TartanAirSequence(tartan)
    assert "no right partner" in caplog.text
    assert len(seq) == N_FRAMES - 1
    np.testing.assert_allclose(seq.frame_times, [0.0, 0.2, 0.3])
    assert seq.frame(1).depth[0, 0] == pytest.approx(4.0)  # frame 2's depth follows frame 2
    assert len(seq.ground_truth) == N_FRAMES


def test_not_a_tartanair_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="image_left"):
        TartanAirSequence(tmp_path)


# ------------------------------------------------------------------ format detection
def test_open_sequence_detects_tartanair(tartan: Path) -> None:
    assert detect_format(tartan) == "tartanair"
    seq = open_sequence(tartan, stereo=False, resolution=(320, 240), rate_hz=5.0)
    assert isinstance(seq, TartanAirSequence) and not seq.is_stereo
    assert seq.camera.width == 320
    np.testing.assert_allclose(seq.frame_times[1], 0.2)
    with pytest.raises(TypeError, match="max_dt"):
        open_sequence(tartan, max_dt=0.1)
