"""EuRoC ASL reader (``mav0/cam0``, ``cam1``, ``imu0``, ``state_groundtruth_estimate0``, optional ``depth0``).

The reader undistorts (radial-tangential) and, for stereo, rectifies with OpenCV, then resizes to a
configured resolution with the intrinsics adjusted. After rectification each camera's ``T_bc`` includes
the rectifying rotation, so ``T_wc = T_wb @ T_bc`` stays exact. The body frame is the IMU frame.

``depth0`` is our extension for synthetic data: 16-bit PNGs of cam0 z-depth, metres = value / depth_scale.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from ..errors import DataError
from ..geometry import T_from_pos_quat, inv_T, make_T
from .sequence import Sequence
from .tables import check_increasing, find_gaps, ns_to_s, read_table
from .types import Frame, ImuData, ImuNoise, PinholeCamera, Trajectory

log = logging.getLogger(__name__)

_RIG_TOLERANCE_RAD = 1e-9
QUAT_NORM_TOLERANCE = 1e-2  # ground-truth quaternions further from unit norm are corrupt, not rounding  # relative rotation below this counts as an already-rectified rig


@dataclass
class EurocOptions:
    """How to deliver images.

    Attributes:
        stereo: deliver ``cam0`` and ``cam1`` (rectified pair) if both exist; else ``cam0`` only.
        undistort: undistort (and rectify for stereo); False delivers raw images with raw calibration.
        resolution: ``(width, height)`` to resize to, or None to keep the (rectified) size.
        rectify_alpha: stereo rectification free scaling (OpenCV): 0 keeps only valid pixels, 1 keeps all
            source pixels. Mono undistortion keeps the source intrinsics.
    """

    stereo: bool = True
    undistort: bool = True
    resolution: tuple[int, int] | None = None
    rectify_alpha: float = 0.0


def load_euroc_yaml(path: Path) -> dict:
    """Parse an EuRoC ``sensor.yaml`` (which starts with an OpenCV ``%YAML:1.0`` line PyYAML rejects)."""
    if not path.is_file():
        raise DataError("file not found", path)
    try:
        raw = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(f"not UTF-8 text ({exc.reason})", path) from None
    text = "\n".join(l for l in raw.splitlines() if not l.lstrip().startswith("%"))
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise DataError(f"invalid YAML: {exc}", path) from None
    if not isinstance(data, dict):
        raise DataError("expected a mapping", path)
    return data


def read_image_table(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """A camera's ``data.csv``: (N,) times (s) and the image file names, in time order (duplicates dropped,
    a decrease refused); whether the images exist is not checked."""
    tab = read_table(path, n_numeric=1, text_cols=1, sep=",")
    t = ns_to_s(tab.first, tab.path, tab.lines)
    keep = check_increasing(t, tab.path, tab.lines)
    return t[keep], [e[0] for e, k in zip(tab.extra, keep) if k]


def read_T_BS(path: str | Path) -> np.ndarray:
    """The (4,4) ``T_BS`` (body-from-sensor) of an EuRoC ``sensor.yaml``; the identity when it has none."""
    path = Path(path)
    return _T_BS(load_euroc_yaml(path), path)


def _T_BS(cfg: dict, path: Path) -> np.ndarray:
    tbs = cfg.get("T_BS")
    if tbs is None:
        return np.eye(4)
    try:
        T = np.asarray(tbs["data"], dtype=np.float64).reshape(4, 4)
    except (KeyError, ValueError, TypeError):
        raise DataError("T_BS must have 16 values in 'data'", path) from None
    if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-5):
        raise DataError("T_BS rotation is not orthonormal", path)
    return T


def _read_camera_yaml(path: Path, name: str, T_b_imu_inv: np.ndarray) -> PinholeCamera:
    cfg = load_euroc_yaml(path)
    try:
        fx, fy, cx, cy = (float(v) for v in cfg["intrinsics"])
        w, h = (int(v) for v in cfg["resolution"])
    except (KeyError, ValueError, TypeError):
        raise DataError("needs 'intrinsics: [fu, fv, cu, cv]' and 'resolution: [w, h]'", path) from None
    model = cfg.get("distortion_model", "radial-tangential")
    if model not in ("radial-tangential", "radtan", "none"):
        raise DataError(f"unsupported distortion_model {model!r} (radial-tangential only)", path)
    try:
        dist = np.asarray(cfg.get("distortion_coefficients", [0, 0, 0, 0]), dtype=np.float64).ravel()
    except (ValueError, TypeError):
        raise DataError("distortion_coefficients must be numbers", path) from None
    if len(dist) not in (4, 5) or not np.all(np.isfinite(dist)):
        raise DataError(f"radial-tangential needs 4 or 5 finite distortion coefficients, got {len(dist)}", path)
    # body = IMU frame: body-from-camera = (B-from-imu)^-1 @ B-from-camera
    T_bc = T_b_imu_inv @ _T_BS(cfg, path)
    return PinholeCamera(name, w, h, fx, fy, cx, cy, dist, T_bc)


class EurocSequence(Sequence):
    """A sequence in EuRoC ASL layout. ``root`` may be the folder holding ``mav0`` or ``mav0`` itself."""

    format = "euroc"

    def __init__(self, root: str | Path, options: EurocOptions | None = None):
        root = Path(root)
        mav0 = root if root.name == "mav0" else root / "mav0"
        if not mav0.is_dir():
            raise DataError("not an EuRoC ASL folder (no mav0/)", root)
        self.root = mav0
        self.name = (mav0.parent.name if mav0.name == "mav0" else mav0.name) or "euroc"
        self.options = options or EurocOptions()

        self._T_B_imu = np.eye(4)
        if (mav0 / "imu0" / "sensor.yaml").is_file():
            imu_cfg = load_euroc_yaml(mav0 / "imu0" / "sensor.yaml")
            self._T_B_imu = _T_BS(imu_cfg, mav0 / "imu0" / "sensor.yaml")
        self._load_imu()
        self._load_cameras()
        self._load_depth()
        self._load_ground_truth()

    # ---------------------------------------------------------------- loading
    def _load_imu(self) -> None:
        d = self.root / "imu0"
        if not (d / "data.csv").is_file():
            return
        rate = 200.0
        if (d / "sensor.yaml").is_file():
            cfg = load_euroc_yaml(d / "sensor.yaml")
            try:
                rate = float(cfg.get("rate_hz", rate))
                self.imu_noise = ImuNoise(
                    float(cfg["gyroscope_noise_density"]), float(cfg["gyroscope_random_walk"]),
                    float(cfg["accelerometer_noise_density"]), float(cfg["accelerometer_random_walk"]), rate)
            except (KeyError, ValueError, TypeError):
                raise DataError("missing or invalid IMU noise parameters", d / "sensor.yaml") from None
        tab = read_table(d / "data.csv", n_numeric=7, sep=",")
        t = ns_to_s(tab.first, tab.path, tab.lines)
        keep = check_increasing(t, tab.path, tab.lines)
        v = tab.values[keep]
        t = t[keep]
        gaps = find_gaps(t, rate)
        for g0, g1 in gaps:
            log.warning("%s: IMU gap of %.3f s after t=%.6f", tab.path, g1 - g0, g0)
        self.imu = ImuData(t, v[:, 1:4].copy(), v[:, 4:7].copy(), gaps)

    @property
    def T_B_imu(self) -> np.ndarray:
        """(4,4) body-from-IMU of ``imu0/sensor.yaml`` (the identity in EuRoC, where body = IMU)."""
        return self._T_B_imu.copy()

    def _camera_stamps(self, name: str) -> tuple[np.ndarray, list[Path]]:
        """Timestamps and image paths of camera ``name`` whose image file exists."""
        d = self.root / name
        t, names = read_image_table(d / "data.csv")
        paths = [d / "data" / n for n in names]
        exists = np.array([p.is_file() for p in paths], dtype=bool)
        missing = int((~exists).sum())
        if missing:
            log.warning("%s: %d row(s) list images that do not exist; those frames are skipped",
                        d / "data.csv", missing)
        return t[exists], [p for p, e in zip(paths, exists) if e]

    def _load_cameras(self) -> None:
        T_imu_B = inv_T(self._T_B_imu)
        names = [n for n in ("cam0", "cam1") if (self.root / n / "data.csv").is_file()]
        self.raw_camera_counts = {}
        self._paths: dict[str, list[Path]] = {}
        if not names:
            ts_file = self.root / "cam0_timestamps.txt"
            self.cameras = []
            self.frame_times = np.zeros(0)
            if ts_file.is_file():
                tab = read_table(ts_file, n_numeric=1)
                t = ns_to_s(tab.first, tab.path, tab.lines)
                self.frame_times = t[check_increasing(t, tab.path, tab.lines)]
                self.raw_camera_counts["cam0"] = 0
            return
        if "cam0" not in names:
            raise DataError("cam1/ without cam0/: the reference camera must be cam0", self.root)
        if not self.options.stereo:
            names = names[:1]
        raw = {n: _read_camera_yaml(self.root / n / "sensor.yaml", n, T_imu_B) for n in names}
        stamps = {}
        for n in names:
            stamps[n] = self._camera_stamps(n)
            self.raw_camera_counts[n] = len(stamps[n][0])
        t0, p0 = stamps["cam0"]
        if len(names) == 2:
            t1, p1 = stamps["cam1"]
            ns0 = np.round(t0 * 1e9).astype(np.int64)
            ns1 = np.round(t1 * 1e9).astype(np.int64)
            common, i0, i1 = np.intersect1d(ns0, ns1, return_indices=True)
            dropped = len(t0) + len(t1) - 2 * len(common)
            if dropped:
                log.warning("%s: %d image(s) have no stereo partner; those frames are dropped", self.root, dropped)
            self.frame_times = t0[i0]
            self._paths = {"cam0": [p0[i] for i in i0], "cam1": [p1[i] for i in i1]}
        else:
            self.frame_times = t0
            self._paths = {"cam0": p0}
        self._raw_size = {n: (raw[n].width, raw[n].height) for n in names}
        self._setup_undistortion([raw[n] for n in names])

    def _setup_undistortion(self, raw: list[PinholeCamera]) -> None:
        opts = self.options
        self._maps: dict[str, tuple[np.ndarray, np.ndarray] | None] = {}
        if not opts.undistort:
            cams = raw
            self._maps = {c.name: None for c in raw}
        elif len(raw) == 1:
            c = raw[0]
            size = (c.width, c.height)
            if not np.any(c.distortion):
                cams, self._maps = [c], {c.name: None}
            else:
                # keep K: the undistorted image stays square-pixelled like the source (DROID/Kimera do too)
                K_new = c.K
                self._maps[c.name] = cv2.initUndistortRectifyMap(c.K, c.distortion, None, K_new, size,
                                                                 cv2.CV_32FC1)
                cams = [PinholeCamera(c.name, c.width, c.height, K_new[0, 0], K_new[1, 1], K_new[0, 2],
                                      K_new[1, 2], np.zeros(4), c.T_bc.copy())]
        else:
            cams = self._setup_stereo(raw[0], raw[1])
        if opts.resolution is not None:
            w, h = (int(v) for v in opts.resolution)
            self._src_size = {c.name: (c.width, c.height) for c in cams}
            cams = [c.scaled(w, h) for c in cams]
        self.cameras = cams

    def _setup_stereo(self, c0: PinholeCamera, c1: PinholeCamera) -> list[PinholeCamera]:
        T_c1c0 = inv_T(c1.T_bc) @ c0.T_bc  # p_c1 = T_c1c0 p_c0
        R, t = T_c1c0[:3, :3], T_c1c0[:3, 3]
        already = (not np.any(c0.distortion) and not np.any(c1.distortion)
                   and np.allclose(c0.K, c1.K) and (c0.width, c0.height) == (c1.width, c1.height)
                   and np.linalg.norm(cv2.Rodrigues(R)[0]) < _RIG_TOLERANCE_RAD
                   and abs(t[1]) < 1e-9 and abs(t[2]) < 1e-9)
        if already:
            self._maps = {c0.name: None, c1.name: None}
            return [c0, c1]
        size = (c0.width, c0.height)
        R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(c0.K, c0.distortion, c1.K, c1.distortion, size, R, t.reshape(3, 1),
                                                    flags=cv2.CALIB_ZERO_DISPARITY, alpha=self.options.rectify_alpha)
        self._maps = {
            c0.name: cv2.initUndistortRectifyMap(c0.K, c0.distortion, R1, P1[:3, :3], size, cv2.CV_32FC1),
            c1.name: cv2.initUndistortRectifyMap(c1.K, c1.distortion, R2, P2[:3, :3], size, cv2.CV_32FC1),
        }
        out = []
        for c, Rr, P in ((c0, R1, P1), (c1, R2, P2)):
            # x_rect = Rr x_cam, so camera-from-rectified is Rr^T
            T_bc = c.T_bc @ make_T(Rr.T, np.zeros(3))
            out.append(PinholeCamera(c.name, c.width, c.height, P[0, 0], P[1, 1], P[0, 2], P[1, 2],
                                     np.zeros(4), T_bc))
        return out

    def _load_depth(self) -> None:
        d = self.root / "depth0"
        self._depth_paths = None
        if not (d / "data.csv").is_file():
            return
        scale = 1000.0
        if (d / "sensor.yaml").is_file():
            try:
                scale = float(load_euroc_yaml(d / "sensor.yaml").get("depth_scale", scale))
            except (TypeError, ValueError):
                raise DataError("depth_scale must be a number", d / "sensor.yaml") from None
            if not np.isfinite(scale) or scale <= 0:
                raise DataError(f"depth_scale must be positive, got {scale}", d / "sensor.yaml")
        tab = read_table(d / "data.csv", n_numeric=1, text_cols=1, sep=",")
        # match on the same float -> ns rounding as frame_times (ns_to_s); the raw ns of ~1.4e18 stamps
        # does not survive a float64 round trip, so comparing it with round(frame_times * 1e9) would miss
        t = ns_to_s(tab.first, tab.path, tab.lines)
        keep = check_increasing(t, tab.path, tab.lines)
        ns = np.round(t[keep] * 1e9).astype(np.int64)
        tab.extra = [e for e, k in zip(tab.extra, keep) if k]
        by_ns = {int(n): d / "data" / e[0] for n, e in zip(ns, tab.extra)}
        frame_ns = np.round(self.frame_times * 1e9).astype(np.int64)
        self._depth_paths = [by_ns.get(int(n)) for n in frame_ns]
        self._depth_scale = scale
        self.has_depth = any(p is not None for p in self._depth_paths)

    def _load_ground_truth(self) -> None:
        d = self.root / "state_groundtruth_estimate0"
        T_BS = np.eye(4)
        if (d / "sensor.yaml").is_file():
            T_BS = _T_BS(load_euroc_yaml(d / "sensor.yaml"), d / "sensor.yaml")
        if (d / "data.csv").is_file():
            tab = read_table(d / "data.csv", sep=",")  # 8 (pose) or 17 (+ v, bg, ba) columns
            if tab.values.shape[1] < 8:
                raise DataError("ground truth needs at least 8 columns (t, p, q)", tab.path)
            t = ns_to_s(tab.first, tab.path, tab.lines)
            keep = check_increasing(t, tab.path, tab.lines)
            v, t = tab.values[keep], t[keep]
            q_xyzw = v[:, [5, 6, 7, 4]]
            norms = np.linalg.norm(q_xyzw, axis=1)
            bad = np.nonzero(np.abs(norms - 1.0) > QUAT_NORM_TOLERANCE)[0]
            if len(bad):
                raise DataError(f"quaternion norm {norms[bad[0]]:.4f} is not 1", tab.path, int(tab.lines[keep][bad[0]]))
            q_xyzw = q_xyzw / norms[:, None]
            T_wS = T_from_pos_quat(v[:, 1:4], q_xyzw)
            vel = bg = ba = None
            if v.shape[1] >= 17:
                vel, bg, ba = v[:, 8:11].copy(), v[:, 11:14].copy(), v[:, 14:17].copy()
        elif (d / "groundtruth_tum.txt").is_file():
            from ..trajectory_io import read_tum

            traj = read_tum(d / "groundtruth_tum.txt")
            t, T_wS, vel, bg, ba = traj.t, traj.T, None, None, None
        else:
            return
        # pose of the GT sensor S -> pose of the body (IMU) frame
        T_wb = T_wS @ inv_T(T_BS) @ self._T_B_imu
        self.ground_truth = Trajectory(t, T_wb, vel, bg, ba)

    # ---------------------------------------------------------------- frames
    def _read_image(self, path: Path, grey: bool = True, flags: int | None = None) -> np.ndarray:
        if flags is None:
            flags = cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_UNCHANGED
        img = cv2.imread(str(path), flags)
        if img is None:
            raise DataError("cannot read or decode image (missing, truncated or corrupt)", path)
        return img

    def frame(self, index: int) -> Frame:
        if not self.cameras:
            raise DataError("this sequence has no camera images", self.root)
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range 0..{len(self) - 1}")
        images = {}
        for cam in self.cameras:
            path = self._paths[cam.name][index]
            img = self._read_image(path)
            if img.shape[:2] != self._raw_size[cam.name][::-1]:
                raise DataError(f"image is {img.shape[1]}x{img.shape[0]}, sensor.yaml says "
                                f"{self._raw_size[cam.name][0]}x{self._raw_size[cam.name][1]}", path)
            m = self._maps.get(cam.name)
            if m is not None:
                img = cv2.remap(img, m[0], m[1], cv2.INTER_LINEAR)
            if img.shape[1] != cam.width or img.shape[0] != cam.height:
                img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
            images[cam.name] = img
        depth = None
        if self._depth_paths is not None and self._depth_paths[index] is not None:
            raw = self._read_image(self._depth_paths[index], flags=cv2.IMREAD_UNCHANGED)
            if raw.dtype != np.uint16 or raw.ndim != 2:
                raise DataError("depth image must be single-channel 16-bit", self._depth_paths[index])
            depth = raw.astype(np.float32) / self._depth_scale
            if depth.shape != (self.camera.height, self.camera.width):
                depth = cv2.resize(depth, (self.camera.width, self.camera.height),
                                   interpolation=cv2.INTER_NEAREST)
        return Frame(index, float(self.frame_times[index]), images, depth)
