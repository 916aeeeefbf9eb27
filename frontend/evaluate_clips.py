"""Clip evaluation: network + DBA mirror on evenly spaced 7-frame clips with ground-truth poses.

Sources: ``synthetic`` (held-out generator seeds, never trained on) or any dataset folder we read
(EuRoC ASL, TartanAir, TUM RGB-D, ours). The first two poses are fixed to ground truth (gauge and metric
scale), the rest initialised as in training; reported errors are for the free frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dvi_common.geometry import GRAVITY_MAGNITUDE, interpolate_poses

from .brightness import BRIGHTNESS_MODES, RENDERED_BRIGHTNESS_BAND, apply_gain, brightness_gain, trained_brightness_band
from .clip_solver import run_clip
from .dba import FM_BASIN_PX, DbaSettings
from .lie_torch import so3_exp, so3_log
from .net.model import ENCODER_STRIDE
from .projective import coords_grid
from .train.data import HELD_OUT_SEED_START, ClipTensors, add_imu_terms, make_clip_tensors, synthetic_clip
from .train.losses import camera_centre_errors, flow_epe, free_pose_translation_error

DEFAULT_FRAME_STEP = 2


@dataclass
class ClipEvalSettings:
    clips: int = 8
    frames: int = 7
    iters: int = 15
    width: int = 160
    height: int = 96
    edge_radius: int = 2
    n_fixed: int = 2
    frame_step: int = DEFAULT_FRAME_STEP
    fm_mode: str = "off"
    fm_base: float = 1.0
    fm_gate_px: float = FM_BASIN_PX
    imu_mode: str = "off"
    variety: str = "standard"  # synthetic clips: the world family (dvi_common.synth.generator.WORLD_VARIETIES)
    imu_fault: float = 0.0  # synthetic visual-inertial clips: probability of a faulty IMU pair (frontend.train.data.with_imu_fault)
    vision_fault: float = 0.0  # synthetic clips: probability of a degraded free frame (frontend.train.vision_fault)
    imu_bias: str = "auto"  # dataset IMU clips: auto | estimate | zero (IMU_BIAS_MODES)
    brightness: str = "auto"  # dataset clips: auto (each clip's first frame into brightness_band) | off
    brightness_band: tuple[float, float] | None = RENDERED_BRIGHTNESS_BAND  # the network's (settings_for_checkpoint)

    @property
    def gain_band(self) -> tuple[float, float] | None:
        """The band dataset clips are brought into, or None (``brightness`` off)."""
        if self.brightness not in BRIGHTNESS_MODES:
            raise ValueError(f"brightness must be one of {BRIGHTNESS_MODES}, got {self.brightness!r}")
        return self.brightness_band if self.brightness == "auto" else None  # None also for a data-trained net

    @property
    def with_imu(self) -> bool:
        return self.imu_mode != "off"

    @property
    def fixed_poses(self) -> int:
        """Visual-only clips fix two poses (gauge + scale); visual-inertial ones one (IMU gives scale)."""
        return 1 if self.with_imu else self.n_fixed


def settings_for_checkpoint(ck: dict, **values) -> ClipEvalSettings:
    """Settings from ``values``, at the clip size and graph radius the checkpoint ``ck`` trained with."""
    s = ClipEvalSettings(**values)
    tc = ck.get("train_config", {})
    for key in ("width", "height", "edge_radius"):
        setattr(s, key, tc.get(key, getattr(s, key)))
    s.brightness_band = trained_brightness_band(tc)
    return s


def dataset_clips(path: str, s: ClipEvalSettings) -> list[ClipTensors]:
    """Evenly spaced clips of a dataset folder, resized to the evaluation resolution (mono, first camera)."""
    from dvi_common.data.open import open_sequence
    from dvi_common.errors import DataError

    seq = open_sequence(path, stereo=False, resolution=(s.width, s.height))
    ok = frames_with_ground_truth(seq, path)
    span = (s.frames - 1) * s.frame_step
    if len(ok) <= span:
        raise DataError(f"only {len(ok)} frames inside the ground-truth time range; a clip needs {span + 1}", path)
    starts = np.linspace(ok[0], ok[-1] - span, min(s.clips, len(ok) - span)).astype(int)
    bias_at = clip_bias_source(seq, s.imu_bias) if s.with_imu else None
    # one gain for the sequence, from its first frame, as a learned run fixes it
    gain = brightness_gain(float(seq.frame(int(ok[0])).images[seq.camera.name].mean()) / 255.0, s.gain_band)
    return [sequence_clip(seq, st + np.arange(s.frames) * s.frame_step, s.fixed_poses, s.edge_radius, s.with_imu,
                          path, bias_at, gain) for st in starts]


def frames_with_ground_truth(seq, path) -> np.ndarray:
    """Indices of the frames inside the ground-truth time range (DataError without ground truth)."""
    from dvi_common.errors import DataError

    gt = seq.ground_truth
    if gt is None:
        raise DataError("clips need ground-truth poses", path)
    return np.nonzero((seq.frame_times >= gt.t[0]) & (seq.frame_times <= gt.t[-1]))[0]


def sequence_clip(seq, idx: np.ndarray, n_fixed: int, edge_radius: int, with_imu: bool, path,
                  bias_at=None, gain: float = 1.0) -> ClipTensors:
    """The clip of frames ``idx`` of an open sequence (first camera): images, GT poses, depth when the
    dataset has it, and preintegrated IMU terms when ``with_imu``, at the bias ``bias_at(t)`` gives for the
    clip start (default: the ground truth's where it carries one, e.g. EuRoC; else zero). ``gain``: the
    images' brightness gain (:mod:`frontend.brightness`; :func:`dataset_clips` fixes one per sequence)."""
    from dvi_common.errors import DataError

    gt, cam = seq.ground_truth, seq.camera
    frames = [seq.frame(int(i)) for i in idx]
    imgs = np.stack([f.images[cam.name] for f in frames]).astype(np.float32) / 255.0
    imgs = apply_gain(imgs, gain)
    T_wb = interpolate_poses(seq.frame_times[idx], gt.t, gt.T)
    depth = None if any(f.depth is None for f in frames) else np.stack([f.depth for f in frames])
    T_wc = T_wb @ cam.T_bc
    ct = make_clip_tensors(imgs, T_wc, cam.K, depth, n_fixed, edge_radius)
    if with_imu:
        if seq.imu is None or seq.imu_noise is None:
            raise DataError("visual-inertial clips need IMU data and noise parameters", path)
        if gt.velocity is not None:
            vel = np.stack([np.interp(seq.frame_times[idx], gt.t, gt.velocity[:, a]) for a in range(3)], -1)
        else:  # central differences of the ground-truth positions
            dt = 0.01
            p1 = interpolate_poses(np.clip(seq.frame_times[idx] + dt, gt.t[0], gt.t[-1]), gt.t, gt.T)[:, :3, 3]
            p0 = interpolate_poses(np.clip(seq.frame_times[idx] - dt, gt.t[0], gt.t[-1]), gt.t, gt.T)[:, :3, 3]
            vel = (p1 - p0) / (2 * dt)
        add_imu_terms(ct, seq.frame_times[idx], T_wc[0], cam.T_bc, seq.imu, seq.imu_noise, vel,
                      np.array([0.0, 0.0, -GRAVITY_MAGNITUDE]),
                      (bias_at or (lambda t: ground_truth_bias(gt, t)))(float(seq.frame_times[idx[0]])))
    return ct


IMU_BIAS_MODES = ("auto", "estimate", "zero")
"""Where dataset clips take the IMU bias from: ``auto`` the ground truth's where it has one, else zero (a
calibrated IMU); ``estimate`` the same, but without one the gyro bias is estimated from the ground-truth
rotation (:func:`gyro_bias_from_rotation`; accelerometer bias zero); ``zero`` always zero."""
BIAS_WINDOW_S = 1.0  # gyro bias estimate: windows of this length
BIAS_PASSES = 3  # ... and relinearisations of its least-squares solve
# Noise densities handed to the preintegration when a sequence has none: the estimate only uses the
# preintegrated rotation and its bias Jacobian, never the covariance, so any positive values do.
BIAS_FIT_PLACEHOLDER_DENSITIES = (1e-3, 1e-2, 1e-5, 1e-4)  # gyro, accel noise; gyro, accel random walk


def gyro_bias_from_rotation(seq, window: float = BIAS_WINDOW_S, passes: int = BIAS_PASSES) -> np.ndarray:
    """Constant gyro bias (3,) rad/s of a sequence from its ground-truth rotation (body = IMU frame).

    Per window the gyro is preintegrated at the current estimate; the rotation misfit against the ground
    truth, ``Log(dR_gt^T dR)``, is linear in the bias through the preintegration's bias Jacobian ``J_Rg``, so
    every window gives three equations; a least-squares solve over all windows, relinearised ``passes``
    times, gives the bias."""
    from scipy.spatial.transform import Rotation

    from dvi_common.errors import DataError

    from .imu_torch import preintegrate

    if not window > 0:
        raise ValueError(f"gyro bias estimate: the window must be positive, got {window}")
    gt, imu, noise = seq.ground_truth, seq.imu, seq.imu_noise
    lo, hi = max(gt.t[0], imu.t[0]), min(gt.t[-1], imu.t[-1])
    starts = np.arange(lo, hi - window, window)
    if len(starts) == 0:
        raise DataError(f"no {window:g} s window with ground truth and IMU samples to estimate the gyro bias")
    R_gt = interpolate_poses(np.concatenate([starts, starts + window]), gt.t, gt.T)[:, :3, :3]
    b = np.zeros(3)
    dens = (noise.gyro_noise_density, noise.accel_noise_density, noise.gyro_random_walk, noise.accel_random_walk) \
        if noise is not None else BIAS_FIT_PLACEHOLDER_DENSITIES
    for _ in range(passes):
        rows, rhs = [], []
        for k, t0 in enumerate(starts):
            d = preintegrate(imu.t, imu.gyro, imu.accel, float(t0), float(t0 + window),
                             np.concatenate([b, np.zeros(3)]), *dens)
            rel_gt = R_gt[k].T @ R_gt[len(starts) + k]
            # dR(b + db) ~ dR(b) Exp(J_Rg db): the misfit r(db) = Log(rel_gt^T dR) + J_Rg db
            rows.append(d.J_Rg.numpy())
            rhs.append(-Rotation.from_matrix(rel_gt.T @ d.dR.numpy()).as_rotvec())
        db, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
        b = b + db
    return b


def clip_bias_source(seq, mode: str):
    """``bias(t)`` -> (6,) or None for the clips of ``seq`` under an IMU_BIAS_MODES ``mode``."""
    if mode not in IMU_BIAS_MODES:
        raise ValueError(f"imu bias mode must be one of {IMU_BIAS_MODES}, got {mode!r}")
    gt = seq.ground_truth
    if mode == "zero":
        return lambda t: None
    if mode == "estimate" and ground_truth_bias(gt, float(gt.t[0])) is None:
        b = np.concatenate([gyro_bias_from_rotation(seq), np.zeros(3)])
        return lambda t: b
    return lambda t: ground_truth_bias(gt, t)


def ground_truth_bias(gt, t: float) -> np.ndarray | None:
    """The ground truth's ``[gyro, accel]`` bias (6,) at time ``t`` (EuRoC ground truth carries it), or None
    where it has none (a replay's recorded IMU: unknown)."""
    if gt.gyro_bias is None or gt.accel_bias is None:
        return None
    b = np.array([np.interp(t, gt.t, col) for col in np.hstack([gt.gyro_bias, gt.accel_bias]).T])
    return b if np.isfinite(b).all() else None


def synthetic_clips(s: ClipEvalSettings, seed0: int = HELD_OUT_SEED_START) -> list[ClipTensors]:
    """Held-out synthetic clips (seeds from HELD_OUT_SEED_START, never used for training)."""
    return [synthetic_clip(seed0 + k, s.width, s.height, s.frames, s.edge_radius, s.fixed_poses, s.with_imu,
                           variety=s.variety, imu_fault=s.imu_fault if s.with_imu else 0.0,
                           vision_fault=s.vision_fault)
            for k in range(s.clips)]


def free_pose_rotation_error_deg(G: torch.Tensor, G_gt: torch.Tensor, n_fixed: int) -> float:
    """Mean rotation error (deg) of the free frames: the angle of ``R R_gt^T`` for camera-from-world
    poses G, G_gt (N,4,4)."""
    R = G[n_fixed:, :3, :3].double() @ G_gt[n_fixed:, :3, :3].double().transpose(-1, -2)
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    A = R - R.transpose(-1, -2)  # 2 sin(angle) [axis]_x: atan2 stays accurate for small angles, unlike arccos
    sin = torch.stack([A[:, 2, 1], A[:, 0, 2], A[:, 1, 0]], -1).norm(dim=-1) / 2
    return float(torch.rad2deg(torch.atan2(sin, cos)).mean())


def free_pose_rotation_scale_terms(G: torch.Tensor, G_gt: torch.Tensor, n_fixed: int) -> tuple[float, float]:
    """(sum of r_est . r_gt, sum of |r_gt|^2) over the free frames, with r the rotation vector (rad) from the
    first (fixed) frame to each, for camera-from-world poses G, G_gt (N,4,4).

    Their ratio, pooled over clips, is the estimated rotation's magnitude along the true axis as a fraction
    of the true one: 1 is unbiased, below 1 the system under-turns. A rotation error (the angle of
    ``R R_gt^T``) does not tell a shrunk rotation from a noisy one; this does, and a steady shrinkage is what a
    gyro bias estimate absorbs in a VIO (the heading then drifts with the turning).
    """
    rel = G[n_fixed:, :3, :3].double() @ G[:1, :3, :3].double().transpose(-1, -2)
    rel_gt = G_gt[n_fixed:, :3, :3].double() @ G_gt[:1, :3, :3].double().transpose(-1, -2)
    r, r_gt = so3_log(rel), so3_log(rel_gt)
    return float((r * r_gt).sum()), float((r_gt * r_gt).sum())


def scaled_turn(G: torch.Tensor, factor: float) -> torch.Tensor:
    """Camera-from-world poses G (N,4,4) whose rotation from the first frame is ``factor`` times as far about
    the same axis (``exp(factor log(R_k R_0^T)) R_0``), with every camera centre kept: a turn-scaled
    initialisation, e.g. to ask whether a solve ends where it started (``launch_scripts/bench_turn_anchor.py``)."""
    R, t = G[:, :3, :3], G[:, :3, 3]
    centres = -(R.transpose(-1, -2) @ t[..., None])[..., 0]
    R_new = so3_exp(factor * so3_log(R @ R[:1].transpose(-1, -2))) @ R[:1]
    out = G.clone()
    out[:, :3, :3] = R_new
    out[:, :3, 3] = -(R_new @ centres[..., None])[..., 0]
    return out


def pooled_ratio(terms: list[tuple[float, float]]) -> float | None:
    """sum(num) / sum(den) over (num, den) terms, e.g. :func:`free_pose_rotation_scale_terms`' (None if 0)."""
    den = sum(d for _, d in terms)
    return sum(n for n, _ in terms) / den if den > 0 else None


def median_ratio(terms: list[tuple[float, float]]) -> float | None:
    """The median of num / den over the terms with den > 0 (None without any)."""
    ratios = [n / d for n, d in terms if d > 0]
    return float(np.median(ratios)) if ratios else None


def pose_err_without_frame(G: torch.Tensor, G_gt: torch.Tensor, n_fixed: int, frame: int) -> float:
    """Mean camera-centre error (m) of the free frames other than ``frame`` (a degraded one), poses
    camera-from-world (N,4,4); nan when no other frame is free."""
    err = camera_centre_errors(G, G_gt)
    keep = [k for k in range(n_fixed, G.shape[0]) if k != frame]
    return float(err[keep].mean()) if keep else float("nan")


def evaluate_clips(model, clips: list[ClipTensors], s: ClipEvalSettings, device: str = "cpu") -> dict:
    """Mean (and median) pose / rotation / flow errors before and after ``s.iters`` iterations, the pose error after each
    iteration (``pose_err_per_iter``), and each clip's under ``per_clip``; flow EPE in full-res pixels (means
    are sensitive to a single diverging clip)."""
    from .device import resolve_device

    dev = resolve_device(device)
    model = model.to(dev)
    pe0, pe1, fe0, fe1, re0, re1, curves = [], [], [], [], [], [], []
    sc0, sc1, faulted, others = [], [], [], []
    with torch.no_grad():
        for c in clips:
            c = c.to(dev)
            res = run_clip(model, c.images, c.intr, c.G0, c.disps0, c.ii, c.jj, s.fixed_poses, s.iters,
                           fm_mode=s.fm_mode, fm_base=s.fm_base, imu=c.imu, imu_mode=s.imu_mode, vel0=c.vel0,
                           settings=DbaSettings(fm_gate_px=s.fm_gate_px))
            last = res.states[-1]
            pe0.append(float(free_pose_translation_error(c.G0, c.G_gt, s.fixed_poses)))
            curves.append([float(free_pose_translation_error(st.G, c.G_gt, s.fixed_poses)) for st in res.states])
            pe1.append(curves[-1][-1])
            re0.append(free_pose_rotation_error_deg(c.G0, c.G_gt, s.fixed_poses))
            re1.append(free_pose_rotation_error_deg(last.G, c.G_gt, s.fixed_poses))
            sc0.append(free_pose_rotation_scale_terms(c.G0, c.G_gt, s.fixed_poses))
            sc1.append(free_pose_rotation_scale_terms(last.G, c.G_gt, s.fixed_poses))
            if c.vision_fault_frame is not None:
                faulted.append(len(pe1) - 1)
                others.append(pose_err_without_frame(last.G, c.G_gt, s.fixed_poses, c.vision_fault_frame))
            if c.coords_gt is not None:
                h, w = c.coords_gt.shape[1:3]
                zero = coords_grid(h, w, c.coords_gt.dtype, dev).expand_as(c.coords_gt)  # zero flow: every point stays put
                fe0.append(float(flow_epe(zero, c.coords_gt, c.valid_gt)) * ENCODER_STRIDE)
                fe1.append(float(flow_epe(last.coords, c.coords_gt, c.valid_gt)) * ENCODER_STRIDE)
    out = {"clips": len(clips), "iters": s.iters, "fm_mode": s.fm_mode, "fm_gate_px": s.fm_gate_px,
           "imu_mode": s.imu_mode,
           "pose_err_init": float(np.mean(pe0)), "pose_err_final": float(np.mean(pe1)),
           "pose_err_init_median": float(np.median(pe0)), "pose_err_final_median": float(np.median(pe1)),
           "rot_err_init_deg": float(np.mean(re0)), "rot_err_final_deg": float(np.mean(re1)),
           "rot_err_final_median_deg": float(np.median(re1)),
           # signed: the turn's magnitude along the true axis, pooled over clips (1: unbiased, < 1: under-turns)
           "rot_scale_init": pooled_ratio(sc0), "rot_scale_final": pooled_ratio(sc1),
           "rot_scale_final_median": median_ratio(sc1),
           # the loop's convergence: mean / median over clips after each iteration
           "pose_err_per_iter": np.mean(curves, 0).round(5).tolist(),
           "pose_err_per_iter_median": np.median(curves, 0).round(5).tolist()}
    per_clip = [{"pose_err_init": a, "pose_err_final": b, "rot_err_init_deg": c, "rot_err_final_deg": d,
                 "rot_scale_final": n / den if den > 0 else None}
                for a, b, c, d, (n, den) in zip(pe0, pe1, re0, re1, sc1)]
    if faulted:  # a degraded frame's own pose may be lost: do its bad edges pull the other frames?
        out.update({"vision_faults": len(faulted), "pose_err_final_other_frames": float(np.mean(others)),
                    "pose_err_final_other_frames_median": float(np.median(others))})
        for k, e in zip(faulted, others):
            per_clip[k]["pose_err_final_other_frames"] = e
    if fe0:
        out.update({"flow_epe_init": float(np.mean(fe0)), "flow_epe_final": float(np.mean(fe1)),
                    "flow_epe_init_median": float(np.median(fe0)), "flow_epe_final_median": float(np.median(fe1))})
        for row, a, b in zip(per_clip, fe0, fe1):
            row.update(flow_epe_init=a, flow_epe_final=b)
    out["per_clip"] = per_clip
    return out
