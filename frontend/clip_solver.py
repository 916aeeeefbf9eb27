"""Network + DBA mirror iterations on a short clip (training and clip evaluation share this loop).

Gauge: the first ``n_fixed`` poses are held (fixed to ground truth in training). Free poses start at the
last fixed pose and inverse depths at a constant, as in training (DROID style).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, fields, is_dataclass, replace

import torch
import torch.nn.functional as F

from .dba import DbaSettings, appearance_maps, dba_step
from .net.model import ENCODER_STRIDE, DVINet
from .projective import coords_grid, projective_transform

DISP_INIT = 0.4
"""Initial inverse depth (1/m): about the middle of indoor depths (1-5 m)."""
FLOW_CLAMP = 64.0  # grid pixels; flow fed to the GRU is clamped like DROID
FM_MODES = ("off", "fixed", "schedule", "learned")
IMU_MODES = ("off", "fixed", "learned")


NET_DTYPES = {"off": None, "bf16": torch.bfloat16}
"""Training option ``autocast``: the precision of the network's own layers (the correlation volume, the DBA
mirror and the losses always stay in the input's precision). ``auto`` (see :func:`resolve_net_dtype`) picks
bf16 where the hardware runs it natively."""


def resolve_net_dtype(mode: str, device: torch.device) -> torch.dtype | None:
    """``off`` | ``bf16`` | ``auto`` (bf16 on a CUDA device or a CPU with native bf16 kernels, else off)."""
    if mode == "auto":
        if device.type == "cuda":
            return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
        probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)  # private: absent in some builds
        return torch.bfloat16 if probe is not None and probe() else None
    if mode not in NET_DTYPES:
        raise ValueError(f"autocast must be auto or one of {sorted(NET_DTYPES)}, not {mode!r}")
    return NET_DTYPES[mode]


def use_fast_layout(model: torch.nn.Module, device: torch.device, dtype: torch.dtype | None) -> torch.nn.Module:
    """``model`` (in place) with its weights in channels-last memory layout where that is faster: on a CPU
    under bf16 autocast, where oneDNN's convolutions otherwise reorder every input and weight (the default
    model's training step 10-17 % faster on 2 cores in alternating runs, ``logs/bench_train_step_layout.json``;
    float32 is level, so it stays as it is). The same values either way; only the strides change."""
    if device.type == "cpu" and dtype is not None:
        model.to(memory_format=torch.channels_last)
    return model


def net_precision(device: torch.device, dtype: torch.dtype | None):
    """Autocast context for the network's layers (``dtype`` None: full precision, a no-op)."""
    return torch.autocast(device.type, dtype=dtype) if dtype is not None else contextlib.nullcontext()


def _as(dtype: torch.dtype, x):
    """Tensors (or tuples of them, or an :class:`Encoded`) cast to ``dtype``; other values unchanged."""
    if torch.is_tensor(x):
        return x.to(dtype)
    if isinstance(x, tuple):
        return tuple(_as(dtype, v) for v in x)
    if is_dataclass(x):
        return type(x)(**{f.name: _as(dtype, getattr(x, f.name)) for f in fields(x)})
    return x


def in_precision(net_dtype: torch.dtype | None, out_dtype: torch.dtype, fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` (a network call) under :func:`net_precision`, its outputs cast to ``out_dtype``."""
    if net_dtype is None:
        return fn(*args, **kwargs)
    with net_precision(args[0].device, net_dtype):
        return _as(out_dtype, fn(*args, **kwargs))


class NetInPrecision:
    """A network with :class:`frontend.net.model.DVINet`'s inference interface (``cfg``, ``encode``,
    ``correlation``, ``update``) whose layers run under autocast ``dtype``; every output is float32 again,
    so the frontend, the correlation volume and the solvers see what a float32 network gives them."""

    def __init__(self, model, dtype: torch.dtype):
        self.model, self.dtype, self.cfg = model, dtype, model.cfg
        param = next(model.parameters(), None)
        if param is not None:
            use_fast_layout(model, param.device, dtype)
        self.update = _UpdateInPrecision(model.update, dtype)

    def encode(self, images: torch.Tensor, appearance: bool = True):
        """The encoders on images (N,1,H,W) under autocast; an :class:`frontend.net.model.Encoded` in float32."""
        return in_precision(self.dtype, images.dtype, self.model.encode, images, appearance=appearance)

    def correlation(self, enc, ii: torch.Tensor, jj: torch.Tensor):
        """The correlation pyramid of edges (ii -> jj), from the float32 features (no layers, no autocast)."""
        return self.model.correlation(enc, ii, jj)


class _UpdateInPrecision:
    """The update operator's call interface (``static_terms``, ``__call__``) under autocast, outputs float32."""

    def __init__(self, update, dtype: torch.dtype):
        self._update, self._dtype = update, dtype

    def static_terms(self, inp: torch.Tensor):
        return in_precision(self._dtype, inp.dtype, self._update.static_terms, inp)

    def __call__(self, net, inp, corr, motion, static=None):
        return in_precision(self._dtype, net.dtype, self._update, net, inp, corr, motion, static)


def motion_input(coords0: torch.Tensor, coords1: torch.Tensor, target: torch.Tensor | None = None) -> torch.Tensor:
    """The update operator's motion input (E,4,h,w): induced flow ``coords1 - coords0`` and the residual
    ``target - coords1`` of the previous iteration's targets (zero when there are none yet), clamped.

    coords0 (E,h,w,2) or (h,w,2) grid; coords1, target (E,h,w,2) grid pixel coordinates."""
    resd = torch.zeros_like(coords1) if target is None else target - coords1
    flow = (coords1 - coords0).expand_as(coords1)
    return torch.cat([flow, resd], -1).permute(0, 3, 1, 2).clamp(-FLOW_CLAMP, FLOW_CLAMP)


def grid_intrinsics(intr_full: torch.Tensor) -> torch.Tensor:
    """Full-resolution (fx, fy, cx, cy) -> 1/8-grid intrinsics (pixel-centre convention)."""
    s = ENCODER_STRIDE
    return torch.stack([intr_full[0] / s, intr_full[1] / s, (intr_full[2] + 0.5) / s - 0.5,
                        (intr_full[3] + 0.5) / s - 0.5])


def grid_inverse_depth(depth: torch.Tensor) -> torch.Tensor:
    """(N,H,W) metres (0 / NaN = unknown) -> (N,H/8,W/8) mean inverse depth of the valid pixels per cell; 0 where
    at most half of a cell's pixels are valid (training's depth supervision and RGB-D input alike)."""
    inv = torch.where(depth > 0, 1.0 / depth.clamp_min(1e-6), torch.zeros_like(depth))
    ok = (depth > 0).to(depth.dtype)
    s = ENCODER_STRIDE
    num = F.avg_pool2d(inv[:, None], s)[:, 0]
    den = F.avg_pool2d(ok[:, None], s)[:, 0]
    return torch.where(den > 0.5, num / den.clamp_min(1e-6), torch.zeros_like(num))


def clip_edges(n: int, radius: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """Both directions of every frame pair at most ``radius`` apart: (E,), (E,)."""
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j and abs(i - j) <= radius]
    ii, jj = zip(*pairs)
    return torch.tensor(ii), torch.tensor(jj)


def fm_scale_for(mode: str, it: int, iters: int, base: float) -> float:
    """Global feature-metric weight for iteration ``it``: 0 (off), ``base`` (fixed / learned), or the
    hand-tuned schedule (off for the first third, then ramping to ``base``: re-projection first)."""
    if mode not in FM_MODES:
        raise ValueError(f"fm mode must be one of {FM_MODES}")
    if mode == "off":
        return 0.0
    if mode == "schedule":
        start = iters // 3
        return 0.0 if it < start else base * min(1.0, (it - start + 1) / max(iters - start, 1))
    return base


@dataclass
class IterationState:
    """What one iteration produced. G (N,4,4) camera-from-world, disps (N,h,w), coords (E,h,w,2) induced
    by (G, disps), target (E,h,w,2), w_r (E,h,w,2), w_f (E,h,w), w_u (E,); fm_scale: the feature-metric
    factor's scale of this iteration; coords_start (E,h,w,2) / valid_start (E,h,w): the projection the
    iteration's first solver step linearised at (where :func:`frontend.dba.fm_gate` was evaluated)."""

    G: torch.Tensor
    disps: torch.Tensor
    coords: torch.Tensor
    valid: torch.Tensor
    target: torch.Tensor
    w_r: torch.Tensor
    w_f: torch.Tensor
    w_u: torch.Tensor
    fm_scale: float
    coords_start: torch.Tensor
    valid_start: torch.Tensor


def pair_edges(ii: torch.Tensor, jj: torch.Tensor, n: int) -> list[int]:
    """The index in the edges ``ii -> jj`` (E,) of each consecutive pair k -> k+1 of ``n`` frames: the edge
    whose w^u weights that pair's IMU factor."""
    return [int(((ii == k) & (jj == k + 1)).nonzero()[0]) for k in range(n - 1)]


def run_clip(model: DVINet, images: torch.Tensor, intr_full: torch.Tensor, G0: torch.Tensor,
             disps0: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, n_fixed: int, iters: int,
             fm_mode: str = "off", fm_base: float = 1.0, dba_steps: int = 2,
             settings: DbaSettings | None = None, imu=None, imu_mode: str = "off",
             vel0: torch.Tensor | None = None, net_dtype: torch.dtype | None = None,
             perturb=None, solver_grad: bool = False, imu_weight_scale: "float | torch.Tensor" = 1.0) -> "ClipResult":
    """Iterate network updates and DBA steps.

    Args:
        images: (N,1,H,W) grey [0,1]; intr_full: (4,) full-resolution intrinsics.
        G0: (N,4,4) initial camera-from-world poses; disps0: (N,H/8,W/8) initial inverse depths.
        ii, jj: (E,) edges; n_fixed: poses held fixed; iters: GRU iterations.
        fm_mode: feature-metric factor: off | fixed (w^f = 1) | schedule (w^f = 1, ramped) | learned.
        imu: :class:`frontend.dba.ImuTerms` between consecutive frames; imu_mode: off | fixed (w^u = 1) |
            learned (w^u of the edge k -> k+1); vel0: (N,3) initial velocities (clip frame).
        net_dtype: None (full precision) or a lower precision for the network's layers (``NET_DTYPES``).
        perturb: training only: ``perturb(it, G, disps) -> (G, disps)`` applied to the state at the start of
            each iteration (:class:`frontend.train.state_noise.StateKicks`; it returns its inputs themselves
            when it does not kick); None leaves the state alone.
        solver_grad: training only: let gradients run back through the solver's state from one iteration
            to the previous ones (the network's inputs stay detached, as DROID). Without it, a weight
            predicted at iteration k is trained only by the losses of iteration k, not by what its step does
            to the iterations after it. Visual clips only: the IMU term is linearised on the detached state
            (:func:`frontend.dba._imu_linearisation`), so its step would pass wrong gradients back.
        imu_weight_scale: diagnostics: a factor (> 0) on the IMU weight (w^u or 1) of every pair, or one per
            pair k -> k+1 ((N-1,)), to measure how much the IMU factor's weight can move the solution
            (``launch_scripts/bench_imu_weight.py``).
    """
    scale_t = torch.as_tensor(imu_weight_scale, dtype=torch.float64)
    if scale_t.ndim > 1 or (scale_t.ndim == 1 and len(scale_t) != G0.shape[0] - 1) or not bool((scale_t > 0).all()) \
            or not bool(torch.isfinite(scale_t).all()):
        raise ValueError(f"imu_weight_scale must be > 0 and finite, one value or one per pair, got {imu_weight_scale}")
    if imu_mode not in IMU_MODES:
        raise ValueError(f"imu mode must be one of {IMU_MODES}")
    use_imu = imu is not None and imu_mode != "off"
    if solver_grad and use_imu:
        raise ValueError("solver_grad is for visual clips: the IMU step is not differentiable in its state")
    if use_imu:
        from .dba import vi_dba_step

        vel = vel0.to(G0.dtype) if vel0 is not None else G0.new_zeros(G0.shape[0], 3)
        bias = G0.new_zeros(G0.shape[0], 6)
        if imu.bias_prior_mean is not None:  # a known bias (ground truth): start there, as the prior does
            bias = bias + imu.bias_prior_mean.to(G0)
        pair_edge = pair_edges(ii, jj, G0.shape[0])
    settings = settings or DbaSettings()
    intr = grid_intrinsics(intr_full)
    enc = in_precision(net_dtype, images.dtype, model.encode, images, appearance=fm_mode != "off")
    corr_fn = model.correlation(enc, ii, jj)
    E = len(ii)
    h, w = disps0.shape[-2:]
    coords0 = coords_grid(h, w, images.dtype, images.device).expand(E, h, w, 2)
    net, inp = enc.net0[ii], enc.inp[ii]
    static = in_precision(net_dtype, inp.dtype, model.update.static_terms, inp)  # once per clip
    maps = None  # the DBA's feature maps, once per clip (float64 for the visual-inertial solve)
    if enc.app is not None:
        maps = appearance_maps(enc.app.double() if use_imu else enc.app)
    G, disps = G0, disps0
    target = None
    out = []
    for it in range(iters):
        if not solver_grad:
            G, disps = G.detach(), disps.detach()  # truncated backprop through iterations, as DROID
        if perturb is not None:
            Gk, dk = perturb(it, G, disps)
            if target is not None and (Gk is not G or dk is not disps):
                # carry the kick into the previous targets too, so the residual input does not reveal it and
                # the operator has to find the error in the correlation volume
                before, _ = projective_transform(G, disps, intr, ii, jj)
                after, _ = projective_transform(Gk, dk, intr, ii, jj)
                target = target + (after - before)
            G, disps = Gk, dk
        coords1, valid1 = projective_transform(G.detach(), disps.detach(), intr, ii, jj)
        corr = corr_fn(coords1)
        motion = motion_input(coords0, coords1, None if target is None else target.detach())
        net, delta, w_r, w_f, w_u = in_precision(net_dtype, images.dtype, model.update, net, inp, corr, motion,
                                                 static)
        target = coords1 + delta.permute(0, 2, 3, 1)
        weight = w_r.permute(0, 2, 3, 1)
        scale = fm_scale_for(fm_mode, it, iters, fm_base)
        fweight = w_f[:, 0] if fm_mode == "learned" else torch.ones_like(w_f[:, 0])
        s = replace(settings, fm_scale=scale)
        if use_imu:
            w_pair = w_u[pair_edge] if imu_mode == "learned" else w_u.new_ones(len(pair_edge))
            terms = replace(imu, weight=scale_t.to(w_pair.device) * w_pair.double())
            Gd, dd = G.double(), disps.double()
            if not solver_grad:
                vel, bias = vel.detach(), bias.detach()
            vel, bias = vel.double(), bias.double()
            for _ in range(dba_steps):
                Gd, dd, vel, bias = vi_dba_step(Gd, dd, vel, bias, intr.double(), ii, jj, n_fixed, terms,
                                                target.double(), weight.double(),
                                                maps if scale > 0 else None,
                                                fweight.double() if scale > 0 else None, s)
            G, disps = Gd.to(G.dtype), dd.to(disps.dtype)
        else:
            for _ in range(dba_steps):
                G, disps = dba_step(G, disps, intr, ii, jj, n_fixed, target, weight,
                                    maps if scale > 0 else None, fweight if scale > 0 else None, s)
        coords, valid = projective_transform(G, disps, intr, ii, jj)
        out.append(IterationState(G, disps, coords, valid, target, weight, w_f[:, 0], w_u, scale, coords1, valid1))
    return ClipResult(out, enc.app)


def held_revisions(model: DVINet, images: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, coords1: torch.Tensor,
                   iters: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Update-operator iterations with the correspondences held at ``coords1`` (E,h,w,2) and no solver (the
    diagnostics' probe): the targets (E,h,w,2) and w^r (E,h,w,2) after each iteration. Each iteration's
    residual input is the previous revision. images (N,1,H,W); ii, jj (E,) edges."""
    enc = model.encode(images, appearance=False)
    corr = model.correlation(enc, ii, jj)(coords1)  # the lookup depends only on the held correspondences
    h, w = coords1.shape[1:3]
    coords0 = coords_grid(h, w, images.dtype, images.device)
    net, inp = enc.net0[ii], enc.inp[ii]
    static = model.update.static_terms(inp)
    target, out = None, []
    for _ in range(iters):
        net, delta, w_r, _, _ = model.update(net, inp, corr, motion_input(coords0, coords1, target), static)
        target = coords1 + delta.permute(0, 2, 3, 1)
        out.append((target, w_r.permute(0, 2, 3, 1)))
    return out


@dataclass
class ClipResult:
    """Per-iteration states and the appearance features (N,adim,H,W) (None when fm_mode is off)."""

    states: list[IterationState]
    app: torch.Tensor | None
