"""EuRoC ASL reader on the real EuRoC excerpts in ``shared/data`` and on small fixtures built from them.

* V1_01_easy excerpt: counts, timestamps, calibration, ground truth, rectification, resizing.
* Undistortion / rectification geometry, checked with synthetic dots drawn at the *distorted* projections of
  known 3D points into images that go through the reader's own remap (no reliance on image content).
* MH_03 IMU + ground truth only (no images).
* Bad input: small folders in tmp_path made from the real ``sensor.yaml`` files, real IMU rows and real PNGs.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from dvi_common.data.euroc import EurocOptions, EurocSequence, load_euroc_yaml
from dvi_common.data.types import EUROC_IMU_NOISE, ImuNoise
from dvi_common.errors import DataError
from dvi_common.geometry import inv_T

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
V101 = DATA / "euroc_V1_01_excerpt"
MH03 = DATA / "euroc_MH_03_imu_gt"

if not (V101 / "mav0").is_dir() or not (MH03 / "mav0").is_dir():
    pytest.skip(f"real EuRoC excerpts not found under {DATA} (need euroc_V1_01_excerpt/ and "
                f"euroc_MH_03_imu_gt/, see shared/data/README.md)", allow_module_level=True)

LOGGER = "dvi_common.data.euroc"
W, H = 752, 480
N_FRAMES = 95
N_IMU = 29120
BASELINE = 0.110  # m, cam0 -> cam1 of the VI-sensor


# ------------------------------------------------------------------ helpers
def _data_rows(path: Path) -> list[str]:
    return [l for l in path.read_text().splitlines() if l.strip() and not l.lstrip().startswith("#")]


def _warnings(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def _project_raw(cam, X_c: np.ndarray) -> np.ndarray:
    """(N,2) pixels of camera-frame points ``X_c`` (N,3) through ``cam``'s K and radial-tangential distortion."""
    p, _ = cv2.projectPoints(np.asarray(X_c, np.float64).reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                             cam.K, cam.distortion)
    return p[:, 0]


def _to_cam(cam, X_b: np.ndarray) -> np.ndarray:
    """Body-frame points (N,3) -> camera-frame points of ``cam`` (N,3)."""
    Xh = np.c_[X_b, np.ones(len(X_b))]
    return (inv_T(cam.T_bc) @ Xh.T).T[:, :3]


def _undistort(d: np.ndarray, raw, K_new: np.ndarray) -> np.ndarray:
    """cv2.undistortPoints of pixels d (N,2) into the pinhole K_new, iterated to convergence (the default
    5 iterations leave ~0.06 px error in the corners of EuRoC's strongly distorted images)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    return cv2.undistortPoints(d.reshape(-1, 1, 2), raw.K, raw.distortion, R=np.eye(3), P=K_new, criteria=crit)[:, 0]


def _project_pinhole(cam, X_c: np.ndarray) -> np.ndarray:
    p = (cam.K @ X_c.T).T
    return p[:, :2] / p[:, 2:]


def _line_residual(pts: np.ndarray) -> float:
    """Largest distance (px) of points (N,2) from their total-least-squares line."""
    c = pts - pts.mean(0)
    normal = np.linalg.svd(c)[2][-1]
    return float(np.abs(c @ normal).max())


def _render_dots(pts: np.ndarray, sigma: float = 1.2) -> np.ndarray:
    """Black 752x480 uint8 image with a Gaussian dot (peak 255) centred exactly at each sub-pixel point."""
    img = np.zeros((H, W), np.float64)
    yy, xx = np.mgrid[0:H, 0:W]
    for u, v in pts:
        x0, x1 = int(u) - 6, int(u) + 7
        y0, y1 = int(v) - 6, int(v) + 7
        img[y0:y1, x0:x1] += 255.0 * np.exp(-((xx[y0:y1, x0:x1] - u) ** 2 + (yy[y0:y1, x0:x1] - v) ** 2)
                                            / (2 * sigma**2))
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _dot_centroids(img: np.ndarray, thresh: int = 8) -> np.ndarray:
    """Intensity-weighted centroids (K,2) of the bright connected components of ``img``."""
    n, labels = cv2.connectedComponents((img > thresh).astype(np.uint8), connectivity=8)
    out = []
    for k in range(1, n):
        ys, xs = np.nonzero(labels == k)
        w = img[ys, xs].astype(np.float64)
        out.append([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])
    return np.array(out)


def _match(found: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """For each expected point the nearest found centroid (one-to-one is asserted)."""
    d = np.linalg.norm(found[None, :, :] - expected[:, None, :], axis=2)
    idx = d.argmin(1)
    assert len(set(idx.tolist())) == len(expected), "dots merged or missing"
    return found[idx]


def _sample_map(m: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample of a float32 map at sub-pixel positions uv (N,2)."""
    x = uv[:, 0].astype(np.float32).reshape(1, -1)
    y = uv[:, 1].astype(np.float32).reshape(1, -1)
    return cv2.remap(m, x, y, cv2.INTER_LINEAR)[0].astype(np.float64)


def make_euroc(root: Path, cams=("cam0",), n_frames: int = 3, images=None, imu_rows: int | None = 400,
               imu_lines=None) -> Path:
    """A small EuRoC folder ``root/mav0`` with the real V1_01 sensor.yaml files.

    Args:
        cams: cameras to create (real sensor.yaml, data.csv with the real first ``n_frames`` stamps).
        images: None -> copy the real PNGs; else a dict cam -> list of uint8 images (one per frame).
        imu_rows: copy this many real imu0 rows (None: no imu0 folder).
        imu_lines: explicit imu0 data rows (strings) instead of real ones.
    """
    mav0 = root / "mav0"
    src = V101 / "mav0"
    stamps = [r.split(",")[0] for r in _data_rows(src / "cam0" / "data.csv")[:n_frames]]
    for cam in cams:
        (mav0 / cam / "data").mkdir(parents=True)
        shutil.copy(src / cam / "sensor.yaml", mav0 / cam / "sensor.yaml")
        rows = ["#timestamp [ns],filename"]
        for i, s in enumerate(stamps):
            dst = mav0 / cam / "data" / f"{s}.png"
            if images is None:
                shutil.copy(src / cam / "data" / f"{s}.png", dst)
            else:
                assert cv2.imwrite(str(dst), images[cam][i])
            rows.append(f"{s},{s}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(rows) + "\n")
    if imu_rows is not None or imu_lines is not None:
        (mav0 / "imu0").mkdir(parents=True)
        shutil.copy(src / "imu0" / "sensor.yaml", mav0 / "imu0" / "sensor.yaml")
        if imu_lines is None:
            imu_lines = real_imu_rows(imu_rows)
        header = (src / "imu0" / "data.csv").read_text().splitlines()[0]
        (mav0 / "imu0" / "data.csv").write_text("\n".join([header] + list(imu_lines)) + "\n")
    return root


def real_imu_rows(n: int) -> list[str]:
    with open(V101 / "mav0" / "imu0" / "data.csv") as fh:
        next(fh)
        return [next(fh).rstrip("\n") for _ in range(n)]


# ------------------------------------------------------------------ fixtures on the real excerpt
@pytest.fixture(scope="module")
def v101():
    return EurocSequence(V101)


@pytest.fixture(scope="module")
def v101_raw():
    return EurocSequence(V101, EurocOptions(undistort=False))


@pytest.fixture(scope="module")
def v101_yaml():
    return {n: load_euroc_yaml(V101 / "mav0" / n / "sensor.yaml") for n in ("cam0", "cam1", "imu0")}


# ------------------------------------------------------------------ 1. V1_01 excerpt
def test_v101_counts_and_missing_cam1_images_warned(caplog):
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        seq = EurocSequence(V101)
    assert len(seq) == N_FRAMES
    assert seq.raw_camera_counts == {"cam0": 95, "cam1": 95}
    assert len(_data_rows(V101 / "mav0" / "cam1" / "data.csv")) == 99  # the data really lists 4 more
    msgs = _warnings(caplog)
    missing = [m for m in msgs if "cam1" in m and "4 row(s)" in m and "do not exist" in m]
    assert len(missing) == 1, msgs
    info = seq.info()
    assert info["rig_frames"] == 95
    assert info["imu_samples"] == N_IMU
    assert info["imu_gaps"] == 0
    assert info["cameras"] == {"cam0": 95, "cam1": 95}
    assert info["stereo"] is True and info["has_ground_truth"] is True and info["has_depth"] is False
    assert info["resolution"] == [W, H]
    assert info["duration_s"] == pytest.approx(4.7, abs=1e-6)
    assert info["imu_duration_s"] == pytest.approx(145.595, abs=1e-3)


def test_v101_frame_stamps(v101):
    t = v101.frame_times
    assert t.shape == (N_FRAMES,)
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(np.diff(t), 0.05, atol=1e-6)  # 20 Hz (real stamps jitter by 128 ns)
    # they are the first 95 cam0 stamps of the csv (the ones with images in both cameras)
    ns = [int(r.split(",")[0]) for r in _data_rows(V101 / "mav0" / "cam0" / "data.csv")][:N_FRAMES]
    np.testing.assert_allclose(t, np.array([n / 10**9 for n in ns]), rtol=0, atol=5e-7)
    assert t[0] == pytest.approx(1403715273.262142976, abs=5e-7)
    assert t[-1] == pytest.approx(1403715277.962142976, abs=5e-7)


def test_v101_imu_stamps_200hz_no_gaps(v101):
    imu = v101.imu
    assert len(imu) == N_IMU == len(_data_rows(V101 / "mav0" / "imu0" / "data.csv"))
    assert imu.gyro.shape == (N_IMU, 3) and imu.accel.shape == (N_IMU, 3)
    dt = np.diff(imu.t)
    assert np.all(dt > 0)
    np.testing.assert_allclose(dt, 0.005, atol=1e-6)
    assert imu.gaps == []
    # the log covers the whole excerpt
    assert imu.t[0] <= v101.frame_times[0] and imu.t[-1] >= v101.frame_times[-1]
    # first row is read exactly (gyro then accel)
    np.testing.assert_allclose(imu.gyro[0], [-0.0020943951023931952, 0.017453292519943295, 0.07749261878854824])
    np.testing.assert_allclose(imu.accel[0], [9.0874956666666655, 0.13075533333333333, -3.6938381666666662])


def test_v101_imu_noise_from_sensor_yaml(v101, v101_yaml):
    n = v101.imu_noise
    assert n == ImuNoise(1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3, 200.0)
    y = v101_yaml["imu0"]
    assert n.gyro_noise_density == y["gyroscope_noise_density"]
    assert n.gyro_random_walk == y["gyroscope_random_walk"]
    assert n.accel_noise_density == y["accelerometer_noise_density"]
    assert n.accel_random_walk == y["accelerometer_random_walk"]
    assert n.rate_hz == y["rate_hz"] == 200
    assert n == EUROC_IMU_NOISE


def test_v101_raw_calibration(v101_raw, v101_yaml):
    c0, c1 = v101_raw.cameras
    assert (c0.name, c1.name) == ("cam0", "cam1")
    np.testing.assert_array_equal(c0.intrinsics, [458.654, 457.296, 367.215, 248.375])
    np.testing.assert_array_equal(c1.intrinsics, [457.587, 456.134, 379.999, 255.238])
    np.testing.assert_array_equal(c0.distortion, [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])
    np.testing.assert_array_equal(c1.distortion, [-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05])
    assert (c0.width, c0.height) == (c1.width, c1.height) == (W, H)
    # imu0's T_BS is the identity, so body-from-camera is each camera's T_BS verbatim
    np.testing.assert_array_equal(np.reshape(v101_yaml["imu0"]["T_BS"]["data"], (4, 4)), np.eye(4))
    for c in (c0, c1):
        np.testing.assert_allclose(c.T_bc, np.reshape(v101_yaml[c.name]["T_BS"]["data"], (4, 4)),
                                   rtol=0, atol=1e-15)
    assert c0.T_bc[0, 3] == -0.0216401454975
    # raw images are delivered untouched
    assert all(m is None for m in v101_raw._maps.values())
    f = v101_raw.frame(0)
    raw0 = cv2.imread(str(V101 / "mav0" / "cam0" / "data" / "1403715273262142976.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(f.images["cam0"], raw0)
    assert f.images["cam1"].shape == (H, W) and f.images["cam1"].dtype == np.uint8


def test_v101_raw_stereo_baseline(v101_raw):
    c0, c1 = v101_raw.cameras
    T_c1c0 = inv_T(c1.T_bc) @ c0.T_bc
    assert np.linalg.norm(T_c1c0[:3, 3]) == pytest.approx(BASELINE, abs=1e-3)
    # the raw rig is *not* rectified: a small relative rotation (~0.5 deg)
    ang = np.degrees(np.linalg.norm(cv2.Rodrigues(T_c1c0[:3, :3])[0]))
    assert 0.1 < ang < 2.0


def test_v101_ground_truth(v101):
    gt = v101.ground_truth
    assert gt is not None
    n_rows = len(_data_rows(V101 / "mav0" / "state_groundtruth_estimate0" / "data.csv"))
    assert len(gt) == n_rows == 2895
    assert gt.T.shape == (2895, 4, 4)
    assert np.all(np.diff(gt.t) > 0)
    assert gt.t[0] == pytest.approx(v101.frame_times[0], abs=1e-6)
    np.testing.assert_allclose(gt.positions[0], [0.878895, 2.1834, 0.948427])
    R = gt.T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    # the 17-column file also carries velocity and biases
    assert gt.velocity is not None and gt.velocity.shape == (2895, 3)
    np.testing.assert_allclose(gt.velocity[0], [0.00157587, 0.00179383, -0.00231615])
    np.testing.assert_allclose(gt.gyro_bias[0], [-0.00224703, 0.0215352, 0.0770299])
    np.testing.assert_allclose(gt.accel_bias[0], [-0.0180115, 0.0659796, 0.0309774])


def test_v101_mav_static_over_excerpt(v101):
    gt = v101.ground_truth
    m = (gt.t >= v101.frame_times[0] - 1e-6) & (gt.t <= v101.frame_times[-1] + 1e-6)
    assert m.sum() == N_FRAMES  # ground truth is at the cam0 stamps
    P = gt.positions[m]
    assert np.linalg.norm(P - P[0], axis=1).max() < 0.01
    R = gt.T[m, :3, :3]
    ang = [np.degrees(np.linalg.norm(cv2.Rodrigues(R[0].T @ Ri)[0])) for Ri in R]
    assert max(ang) < 1.0


def test_v101_static_imu_agrees_with_ground_truth(v101):
    """At rest the bias-corrected specific force, rotated by the GT orientation, points up with |g|, and the
    mean gyro equals the GT gyro bias: the IMU and ground-truth frames are consistent (body = IMU)."""
    gt, imu, t = v101.ground_truth, v101.imu, v101.frame_times
    m = (imu.t >= t[0]) & (imu.t <= t[-1])
    a = imu.accel[m].mean(0) - gt.accel_bias[0]
    g_w = gt.T[0, :3, :3] @ a
    assert np.linalg.norm(g_w) == pytest.approx(9.81, abs=0.05)
    assert np.degrees(np.arccos(g_w[2] / np.linalg.norm(g_w))) < 1.0
    np.testing.assert_allclose(imu.gyro[m].mean(0), gt.gyro_bias[0], atol=3e-3)


def test_v101_rectified_stereo(v101, v101_raw):
    c0, c1 = v101.cameras
    T_c1c0 = inv_T(c1.T_bc) @ c0.T_bc
    np.testing.assert_allclose(T_c1c0[:3, :3], np.eye(3), rtol=0, atol=1e-9)
    assert T_c1c0[0, 3] == pytest.approx(-BASELINE, abs=1e-3)
    np.testing.assert_allclose(T_c1c0[1:3, 3], 0.0, atol=1e-9)
    # rectification is a pure rotation of each camera: the centres do not move
    r0, r1 = v101_raw.cameras
    np.testing.assert_allclose(c0.T_bc[:3, 3], r0.T_bc[:3, 3], atol=1e-15)
    np.testing.assert_allclose(c1.T_bc[:3, 3], r1.T_bc[:3, 3], atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(T_c1c0[:3, 3]),
                               np.linalg.norm((inv_T(r1.T_bc) @ r0.T_bc)[:3, 3]), atol=1e-12)
    # the same pinhole, no distortion
    np.testing.assert_array_equal(c0.intrinsics, c1.intrinsics)
    assert c0.fx == c0.fy
    assert not np.any(c0.distortion) and not np.any(c1.distortion)
    assert (c0.width, c0.height) == (c1.width, c1.height) == (W, H)
    f = v101.frame(0)
    assert f.images["cam0"].shape == f.images["cam1"].shape == (H, W)
    assert f.images["cam0"].dtype == np.uint8


def test_v101_resize_halves_intrinsics(v101):
    seq = EurocSequence(V101, EurocOptions(resolution=(376, 240)))
    for full, half in zip(v101.cameras, seq.cameras):
        assert (half.width, half.height) == (376, 240)
        assert half.fx == pytest.approx(full.fx / 2, rel=1e-12)
        assert half.fy == pytest.approx(full.fy / 2, rel=1e-12)
        # pixel-centre convention: pixel i covers [i-0.5, i+0.5]
        assert half.cx == pytest.approx((full.cx + 0.5) / 2 - 0.5, abs=1e-12)
        assert half.cy == pytest.approx((full.cy + 0.5) / 2 - 0.5, abs=1e-12)
        np.testing.assert_array_equal(half.T_bc, full.T_bc)
    assert seq.info()["resolution"] == [376, 240]
    f = seq.frame(3)
    assert f.images["cam0"].shape == f.images["cam1"].shape == (240, 376)
    # the resized image is the full-size rectified image averaged 2x2
    full = v101.frame(3).images["cam0"].astype(np.float64)
    down = full.reshape(240, 2, 376, 2).mean(axis=(1, 3))
    assert np.abs(f.images["cam0"] - down).max() <= 1.0


def test_v101_raw_resize_keeps_distortion(v101_raw):
    seq = EurocSequence(V101, EurocOptions(undistort=False, resolution=(376, 240)))
    c, full = seq.camera, v101_raw.camera
    assert c.fx == pytest.approx(full.fx / 2) and c.cx == pytest.approx((full.cx + 0.5) / 2 - 0.5)
    np.testing.assert_array_equal(c.distortion, full.distortion)  # coefficients act on normalised coords
    assert seq.frame(0).images["cam0"].shape == (240, 376)


def test_v101_mono_option(v101):
    seq = EurocSequence(V101, EurocOptions(stereo=False))
    assert [c.name for c in seq.cameras] == ["cam0"]
    assert not seq.is_stereo
    assert seq.raw_camera_counts == {"cam0": 95}
    assert len(seq) == 95
    assert set(seq.frame(0).images) == {"cam0"}


def test_v101_mav0_folder_itself(v101):
    seq = EurocSequence(V101 / "mav0", EurocOptions(stereo=False))
    assert seq.name == "euroc_V1_01_excerpt"
    assert len(seq) == 95


def test_v101_frame_index_checks(v101):
    f = v101.frame(94)
    assert f.index == 94 and f.t == v101.frame_times[94]
    with pytest.raises(IndexError):
        v101.frame(95)
    with pytest.raises(IndexError):
        v101.frame(-1)


# ------------------------------------------------------------------ 2. undistortion straightens lines
def _line_points_c() -> list[np.ndarray]:
    """Camera-frame 3D points on three straight lines reaching far into the distorted image corners."""
    s = np.linspace(-1, 1, 9)
    z = 2.0
    horiz = np.stack([0.6 * s, np.full_like(s, -0.35), np.ones_like(s)], 1) * z
    vert = np.stack([np.full_like(s, -0.68), 0.4 * s, np.ones_like(s)], 1) * z
    # off-centre diagonal (a line through the principal point stays straight under radial distortion)
    diag = np.stack([-0.15 + 0.45 * s, 0.2 + 0.2 * s, np.ones_like(s)], 1) * (z + 1.0)
    return [horiz, vert, diag]


def test_undistortion_points_collinear_via_reader_map():
    """Distorted projections of straight 3D lines are curved; the reader's undistortion straightens them."""
    raw = EurocSequence(V101, EurocOptions(stereo=False, undistort=False)).camera
    seq = EurocSequence(V101, EurocOptions(stereo=False))
    cam = seq.camera
    assert seq._maps["cam0"] is not None
    mx, my = seq._maps["cam0"]
    assert mx.shape == my.shape == (H, W)
    for X in _line_points_c():
        d = _project_raw(raw, X)
        assert _line_residual(d) > 3.0  # barrel distortion bends the lines by several pixels
        u = _undistort(d, raw, cam.K)
        assert _line_residual(u) < 0.01
        # ... and lands where the undistorted pinhole projects the 3D points
        np.testing.assert_allclose(u, _project_pinhole(cam, X), atol=1e-6)
        # plain cv2.undistortPoints (5 iterations) agrees to a fraction of a pixel
        u5 = cv2.undistortPoints(d.reshape(-1, 1, 2), raw.K, raw.distortion, P=cam.K)[:, 0]
        np.testing.assert_allclose(u5, u, atol=0.2)
        # the reader's map sends those undistorted pixels back to the distorted ones
        back = np.c_[_sample_map(mx, u), _sample_map(my, u)]
        np.testing.assert_allclose(back, d, atol=0.05)


def test_undistortion_straightens_dots_through_remap(tmp_path):
    """End to end: dots at the distorted projections of line points, written as a PNG, read back (mono,
    undistort=True), are collinear and sit where cv2.undistortPoints puts them."""
    raw = EurocSequence(V101, EurocOptions(stereo=False, undistort=False)).camera
    lines = _line_points_c()
    d_lines = [_project_raw(raw, X) for X in lines]
    d_all = np.concatenate(d_lines)
    img = _render_dots(d_all)
    make_euroc(tmp_path, cams=("cam0",), n_frames=1, images={"cam0": [img]}, imu_rows=None)

    # the raw image read back without undistortion: dots where drawn, lines curved
    raw_seq = EurocSequence(tmp_path, EurocOptions(stereo=False, undistort=False))
    raw_img = raw_seq.frame(0).images["cam0"]
    np.testing.assert_array_equal(raw_img, img)
    found_raw = _match(_dot_centroids(raw_img), d_all)
    np.testing.assert_allclose(found_raw, d_all, atol=0.05)

    seq = EurocSequence(tmp_path, EurocOptions(stereo=False, undistort=True))
    cam = seq.camera
    out = seq.frame(0).images["cam0"]
    assert out.shape == (H, W)
    cents = _dot_centroids(out)
    assert len(cents) == len(d_all)
    start = 0
    for X, d in zip(lines, d_lines):
        u_cv = _undistort(d, raw, cam.K)
        found = _match(cents, u_cv)
        found_raw_line = found_raw[start:start + len(d)]
        start += len(d)
        assert _line_residual(found_raw_line) > 3.0
        assert _line_residual(found) < 0.2
        np.testing.assert_allclose(found, u_cv, atol=0.2)
        np.testing.assert_allclose(found, _project_pinhole(cam, X), atol=0.2)


# ------------------------------------------------------------------ 3. rectification
def _rig_points_b(raw0) -> np.ndarray:
    """Body-frame 3D points seen by both cameras at 2-5 m, spread over the image."""
    g = np.array([[x, y, 1.0] for x in np.linspace(-0.45, 0.45, 5) for y in np.linspace(-0.3, 0.3, 4)])
    depth = np.linspace(2.0, 5.0, len(g))
    X_c0 = g * depth[:, None]
    return (raw0.T_bc @ np.c_[X_c0, np.ones(len(X_c0))].T).T[:, :3]


def test_rectification_same_row_analytic_and_maps(v101, v101_raw):
    r0, r1 = v101_raw.cameras
    c0, c1 = v101.cameras
    X_b = _rig_points_b(r0)
    p0 = _project_pinhole(c0, _to_cam(c0, X_b))
    p1 = _project_pinhole(c1, _to_cam(c1, X_b))
    for p in (p0, p1):
        assert np.all((p >= 0) & (p <= [W - 1, H - 1]))
    np.testing.assert_allclose(p0[:, 1], p1[:, 1], rtol=0, atol=1e-6)  # same row
    disparity = p0[:, 0] - p1[:, 0]
    depth0 = _to_cam(c0, X_b)[:, 2]
    np.testing.assert_allclose(disparity, c0.fx * BASELINE / depth0, rtol=2e-3)  # d = f b / z
    # the raw (distorted) pixels of the same points ...
    d0 = _project_raw(r0, _to_cam(r0, X_b))
    d1 = _project_raw(r1, _to_cam(r1, X_b))
    assert np.abs(d0[:, 1] - d1[:, 1]).max() > 5.0  # raw rows differ (unrectified rig)
    for name, p, d in (("cam0", p0, d0), ("cam1", p1, d1)):
        mx, my = v101._maps[name]
        # forward: the map at the rectified pixel points at the raw pixel
        src = np.c_[_sample_map(mx, p), _sample_map(my, p)]
        np.testing.assert_allclose(src, d, atol=0.05)
        # inverse: nearest map entry to the raw pixel, refined by one Newton step on the map's Jacobian
        for (u, v), (du, dv) in zip(p, d):
            dist = (mx - du) ** 2 + (my - dv) ** 2
            vi, ui = np.unravel_index(np.argmin(dist), dist.shape)
            assert np.hypot(ui - u, vi - v) < 1.0
            J = np.array([[mx[vi, ui + 1] - mx[vi, ui], mx[vi + 1, ui] - mx[vi, ui]],
                          [my[vi, ui + 1] - my[vi, ui], my[vi + 1, ui] - my[vi, ui]]], np.float64)
            q = np.array([ui, vi], float) + np.linalg.solve(J, [du - mx[vi, ui], dv - my[vi, ui]])
            assert np.hypot(q[0] - u, q[1] - v) < 0.05


def test_rectification_dots_on_same_row_through_remap(tmp_path, v101_raw):
    """Dots drawn at the raw projections of 3D points into cam0 and cam1 come out of the stereo reader on the
    same image row, at the rectified cameras' projections."""
    r0, r1 = v101_raw.cameras
    X_b = _rig_points_b(r0)
    d0 = _project_raw(r0, _to_cam(r0, X_b))
    d1 = _project_raw(r1, _to_cam(r1, X_b))
    make_euroc(tmp_path, cams=("cam0", "cam1"), n_frames=1,
               images={"cam0": [_render_dots(d0)], "cam1": [_render_dots(d1)]}, imu_rows=None)
    seq = EurocSequence(tmp_path)
    assert seq.is_stereo
    c0, c1 = seq.cameras
    p0 = _project_pinhole(c0, _to_cam(c0, X_b))
    p1 = _project_pinhole(c1, _to_cam(c1, X_b))
    f = seq.frame(0)
    f0 = _match(_dot_centroids(f.images["cam0"]), p0)
    f1 = _match(_dot_centroids(f.images["cam1"]), p1)
    np.testing.assert_allclose(f0, p0, atol=0.2)
    np.testing.assert_allclose(f1, p1, atol=0.2)
    np.testing.assert_allclose(f0[:, 1], f1[:, 1], atol=0.2)
    assert np.abs(d0[:, 1] - d1[:, 1]).max() > 5.0


# ------------------------------------------------------------------ 4. MH_03: IMU + ground truth only
@pytest.fixture(scope="module")
def mh03():
    return EurocSequence(MH03)


def test_mh03_imu_only(mh03):
    assert mh03.cameras == []
    assert not mh03.is_stereo
    ts = [int(l) for l in _data_rows(MH03 / "mav0" / "cam0_timestamps.txt")]
    assert len(ts) == 2700 == len(mh03)
    np.testing.assert_allclose(mh03.frame_times, np.array([n / 10**9 for n in ts]), rtol=0, atol=5e-7)
    assert np.all(np.diff(mh03.frame_times) > 0)
    np.testing.assert_allclose(np.diff(mh03.frame_times), 0.05, atol=1e-6)


def test_mh03_imu(mh03):
    rows = _data_rows(MH03 / "mav0" / "imu0" / "data.csv")
    assert len(mh03.imu) == len(rows) == 27008
    assert mh03.imu.t[0] == pytest.approx(int(rows[0].split(",")[0]) / 1e9, abs=5e-7)
    assert mh03.imu.t[-1] == pytest.approx(int(rows[-1].split(",")[0]) / 1e9, abs=5e-7)
    assert np.all(np.diff(mh03.imu.t) > 0)
    assert mh03.imu.gaps == []
    np.testing.assert_allclose(mh03.imu.accel[0], [9.4470728333333334, -0.9398039583333333, -2.4516624999999999])
    assert mh03.imu_noise == EUROC_IMU_NOISE


def test_mh03_ground_truth_from_tum(mh03):
    gt = mh03.ground_truth
    rows = _data_rows(MH03 / "mav0" / "state_groundtruth_estimate0" / "groundtruth_tum.txt")
    assert gt is not None and len(gt) == len(rows) == 26302
    assert gt.t[0] == 1403637132.88832
    np.testing.assert_allclose(gt.positions[0], [4.631117, -1.786812, 0.577113])
    assert gt.velocity is None
    assert np.all(np.diff(gt.t) > 0)
    assert gt.length() > 10.0  # a real flight, not a static log


def test_mh03_info_and_frame(mh03):
    info = mh03.info()
    assert info["resolution"] is None and info["intrinsics"] is None
    assert info["rig_frames"] == 2700
    assert info["imu_samples"] == 27008
    assert info["has_ground_truth"] is True
    assert info["stereo"] is False
    assert info["duration_s"] == pytest.approx(134.95, abs=1e-3)
    with pytest.raises(DataError, match="no camera images"):
        mh03.frame(0)
    with pytest.raises(DataError):
        next(mh03.frames())


def test_unsorted_cam0_timestamps_txt(tmp_path):
    mav0 = tmp_path / "mav0"
    mav0.mkdir()
    (mav0 / "cam0_timestamps.txt").write_text("1000000000\n1050000000\n1025000000\n")
    with pytest.raises(DataError) as ei:
        EurocSequence(tmp_path)
    assert f"{mav0 / 'cam0_timestamps.txt'}:3" in str(ei.value)


# ------------------------------------------------------------------ 5. bad input
IMU_CSV = "mav0/imu0/data.csv"


def _imu_seq(tmp_path, lines):
    make_euroc(tmp_path, cams=(), imu_lines=lines)
    return EurocSequence(tmp_path)


def test_small_fixture_reads(tmp_path):
    make_euroc(tmp_path, cams=("cam0", "cam1"), n_frames=3, imu_rows=400)
    seq = EurocSequence(tmp_path)
    assert len(seq) == 3 and len(seq.imu) == 400 and seq.imu.gaps == []
    assert seq.ground_truth is None
    assert [f.index for f in seq.frames()] == [0, 1, 2]


def test_imu_unsorted(tmp_path):
    rows = real_imu_rows(100)
    rows[10], rows[11] = rows[11], rows[10]  # file lines 12 and 13 (line 1 is the header)
    with pytest.raises(DataError, match="earlier than the previous") as ei:
        _imu_seq(tmp_path, rows)
    assert ei.value.line == 13
    assert f"{tmp_path / IMU_CSV}:13" in str(ei.value)


def test_imu_duplicate_dropped_with_warning(tmp_path, caplog):
    rows = real_imu_rows(100)
    rows.insert(51, rows[50])
    with caplog.at_level(logging.WARNING):
        seq = _imu_seq(tmp_path, rows)
    assert len(seq.imu) == len(rows) - 1 == 100
    assert np.all(np.diff(seq.imu.t) > 0)
    assert seq.imu.gaps == []
    msgs = [m for m in _warnings(caplog) if "duplicate" in m]
    assert len(msgs) == 1 and str(tmp_path / IMU_CSV) in msgs[0]


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda r: r.replace(r.split(",")[2], "nan", 1), "NaN"),
        (lambda r: r.replace(r.split(",")[5], "NaN", 1), "NaN"),
        (lambda r: r.replace(r.split(",")[4], "1.2.3", 1), "non-numeric"),
        (lambda r: r.replace(r.split(",")[1], "x", 1), "non-numeric"),
        (lambda r: r.rsplit(",", 1)[0], "expected 7 columns, found 6"),
        (lambda r: r.split(",")[0], "expected 7 columns, found 1"),
    ],
    ids=["nan-gyro", "nan-accel", "bad-number", "letter", "six-columns", "stamp-only"],
)
def test_imu_bad_row_names_line(tmp_path, mutate, match):
    rows = real_imu_rows(60)
    rows[40] = mutate(rows[40])  # file line 42
    with pytest.raises(DataError, match=match) as ei:
        _imu_seq(tmp_path, rows)
    assert ei.value.line == 42
    assert ei.value.path == tmp_path / IMU_CSV
    assert f"{tmp_path / IMU_CSV}:42: " in str(ei.value)


def test_imu_bad_timestamp_names_line(tmp_path):
    rows = real_imu_rows(20)
    rows[5] = "14037152732a2142976," + rows[5].split(",", 1)[1]
    with pytest.raises(DataError) as ei:
        _imu_seq(tmp_path, rows)
    assert ei.value.line == 7


def test_imu_gap_detected_and_warned(tmp_path, caplog):
    rows = real_imu_rows(300)
    del rows[100:119]  # 19 samples missing -> 100 ms between rows 99 and 119
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        seq = _imu_seq(tmp_path, rows)
    assert len(seq.imu) == 281
    assert len(seq.imu.gaps) == 1
    g0, g1 = seq.imu.gaps[0]
    assert g1 - g0 == pytest.approx(0.1, abs=1e-5)
    assert g0 == pytest.approx(int(rows[99].split(",")[0]) / 1e9, abs=5e-7)
    assert seq.info()["imu_gaps"] == 1
    msgs = [m for m in _warnings(caplog) if "IMU gap" in m]
    assert len(msgs) == 1 and "0.100 s" in msgs[0]


def test_imu_noise_missing_in_sensor_yaml(tmp_path):
    make_euroc(tmp_path, cams=(), imu_rows=50)
    y = tmp_path / "mav0" / "imu0" / "sensor.yaml"
    y.write_text("\n".join(l for l in y.read_text().splitlines() if "gyroscope_random_walk" not in l))
    with pytest.raises(DataError, match="IMU noise") as ei:
        EurocSequence(tmp_path)
    assert ei.value.path == y


@pytest.mark.parametrize("kind", ["truncated", "garbage", "empty"])
def test_corrupt_png_names_image_other_frames_load(tmp_path, kind):
    make_euroc(tmp_path, cams=("cam0",), n_frames=3, imu_rows=None)
    seq = EurocSequence(tmp_path)
    bad = seq._paths["cam0"][1]
    data = bad.read_bytes()
    bad.write_bytes({"truncated": data[: len(data) // 2],
                     "garbage": np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes(),
                     "empty": b""}[kind])
    seq = EurocSequence(tmp_path)  # the image list is built from data.csv; decoding is lazy
    assert len(seq) == 3
    with pytest.raises(DataError, match="cannot read or decode image") as ei:
        seq.frame(1)
    assert ei.value.path == bad
    assert bad.name in str(ei.value)
    for i in (0, 2):
        f = seq.frame(i)
        assert f.images["cam0"].shape == (H, W)
        assert f.images["cam0"].std() > 1.0  # real image content


def test_missing_mav0(tmp_path):
    (tmp_path / "cam0").mkdir()
    with pytest.raises(DataError, match="no mav0") as ei:
        EurocSequence(tmp_path)
    assert ei.value.path == tmp_path
    with pytest.raises(DataError, match="no mav0"):
        EurocSequence(tmp_path / "does_not_exist")


@pytest.mark.parametrize("drop", ["intrinsics", "resolution"])
def test_sensor_yaml_missing_calibration(tmp_path, drop):
    make_euroc(tmp_path, cams=("cam0",), n_frames=2, imu_rows=None)
    y = tmp_path / "mav0" / "cam0" / "sensor.yaml"
    y.write_text("\n".join(l for l in y.read_text().splitlines() if not l.startswith(drop)))
    with pytest.raises(DataError, match="intrinsics") as ei:
        EurocSequence(tmp_path)
    assert ei.value.path == y
    assert "sensor.yaml" in str(ei.value)


def test_sensor_yaml_missing_file(tmp_path):
    make_euroc(tmp_path, cams=("cam0",), n_frames=2, imu_rows=None)
    (tmp_path / "mav0" / "cam0" / "sensor.yaml").unlink()
    with pytest.raises(DataError, match="file not found") as ei:
        EurocSequence(tmp_path)
    assert ei.value.path.name == "sensor.yaml"


def test_sensor_yaml_bad_distortion_model(tmp_path):
    make_euroc(tmp_path, cams=("cam0",), n_frames=2, imu_rows=None)
    y = tmp_path / "mav0" / "cam0" / "sensor.yaml"
    y.write_text(y.read_text().replace("radial-tangential", "equidistant"))
    with pytest.raises(DataError, match="equidistant") as ei:
        EurocSequence(tmp_path)
    assert ei.value.path == y


def test_missing_cam0_image_skipped_with_warning(tmp_path, caplog):
    make_euroc(tmp_path, cams=("cam0",), n_frames=4, imu_rows=None)
    mav0 = tmp_path / "mav0"
    gone = sorted((mav0 / "cam0" / "data").iterdir())[2]
    gone.unlink()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        seq = EurocSequence(tmp_path)
    assert len(seq) == 3
    assert seq.raw_camera_counts == {"cam0": 3}
    ns = int(gone.stem)
    assert not np.any(np.abs(seq.frame_times - ns / 1e9) < 1e-6)
    msgs = [m for m in _warnings(caplog) if "do not exist" in m]
    assert len(msgs) == 1 and "1 row(s)" in msgs[0] and "cam0" in msgs[0]
    assert [f.images["cam0"].shape for f in seq.frames()] == [(H, W)] * 3


def test_stereo_pair_dropped_when_one_image_missing(tmp_path, caplog):
    make_euroc(tmp_path, cams=("cam0", "cam1"), n_frames=4, imu_rows=None)
    gone = sorted((tmp_path / "mav0" / "cam0" / "data").iterdir())[1]
    gone.unlink()
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        seq = EurocSequence(tmp_path)
    assert len(seq) == 3
    assert seq.raw_camera_counts == {"cam0": 3, "cam1": 4}
    assert any("no stereo partner" in m for m in _warnings(caplog))
    for i in range(3):
        n0, n1 = seq._paths["cam0"][i].name, seq._paths["cam1"][i].name
        assert n0 == n1


def test_depth0_paired_with_real_magnitude_stamps(tmp_path):
    """depth0 (our synthetic-data extension) is matched to frames by their nanosecond stamps, also for
    EuRoC-sized stamps (~1.4e18 ns) that do not survive a float64 round trip."""
    make_euroc(tmp_path, cams=("cam0",), n_frames=5, imu_rows=None)
    mav0 = tmp_path / "mav0"
    (mav0 / "depth0" / "data").mkdir(parents=True)
    rows = ["#timestamp [ns],filename"]
    for i, r in enumerate(_data_rows(mav0 / "cam0" / "data.csv")):
        s = r.split(",")[0]
        cv2.imwrite(str(mav0 / "depth0" / "data" / f"{s}.png"), np.full((H, W), 1000 * (i + 1), np.uint16))
        rows.append(f"{s},{s}.png")
    (mav0 / "depth0" / "data.csv").write_text("\n".join(rows) + "\n")
    seq = EurocSequence(tmp_path, EurocOptions(undistort=False))
    assert seq.has_depth
    for i in range(5):
        d = seq.frame(i).depth
        assert d is not None and d.dtype == np.float32
        np.testing.assert_allclose(d, float(i + 1))
