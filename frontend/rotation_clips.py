"""Pure-rotation clips from real (or rendered) images: the network's flow on real pixels, with exact truth.

A camera that only rotates sees every scene point move by the homography ``K R K^-1`` whatever its depth,
so a clip whose views are the source images re-projected into rotated virtual cameras has exact
ground-truth flow and poses without any depth. With the consecutive frames of a recording whose camera
stands still (the EuRoC V1_01 excerpt we ship: the MAV on the ground) each view keeps its own real sensor
noise and exposure. The same rotations applied to views rendered by our generator give the synthetic side
of the comparison (paired: clip k draws the same rotation for both).

The virtual camera is narrower than the source (``hfov_deg``) so the rotated views stay inside the source
image; it is resampled at twice its size and then area-averaged, the same for real and rendered sources.

Frames: world = the source camera; the virtual view i is ``R_vs_i`` (virtual-from-source) away from it and
at the same centre, so ``T_wc_i = [R_vs_i^T | 0]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dvi_common.errors import DataError
from dvi_common.geometry import make_T

from .brightness import apply_gain, brightness_gain
from .train.data import ClipTensors, make_clip_tensors

VIRTUAL_HFOV_DEG = 52.0  # the virtual camera's horizontal field of view (the EuRoC / our source: 79 deg)
SUPERSAMPLE = 2  # virtual views are resampled at this multiple of their size, then area-averaged
ROLL_SHARE = 0.3  # the rotation axis' optical-axis component is damped by this (cameras roll less)
FLOW_FIT_ROUNDS = 3  # rescalings of the step angle towards the target mean flow
SHRINK = 0.8  # step angle factor while a view would leave the source image
MAX_SHRINKS = 30
STATIC_TRANSLATION_MAX_M = 0.005  # consecutive-frame sources: the camera may move this much over a clip ...
STATIC_ROTATION_MAX_DEG = 0.25  # ... and turn this much, else it does not stand still
GRID_STRIDE = 8  # full-resolution pixels per grid pixel of the network
UNIT_DEPTH_M = 1.0  # any depth: with no translation the induced flow does not depend on it
RENDER_FLIGHT_S = 4.0  # rendered sources: the flight drawn for the pose (its midpoint)


@dataclass
class SourceCamera:
    """The camera of the source images: (3,3) K, rad-tan ``distortion`` (4|5,), size in pixels."""

    K: np.ndarray
    distortion: np.ndarray
    width: int
    height: int


@dataclass
class RotationClip:
    """A clip's tensors with what drew it: the per-step rotation (deg) and the views' mean consecutive
    flow (px at the clip size)."""

    tensors: ClipTensors
    step_deg: float
    mean_flow_px: float


def virtual_intrinsics(width: int, height: int, hfov_deg: float = VIRTUAL_HFOV_DEG) -> np.ndarray:
    """(3,3) K of a square-pixelled virtual camera of ``width x height`` with the given horizontal FOV."""
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def _rotvec_to_R(w: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(w, dtype=np.float64).reshape(3, 1))
    return R


def mean_rotation_flow(K: np.ndarray, R: np.ndarray, width: int, height: int, stride: int = GRID_STRIDE) -> float:
    """Mean displacement (px) of every ``stride``-th pixel under the rotation homography ``K R K^-1``."""
    v, u = np.mgrid[0:height:stride, 0:width:stride]
    x = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    y = K @ R @ np.linalg.inv(K) @ x
    y = y[:2] / y[2]
    return float(np.linalg.norm(y - x[:2], axis=0).mean())


def view_maps(src: SourceCamera, R_vs: np.ndarray, K_v: np.ndarray, width: int, height: int):
    """OpenCV remap tables (two (H,W) float32) of the virtual view ``R_vs`` (virtual-from-source rotation)
    with intrinsics ``K_v`` at ``width x height``, through the source's distortion."""
    return cv2.initUndistortRectifyMap(src.K, src.distortion, R_vs, K_v, (width, height), cv2.CV_32FC1)


def _inside(src: SourceCamera, maps) -> bool:
    mx, my = maps
    return bool(mx.min() >= 0 and my.min() >= 0 and mx.max() <= src.width - 1 and my.max() <= src.height - 1)


def _supersampled(K_v: np.ndarray) -> np.ndarray:
    """K of the same virtual camera at SUPERSAMPLE times the size (pixel-centre convention)."""
    K = K_v.copy()
    K[:2, :2] *= SUPERSAMPLE
    K[:2, 2] = (K_v[:2, 2] + 0.5) * SUPERSAMPLE - 0.5
    return K


def draw_rotations(rng: np.random.Generator, n: int, src: SourceCamera, K_v: np.ndarray, width: int,
                   height: int, target_px: float) -> tuple[list[np.ndarray], float]:
    """``n`` virtual-from-source rotations turning about one random axis in equal steps, centred on the
    source view, each step moving the view's pixels ``target_px`` in the mean; the step shrinks while any
    view would leave the source image. Returns the rotations and the step angle (rad)."""
    a = rng.standard_normal(3)
    a[2] *= ROLL_SHARE
    axis = a / np.linalg.norm(a)
    step = target_px / K_v[0, 0]
    for _ in range(FLOW_FIT_ROUNDS):  # the flow of a small rotation is nearly linear in its angle
        step *= target_px / max(mean_rotation_flow(K_v, _rotvec_to_R(axis * step), width, height), 1e-9)
    for _ in range(MAX_SHRINKS):
        Rs = [_rotvec_to_R(axis * step * (k - (n - 1) / 2)) for k in range(n)]
        if all(_inside(src, view_maps(src, R, K_v, width, height)) for R in (Rs[0], Rs[-1])):
            return Rs, step
        step *= SHRINK
    raise DataError(f"the virtual camera ({width}x{height}, f {K_v[0, 0]:.0f} px) does not fit inside the "
                    "source image: use a narrower field of view")


def warp_view(image: np.ndarray, src: SourceCamera, R_vs: np.ndarray, K_v: np.ndarray, width: int,
              height: int) -> np.ndarray:
    """The virtual view (H,W) float32 in [0,1] of a grey uint8 source image (src.height, src.width)."""
    mx, my = view_maps(src, R_vs, _supersampled(K_v), SUPERSAMPLE * width, SUPERSAMPLE * height)
    big = cv2.remap(image.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA) / 255.0


def rotation_clip(images: list[np.ndarray], src: SourceCamera, rng: np.random.Generator, width: int,
                  height: int, target_px: float, hfov_deg: float = VIRTUAL_HFOV_DEG, n_fixed: int = 2,
                  edge_radius: int = 2) -> RotationClip:
    """A clip of ``len(images)`` virtual views (view i from source image i) with exact poses and flow.

    Args:
        images: grey uint8 source images (src.height, src.width), one per view, taken from one pose.
        target_px: mean flow (px at ``width x height``) between consecutive views.
    """
    if any(im.shape != (src.height, src.width) for im in images):
        raise DataError(f"source images must be {src.width}x{src.height} grey")
    K_v = virtual_intrinsics(width, height, hfov_deg)
    Rs, step = draw_rotations(rng, len(images), src, K_v, width, height, target_px)
    views = np.stack([warp_view(im, src, R, K_v, width, height) for im, R in zip(images, Rs)])
    T_wc = make_T(np.stack([R.T for R in Rs]), np.zeros((len(Rs), 3)))
    depths = np.full((len(Rs), height, width), UNIT_DEPTH_M, dtype=np.float32)
    ct = make_clip_tensors(views, T_wc, K_v, depths, n_fixed, edge_radius)
    flow = float(np.mean([mean_rotation_flow(K_v, Rs[k + 1] @ Rs[k].T, width, height) for k in range(len(Rs) - 1)]))
    return RotationClip(ct, float(np.degrees(step)), flow)


def recorded_sources(path: str, n_clips: int, n_frames: int, frame_step: int, single_frame: bool = False):
    """Source images of a recording (raw cam0, with its calibration) for ``n_clips`` clips, evenly spaced.

    Each clip takes ``n_frames`` frames ``frame_step`` apart (their own sensor noise), which needs a camera
    standing still, shown by the ground truth: a clip whose camera moves more than STATIC_TRANSLATION_MAX_M or
    turns more than STATIC_ROTATION_MAX_DEG, or lies outside the ground truth, is refused (DataError), and so
    is a recording without ground truth. The motion left under those limits is not modelled: on the shipped
    excerpt it reads up to 0.17 deg, which may be the ground truth's own noise (a MAV on the ground); one
    frame for every view, which has no motion at all, scores the same (README). ``single_frame`` uses the clip's first
    frame for every view instead (any recording; the views then share one noise pattern, which is easier).
    Returns (SourceCamera, list of image lists, list of (translation m, rotation deg) motions or None).
    """
    from dvi_common.data.euroc import EurocOptions, EurocSequence
    from dvi_common.geometry import interpolate_poses

    if frame_step < 1:
        raise DataError(f"frame step must be at least 1, got {frame_step}", path)
    seq = EurocSequence(path, EurocOptions(stereo=False, undistort=False))
    if not seq.cameras:
        raise DataError("no camera images", path)
    cam = seq.cameras[0]
    src = SourceCamera(cam.K, np.asarray(cam.distortion, dtype=np.float64), cam.width, cam.height)
    span = 0 if single_frame else (n_frames - 1) * frame_step
    if len(seq) <= span:
        raise DataError(f"{len(seq)} frames; a clip needs {span + 1}", path)
    starts = np.linspace(0, len(seq) - 1 - span, min(n_clips, len(seq) - span)).astype(int)
    gt = seq.ground_truth
    if gt is None and not single_frame:
        raise DataError("no ground truth to check that the camera stands still over a clip's frames: use "
                        "--single-frame", path)
    sources, motions = [], []
    for st in starts:
        idx = np.full(n_frames, st) if single_frame else st + np.arange(n_frames) * frame_step
        motion = None
        if not single_frame:
            t = seq.frame_times[idx]
            if t[0] < gt.t[0] or t[-1] > gt.t[-1]:
                raise DataError(f"frames {idx[0]}-{idx[-1]} lie outside the ground truth's time span, so nothing "
                                "shows the camera standing still there: use --single-frame", path)
            T = interpolate_poses(t, gt.t, gt.T)
            rel = np.linalg.inv(T[0]) @ T
            dt = float(np.linalg.norm(rel[:, :3, 3], axis=1).max())
            ang = float(np.degrees(max(np.linalg.norm(cv2.Rodrigues(r[:3, :3])[0]) for r in rel)))
            if dt > STATIC_TRANSLATION_MAX_M or ang > STATIC_ROTATION_MAX_DEG:
                raise DataError(f"the camera moves {dt * 1000:.1f} mm / {ang:.2f} deg over frames {idx[0]}-{idx[-1]}"
                                " (consecutive-frame sources need it standing still): use --single-frame", path)
            motion = (dt, ang)
        sources.append([seq.frame(int(i)).images[cam.name] for i in idx])
        motions.append(motion)
    return src, sources, motions


def rendered_sources(n_clips: int, n_frames: int, seed0: int, width: int = 752, height: int = 480):
    """Source images rendered by our generator, one held-out world per clip (seeds from ``seed0``): every
    view from the same pose (a flight's midpoint) with its own sensor noise, at EuRoC's size and focal
    length ratio. Returns (SourceCamera, list of image lists)."""
    from dvi_common.synth.generator import START_TIME_NS, SynthConfig, SyntheticWorld

    sources, src = [], None
    for k in range(n_clips):
        world = SyntheticWorld(SynthConfig(seed=seed0 + k, width=width, height=height, duration=RENDER_FLIGHT_S))
        t = START_TIME_NS * 1e-9 + RENDER_FLIGHT_S / 2
        sources.append([world.render_frame(j, t)[0][0] for j in range(n_frames)])
        src = src or SourceCamera(world.cameras[0].K, np.zeros(4), width, height)
    return src, sources



ROTATION_FLOW_GRID_PX = (1.0, 3.0)  # mean consecutive flow drawn per clip (grid px): inside training's 1-4


def rotation_clips(source: str, n_clips: int, width: int, height: int, seed: int = 0,
                   flow_range: tuple[float, float] = ROTATION_FLOW_GRID_PX, n_frames: int = 7,
                   frame_step: int = 2, single_frame: bool = False, hfov_deg: float = VIRTUAL_HFOV_DEG,
                   n_fixed: int = 2, edge_radius: int = 2, synthetic_seed0: int | None = None,
                   gain_band: tuple[float, float] | None = None):
    """Pure-rotation clips from a recording (EuRoC ASL folder) or, with ``source == "synthetic"``, from
    views rendered in held-out worlds (seeds from ``synthetic_seed0``). Clip k's rotation and target flow
    come from ``default_rng([seed, k])`` whatever the source, so two sources' clips pair up. ``gain_band``:
    the views scaled by one gain per sequence that brings its first source image's mean brightness into the
    band, as a learned run fixes it (:mod:`frontend.brightness`): one for a recording, one per rendered world;
    None: as the source delivers them.

    Returns (list of RotationClip, per-clip source motions (translation m, rotation deg) or None)."""
    lo, hi = flow_range
    if not 0 < lo <= hi:
        raise ValueError(f"flow range wants 0 < low <= high (grid px), got {flow_range}")
    if source == "synthetic":
        from .train.data import HELD_OUT_SEED_START

        src, sources = rendered_sources(n_clips, n_frames, HELD_OUT_SEED_START if synthetic_seed0 is None
                                        else synthetic_seed0)
        motions = [None] * len(sources)
    else:
        src, sources, motions = recorded_sources(source, n_clips, n_frames, frame_step, single_frame)
    # one gain per sequence, from its first image: each rendered world is one, a recording is one
    firsts = [images[0] for images in sources] if source == "synthetic" else sources[0][:1]
    gains = [brightness_gain(float(im.mean()) / 255.0, gain_band) for im in firsts]
    gains = gains if source == "synthetic" else gains * len(sources)
    clips = []
    for k, images in enumerate(sources):
        rng = np.random.default_rng([seed, k])
        target = float(rng.uniform(lo, hi)) * GRID_STRIDE
        rc = rotation_clip(images, src, rng, width, height, target, hfov_deg, n_fixed, edge_radius)
        rc.tensors.images = rc.tensors.images.new_tensor(apply_gain(rc.tensors.images.numpy(), gains[k]))
        clips.append(rc)
    return clips, motions
