"""TUM RGB-D / ETH3D reader (association, depth scale, calibration, bad input) and format detection."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from dvi_common.data import open_sequence
from dvi_common.data.euroc import EurocSequence
from dvi_common.data.open import detect_format
from dvi_common.data.tum_rgbd import (
    TUM_DEPTH_SCALE,
    TUM_INTRINSICS,
    TumRgbdOptions,
    TumRgbdSequence,
    associate_nearest,
)
from dvi_common.errors import DataError

W, H = 64, 48
T0 = 1305031102.0  # a TUM-like absolute stamp, to exercise float-second precision
RGB_DT = 1.0 / 30.0
N_RGB = 5
DEPTH_OFFSET = 0.005  # depth lags rgb by this much, well inside the default max_dt
REPO_ROOT = Path(__file__).resolve().parents[1]


def _rgb_stamp(i: int) -> float:
    return T0 + i * RGB_DT


def make_tum(root: Path, depth_skip: tuple[int, ...] = (), with_gt: bool = True) -> Path:
    """Build a TUM folder: ``N_RGB`` colour PNGs, 16-bit depth (none for frames in ``depth_skip``), ground truth.

    Depth of frame i is ``(i + 1)`` metres everywhere except a zero (unknown) top-left pixel.
    """
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines = ["# color images\n", "# file: 'synthetic'\n", "# timestamp filename\n"]
    depth_lines = ["# depth maps\n", "# timestamp filename\n"]
    for i in range(N_RGB):
        t = _rgb_stamp(i)
        img = np.zeros((H, W, 3), np.uint8)
        img[..., 1] = 40 * i
        cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), img)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png\n")
        if i in depth_skip:
            continue
        td = t + DEPTH_OFFSET
        d = np.full((H, W), int((i + 1) * TUM_DEPTH_SCALE), np.uint16)
        d[0, 0] = 0
        cv2.imwrite(str(root / "depth" / f"{td:.6f}.png"), d)
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png\n")
    (root / "rgb.txt").write_text("".join(rgb_lines))
    (root / "depth.txt").write_text("".join(depth_lines))
    if with_gt:
        gt = ["# timestamp tx ty tz qx qy qz qw\n"]
        gt += [f"{_rgb_stamp(i):.4f} {0.1 * i} 0 0 0 0 0 1\n" for i in range(N_RGB)]
        (root / "groundtruth.txt").write_text("".join(gt))
    return root


@pytest.fixture
def tum(tmp_path: Path) -> Path:
    return make_tum(tmp_path / "rgbd_dataset_freiburg1_xyz")


# ------------------------------------------------------------------ layout, timestamps, calibration
def test_counts_stamps_intrinsics(tum: Path) -> None:
    seq = TumRgbdSequence(tum)
    assert seq.format == "tum" and seq.name == "rgbd_dataset_freiburg1_xyz"
    assert len(seq) == N_RGB and seq.raw_camera_counts == {"rgb": N_RGB}
    assert np.all(np.diff(seq.frame_times) > 0)
    np.testing.assert_allclose(seq.frame_times, [_rgb_stamp(i) for i in range(N_RGB)], atol=1e-6)
    assert seq.imu is None and seq.has_depth and not seq.is_stereo
    assert (seq.camera.width, seq.camera.height) == (W, H)  # read from the first image
    np.testing.assert_allclose(seq.camera.intrinsics, TUM_INTRINSICS["freiburg1"])
    np.testing.assert_allclose(seq.camera.T_bc, np.eye(4))
    assert len(seq.ground_truth) == N_RGB
    np.testing.assert_allclose(seq.ground_truth.positions[:, 0], 0.1 * np.arange(N_RGB))


@pytest.mark.parametrize("token", ["freiburg2", "freiburg3"])
def test_default_intrinsics_by_folder_name(tmp_path: Path, token: str) -> None:
    seq = TumRgbdSequence(make_tum(tmp_path / f"rgbd_dataset_{token}_desk"))
    np.testing.assert_allclose(seq.camera.intrinsics, TUM_INTRINSICS[token])


def test_calibration_txt_wins(tmp_path: Path) -> None:
    root = make_tum(tmp_path / "eth3d_freiburg1_lookalike")
    (root / "calibration.txt").write_text("726.28 726.28 354.65 186.46\n")
    np.testing.assert_allclose(TumRgbdSequence(root).camera.intrinsics, [726.28, 726.28, 354.65, 186.46])


def test_unknown_camera_asks_for_calibration(tmp_path: Path) -> None:
    root = make_tum(tmp_path / "my_kinect_run")
    with pytest.raises(DataError, match="calibration.txt"):
        TumRgbdSequence(root)


def test_bad_calibration_txt(tmp_path: Path) -> None:
    root = make_tum(tmp_path / "eth3d_seq")
    (root / "calibration.txt").write_text("# fx fy cx cy\n726.28 726.28\n")
    with pytest.raises(DataError) as e:
        TumRgbdSequence(root)
    assert e.value.path.name == "calibration.txt" and e.value.line == 2


# ------------------------------------------------------------------ frames, depth, association
def test_frames_grey_and_depth_scaled(tum: Path) -> None:
    seq = TumRgbdSequence(tum)
    f = seq.frame(2)
    img = f.images["rgb"]
    assert img.dtype == np.uint8 and img.shape == (H, W)
    assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
    assert f.depth[1, 1] == pytest.approx(3.0)  # 15000 / 5000
    assert f.depth[0, 0] == 0.0  # unknown stays 0


def test_unmatched_rgb_kept_without_depth(tum: Path, tmp_path: Path) -> None:
    root = make_tum(tmp_path / "rgbd_dataset_freiburg3_office", depth_skip=(1, 3))
    seq = TumRgbdSequence(root)
    assert len(seq) == N_RGB
    depths = [seq.frame(i).depth for i in range(N_RGB)]
    # 1 and 3 have no own depth; their neighbours' are a full frame (33 ms) away, beyond max_dt
    assert depths[1] is None and depths[3] is None
    assert depths[2][1, 1] == pytest.approx(3.0)


def test_require_depth_drops_unmatched(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = make_tum(tmp_path / "rgbd_dataset_freiburg3_office", depth_skip=(1,))
    with caplog.at_level(logging.WARNING):
        seq = TumRgbdSequence(root, TumRgbdOptions(require_depth=True))
    assert "no depth within" in caplog.text
    assert len(seq) == N_RGB - 1
    np.testing.assert_allclose(seq.frame_times[1], _rgb_stamp(2), atol=1e-6)
    assert all(seq.frame(i).depth is not None for i in range(len(seq)))


def test_wider_max_dt_reuses_nearest_depth(tmp_path: Path) -> None:
    root = make_tum(tmp_path / "rgbd_dataset_freiburg3_office", depth_skip=(1,))
    seq = TumRgbdSequence(root, TumRgbdOptions(max_dt=0.05))
    # rgb 1 is 28 ms after depth 0 and 38 ms before depth 2: depth 0 is the nearest, and serves rgb 0 too
    assert seq.frame(1).depth[1, 1] == pytest.approx(1.0)
    assert seq.frame(0).depth[1, 1] == pytest.approx(1.0)


def test_associate_nearest() -> None:
    ref = np.array([0.0, 1.0, 2.0])
    np.testing.assert_array_equal(associate_nearest(np.array([-0.01, 0.4, 0.6, 1.99, 2.5]), ref, 0.45),
                                  [0, 0, 1, 2, -1])
    np.testing.assert_array_equal(associate_nearest(np.array([1.0]), np.zeros(0), 1.0), [-1])


def test_no_depth_txt(tum: Path) -> None:
    (tum / "depth.txt").unlink()
    seq = TumRgbdSequence(tum)
    assert not seq.has_depth and seq.frame(0).depth is None
    with pytest.raises(DataError) as e:
        TumRgbdSequence(tum, TumRgbdOptions(require_depth=True))
    assert e.value.path.name == "depth.txt"


def test_resize_scales_intrinsics_and_depth(tum: Path) -> None:
    seq = TumRgbdSequence(tum, TumRgbdOptions(resolution=(32, 24)))
    fx, fy, cx, cy = TUM_INTRINSICS["freiburg1"]
    np.testing.assert_allclose(seq.camera.intrinsics, [fx / 2, fy / 2, (cx + 0.5) / 2 - 0.5, (cy + 0.5) / 2 - 0.5])
    f = seq.frame(0)
    assert f.images["rgb"].shape == (24, 32) and f.depth.shape == (24, 32)
    assert set(np.unique(f.depth)) <= {0.0, 1.0}  # nearest: no blend of 0 and 1 m


# ------------------------------------------------------------------ bad input
def test_missing_rgb_txt(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="rgb.txt"):
        TumRgbdSequence(tmp_path)


def test_missing_listed_image_is_skipped(tum: Path, caplog: pytest.LogCaptureFixture) -> None:
    (tum / "rgb" / f"{_rgb_stamp(4):.6f}.png").unlink()
    with caplog.at_level(logging.WARNING):
        seq = TumRgbdSequence(tum)
    assert len(seq) == N_RGB - 1 and "do not exist" in caplog.text


def test_corrupt_png_names_file(tum: Path) -> None:
    bad = tum / "rgb" / f"{_rgb_stamp(3):.6f}.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n broken")
    seq = TumRgbdSequence(tum)
    with pytest.raises(DataError) as e:
        seq.frame(3)
    assert e.value.path == bad


def test_corrupt_depth_names_file(tum: Path) -> None:
    bad = tum / "depth" / f"{_rgb_stamp(0) + DEPTH_OFFSET:.6f}.png"
    cv2.imwrite(str(bad), np.zeros((H, W), np.uint8))  # decodable, but 8-bit
    with pytest.raises(DataError, match="16-bit") as e:
        TumRgbdSequence(tum).frame(0)
    assert e.value.path == bad


def test_unordered_stamps_name_line(tum: Path) -> None:
    lines = (tum / "rgb.txt").read_text().splitlines(keepends=True)
    lines[4], lines[5] = lines[5], lines[4]  # 3 comment lines, so rows 2 and 3 are on lines 5 and 6
    (tum / "rgb.txt").write_text("".join(lines))
    with pytest.raises(DataError) as e:
        TumRgbdSequence(tum)
    assert e.value.path.name == "rgb.txt" and e.value.line == 6


def test_duplicate_stamp_dropped(tum: Path, caplog: pytest.LogCaptureFixture) -> None:
    lines = (tum / "rgb.txt").read_text().splitlines(keepends=True)
    lines.insert(5, lines[4])
    (tum / "rgb.txt").write_text("".join(lines))
    with caplog.at_level(logging.WARNING):
        seq = TumRgbdSequence(tum)
    assert len(seq) == N_RGB and "duplicate" in caplog.text


def test_unordered_ground_truth_names_line(tum: Path) -> None:
    gt = tum / "groundtruth.txt"
    lines = gt.read_text().splitlines(keepends=True)
    lines[2], lines[3] = lines[3], lines[2]
    gt.write_text("".join(lines))
    with pytest.raises(DataError) as e:
        TumRgbdSequence(tum)
    assert e.value.path == gt and e.value.line == 4


# ------------------------------------------------------------------ format detection (all formats)
def make_tiny_euroc(root: Path, n: int = 3) -> Path:
    """Minimal EuRoC ASL folder: ``mav0/cam0`` with ``n`` undistorted grey images, no IMU, no ground truth."""
    cam = root / "mav0" / "cam0"
    (cam / "data").mkdir(parents=True)
    (cam / "sensor.yaml").write_text(
        "%YAML:1.0\nsensor_type: camera\nrate_hz: 20\nresolution: [64, 48]\ncamera_model: pinhole\n"
        "intrinsics: [50.0, 50.0, 32.0, 24.0]\ndistortion_model: radial-tangential\n"
        "distortion_coefficients: [0.0, 0.0, 0.0, 0.0]\n")
    rows = ["#timestamp [ns],filename\n"]
    for i in range(n):
        ns = 1403636579763555584 + i * 50_000_000
        cv2.imwrite(str(cam / "data" / f"{ns}.png"), np.full((48, 64), 10 * i, np.uint8))
        rows.append(f"{ns},{ns}.png\n")
    (cam / "data.csv").write_text("".join(rows))
    return root


def test_detect_and_open_tum(tum: Path) -> None:
    assert detect_format(tum) == "tum"
    seq = open_sequence(tum, resolution=(32, 24), require_depth=True)
    assert isinstance(seq, TumRgbdSequence) and seq.camera.width == 32
    with pytest.raises(TypeError, match="rate_hz"):
        open_sequence(tum, rate_hz=10.0)


def test_detect_and_open_euroc_fixture(tmp_path: Path) -> None:
    root = make_tiny_euroc(tmp_path / "tiny")
    assert detect_format(root) == "euroc" and detect_format(root / "mav0") == "euroc"
    seq = open_sequence(root / "mav0", resolution=(32, 24))
    assert isinstance(seq, EurocSequence) and len(seq) == 3
    assert seq.camera.width == 32 and seq.options.stereo


def test_detect_real_euroc_excerpt() -> None:
    candidates = [REPO_ROOT.parent / "shared" / "data" / "euroc_V1_01_excerpt",
                  REPO_ROOT / "shared" / "data" / "euroc_V1_01_excerpt"]
    root = next((c for c in candidates if (c / "mav0").is_dir()), None)
    if root is None:
        pytest.skip("EuRoC excerpt not found at ../shared/data/euroc_V1_01_excerpt (shared test data absent)")
    assert detect_format(root) == "euroc"
    seq = open_sequence(root, stereo=False)
    assert isinstance(seq, EurocSequence) and not seq.is_stereo and len(seq) > 0


def test_unknown_layout_lists_formats(tmp_path: Path) -> None:
    (tmp_path / "image_left").mkdir()  # TartanAir needs pose_left.txt too
    with pytest.raises(DataError) as e:
        detect_format(tmp_path)
    msg = str(e.value)
    assert "EuRoC" in msg and "TartanAir" in msg and "TUM" in msg
    with pytest.raises(DataError, match="not a folder"):
        open_sequence(tmp_path / "missing")
