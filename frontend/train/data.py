"""Training / evaluation clips as tensors: synthetic (default) or any dataset with poses and depth.

Seeds: training clip k of a run uses world seed ``base_seed + k`` (so resuming at step k reproduces the
data stream exactly); held-out evaluation uses seeds from ``HELD_OUT_SEED_START`` on, never trained on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dvi_common.synth.generator import CLIP_MEAN_FLOW_GRID_PX, random_clip

from .. import lie_torch as lie
from ..clip_solver import DISP_INIT, clip_edges, grid_intrinsics, grid_inverse_depth
from ..net.model import ENCODER_STRIDE
from ..projective import projective_transform
from .vision_fault import VISION_FAULT_SEED_OFFSET, with_vision_fault

HELD_OUT_SEED_START = 10_000_000
VALIDATION_SEED_START = 5_000_000
"""Seeds for choosing between checkpoints of a run (``eval-clips --split validation``): like the held-out
ones never trained on (a run's clip seeds stay far below), and kept apart so the reported numbers are not
the ones a choice was made on."""
BIAS_PRIOR_GYRO = 0.01  # rad/s: prior std of the biases in visual-inertial clips (calibrated IMU)
BIAS_PRIOR_ACCEL = 0.1  # m/s^2
TRAIN_SEED_START = 0
IMU_FAULT_SEED_OFFSET = 1 << 42  # the IMU-fault draw's generator seed = clip seed + this (clip seeds stay far below)
IMU_FAULT_GYRO = (0.05, 0.2)  # rad/s: the faulty pair's gyro offset magnitude, drawn uniformly
IMU_FAULT_ACCEL = (0.5, 2.0)  # m/s^2: its accelerometer offset magnitude
"""A transient IMU fault (a vibration burst, a saturated or glitched stretch of samples): a constant offset, in
a random direction, on every sample of one consecutive-frame pair of a clip. Large against the noise over a
pair (a 0.05 s pair's preintegrated rotation noise is about 4e-5 rad), small against the motion, so the
fault shows only as a disagreement between the IMU and the images: the case a learned w^u is for."""


@dataclass
class ClipTensors:
    """A clip ready for :func:`frontend.clip_solver.run_clip`.

    images (N,1,H,W); intr (4,) full-res; G_gt (N,4,4) camera-from-world with G_gt[0] = I;
    disps_gt (N,h,w) or None; G0, disps0 initial values; ii, jj edges; coords_gt, valid_gt (E,h,w,2 / E,h,w)
    ground-truth induced correspondences (None without depth).
    """

    images: torch.Tensor
    intr: torch.Tensor
    G_gt: torch.Tensor
    disps_gt: torch.Tensor | None
    G0: torch.Tensor
    disps0: torch.Tensor
    ii: torch.Tensor
    jj: torch.Tensor
    coords_gt: torch.Tensor | None
    valid_gt: torch.Tensor | None
    imu: "ImuTerms | None" = None
    vel_gt: torch.Tensor | None = None
    vel0: torch.Tensor | None = None
    imu_fault_pair: int | None = None  # the pair k -> k+1 whose IMU samples carry an injected fault, if any
    vision_fault_frame: int | None = None  # the frame whose image carries an injected defect, if any
    vision_fault_mode: str | None = None  # its defect (frontend.train.vision_fault.VISION_FAULT_MODES)

    def to(self, device) -> "ClipTensors":
        """A copy with every tensor (IMU terms included) on ``device``."""
        from dataclasses import fields, replace

        moved = {f.name: getattr(self, f.name).to(device) for f in fields(self)
                 if isinstance(getattr(self, f.name), torch.Tensor)}
        if self.imu is not None:
            moved["imu"] = self.imu.to(device)
        return replace(self, **moved)


def make_clip_tensors(images: np.ndarray, T_wc: np.ndarray, K: np.ndarray, depths: np.ndarray | None,
                      n_fixed: int = 2, edge_radius: int = 2, dtype=torch.float32) -> ClipTensors:
    """Build tensors from numpy clip data: images (N,H,W) [0,1], T_wc (N,4,4), K (3,3), depths (N,H,W)."""
    n = len(images)
    img = torch.as_tensor(images, dtype=dtype)[:, None]
    intr = torch.tensor([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dtype=dtype)
    T_wc = torch.as_tensor(T_wc, dtype=torch.float64)
    G_gt = (lie.inv(T_wc) @ T_wc[0]).to(dtype)  # world = first camera
    ii, jj = clip_edges(n, edge_radius)
    h, w = images.shape[1] // ENCODER_STRIDE, images.shape[2] // ENCODER_STRIDE
    G0 = G_gt.clone()
    G0[n_fixed:] = G_gt[n_fixed - 1]
    disps0 = torch.full((n, h, w), DISP_INIT, dtype=dtype)
    disps_gt = coords_gt = valid_gt = None
    if depths is not None:
        disps_gt = grid_inverse_depth(torch.as_tensor(depths, dtype=dtype))
        coords_gt, valid_gt = projective_transform(G_gt, disps_gt, grid_intrinsics(intr), ii, jj)
        inb = ((coords_gt[..., 0] >= 0) & (coords_gt[..., 0] <= w - 1) & (coords_gt[..., 1] >= 0)
               & (coords_gt[..., 1] <= h - 1)).to(dtype)
        valid_gt = valid_gt * inb * (disps_gt[ii] > 0).to(dtype)
    return ClipTensors(img, intr, G_gt, disps_gt, G0, disps0, ii, jj, coords_gt, valid_gt)


def add_imu_terms(ct: ClipTensors, times: np.ndarray, T_wc0: np.ndarray, T_bc: np.ndarray, imu,
                  noise, velocities_w: np.ndarray | None, gravity_w: np.ndarray,
                  bias0: np.ndarray | None = None) -> ClipTensors:
    """Attach preintegrated IMU between consecutive frames, expressed in the clip frame (= first camera).

    ``velocities_w`` (N,3) world-frame GT velocities (stage 3 uses the first one to initialise, as
    "ground-truth first pose and motion"); ``gravity_w`` (3,) gravity in the dataset world frame;
    ``bias0`` (6,) ``[gyro, accel]`` a known bias at the clip start (a dataset's ground truth): the
    preintegration, the biases' start and their prior's mean, instead of zero (a calibrated IMU).
    """
    b0 = np.zeros(6) if bias0 is None else np.asarray(bias0, dtype=np.float64)
    from ..dba import ImuTerms
    from ..imu_torch import preintegrate

    R_c0w = T_wc0[:3, :3].T  # clip frame from world
    deltas = [preintegrate(imu.t, imu.gyro, imu.accel, float(times[k]), float(times[k + 1]), b0,
                           noise.gyro_noise_density, noise.accel_noise_density, noise.gyro_random_walk,
                           noise.accel_random_walk) for k in range(len(times) - 1)]
    f64 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    ct.imu = ImuTerms(deltas, f64(T_bc), f64(R_c0w @ gravity_w), torch.ones(len(deltas)),
                      f64([BIAS_PRIOR_GYRO] * 3 + [BIAS_PRIOR_ACCEL] * 3), None if bias0 is None else f64(b0))
    if velocities_w is not None:
        v = f64(velocities_w @ R_c0w.T)
        ct.vel_gt = v
        ct.vel0 = v[:1].expand_as(v).clone()
    return ct


def with_imu_fault(imu, times: np.ndarray, rng: np.random.Generator):
    """(a copy of ``imu`` with a fault on one random pair of consecutive frame ``times``, that pair's index k).

    Every sample the pair integrates gets the same gyro and accelerometer offset, each in a random
    direction with a magnitude drawn from ``IMU_FAULT_GYRO`` / ``IMU_FAULT_ACCEL``. ``imu`` is left as it is."""
    from dataclasses import replace

    k = int(rng.integers(len(times) - 1))
    # the samples that pair k integrates (a sample holds until the next one, frontend.imu_torch.preintegrate):
    # from the last one at or before times[k] up to, not including, times[k+1]
    before = imu.t[imu.t <= times[k]]
    start = before[-1] if len(before) else -np.inf
    inside = (imu.t >= start) & (imu.t < times[k + 1])

    def offset(bounds):
        d = rng.normal(size=3)
        return rng.uniform(*bounds) * d / np.linalg.norm(d)

    gyro, accel = imu.gyro.copy(), imu.accel.copy()
    gyro[inside] += offset(IMU_FAULT_GYRO)
    accel[inside] += offset(IMU_FAULT_ACCEL)
    return replace(imu, gyro=gyro, accel=accel), k


def synthetic_clip(seed: int, width: int, height: int, n_frames: int = 7, edge_radius: int = 2,
                   n_fixed: int = 2, with_imu: bool = False,
                   flow_range: tuple[float, float] = CLIP_MEAN_FLOW_GRID_PX, variety: str = "standard",
                   brightness_range: tuple[float, float] | None = None, imu_fault: float = 0.0,
                   vision_fault: float = 0.0) -> ClipTensors:
    """A synthetic clip from world ``seed`` of the family ``variety`` (with IMU terms for visual-inertial
    stages if asked), its frames spaced for a mean consecutive flow drawn from ``flow_range`` (grid px) and
    its exposure set for a mean brightness drawn from ``brightness_range`` (None: as rendered;
    :func:`random_clip`). ``imu_fault`` in [0, 1]: the probability that one pair's IMU samples carry a fault
    (:func:`with_imu_fault`, drawn from the seed: the same seed gives the same fault). ``vision_fault`` in
    [0, 1]: the probability that one free frame's image carries a defect (blur, under- or over-exposure;
    :func:`frontend.train.vision_fault.with_vision_fault`, also drawn from the seed)."""
    for name, p in (("imu_fault", imu_fault), ("vision_fault", vision_fault)):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"{name} is a probability in [0, 1], got {p}")
    c = random_clip(seed, n_frames=n_frames, width=width, height=height, flow_range=flow_range, variety=variety,
                    brightness_range=brightness_range)
    images, fault_frame, fault_mode = c.images, None, None
    if vision_fault > 0:
        rng = np.random.default_rng(seed + VISION_FAULT_SEED_OFFSET)
        if rng.random() < vision_fault:
            images, fault_frame, fault_mode = with_vision_fault(c.images, n_fixed, rng)
    ct = make_clip_tensors(images, c.T_wc, c.K, c.depths, n_fixed, edge_radius)
    ct.vision_fault_frame, ct.vision_fault_mode = fault_frame, fault_mode
    if with_imu:
        from dvi_common.data.types import EUROC_IMU_NOISE
        from dvi_common.synth.imu import GRAVITY_W

        imu = c.imu
        if imu_fault > 0:
            rng = np.random.default_rng(seed + IMU_FAULT_SEED_OFFSET)
            if rng.random() < imu_fault:
                imu, ct.imu_fault_pair = with_imu_fault(imu, c.times, rng)
        add_imu_terms(ct, c.times, c.T_wc[0], c.T_bc, imu, EUROC_IMU_NOISE, c.velocities, GRAVITY_W)
    return ct
