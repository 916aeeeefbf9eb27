"""Multi-head ConvGRU update operator: flow revision, w^r, w^f and w^u per iteration."""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

HEAD_WIDTH = 64
MOTION_CHANNELS = 4
"""Motion input per grid point, as DROID: the induced flow (2) and the residual of the previous targets
against the induced correspondences (2), which tells the GRU where the solver disagreed with it."""
IMU_WEIGHT_MAX = 2.0  # w^u in (0, 2): the network may down- or up-weight the preintegration information


def imu_weight(logit: torch.Tensor, w_min: float) -> torch.Tensor:
    """w^u from the head's pooled output ``logit``.

    ``w_min`` = 0: ``IMU_WEIGHT_MAX * sigmoid(logit)``, the original head. ``w_min`` > 0: log-scale,
    ``log w = a + b tanh(logit)`` spanning (``w_min``, ``IMU_WEIGHT_MAX``). The preintegration information of a
    frame pair is orders of magnitude above what the images can counter, so a faulty pair stops misleading
    the solve only near 1e-6 (``launch_scripts/bench_imu_weight.py``); a sigmoid cannot reach that
    with useful gradients, a log scale can."""
    if w_min <= 0:
        return IMU_WEIGHT_MAX * torch.sigmoid(logit)
    lo, hi = math.log(w_min), math.log(IMU_WEIGHT_MAX)
    return torch.exp((hi + lo) / 2 + (hi - lo) / 2 * torch.tanh(logit))


def neutral_imu_logit(w_min: float) -> float:
    """The head output at which :func:`imu_weight` is 1 (the preintegration information as it is)."""
    if w_min <= 0:
        return -math.log(IMU_WEIGHT_MAX - 1.0)  # sigmoid(x) = 1 / IMU_WEIGHT_MAX
    lo, hi = math.log(w_min), math.log(IMU_WEIGHT_MAX)
    return math.atanh(-(hi + lo) / (hi - lo))


class ImuWeightConv(nn.Conv2d):
    """The w^u head's 1x1 convolution (hidden -> 1). In the log-scale mode a fresh head starts neutral (zero
    weights, the bias at :func:`neutral_imu_logit`: w^u = 1 everywhere), so a stage-3 run that resets it starts
    from the plain IMU factor rather than from a random weight orders of magnitude off."""

    def __init__(self, hidden: int, w_min: float = 0.0):
        self.w_min = w_min  # before nn.Conv2d's constructor calls reset_parameters
        super().__init__(hidden, 1, 1)

    def reset_parameters(self) -> None:
        super().reset_parameters()
        if self.w_min > 0:
            with torch.no_grad():
                self.weight.zero_()
                self.bias.fill_(neutral_imu_logit(self.w_min))


class ConvGRU(nn.Module):
    """h' = (1-z) h + z tanh(W_q [r h, x]) with 3x3 convolutions.

    When part of the input is the same at every iteration (the context features), its share of the three
    convolutions can be computed once (:meth:`static_terms`) and passed to :meth:`forward`: the same
    parameters and the same result, with about a third less convolution work per iteration.
    """

    def __init__(self, hidden: int, cin: int):
        super().__init__()
        self.convz = nn.Conv2d(hidden + cin, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + cin, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + cin, hidden, 3, padding=1)

    def static_terms(self, x_static: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Contributions (with the biases) of the last ``C`` input channels ``x_static`` (E,C,h,w) to z, r, q."""
        c = x_static.shape[1]
        return tuple(F.conv2d(x_static, conv.weight[:, -c:], conv.bias, padding=1)
                     for conv in (self.convz, self.convr, self.convq))

    def forward(self, h: torch.Tensor, x: torch.Tensor, static: tuple[torch.Tensor, ...] | None = None) -> torch.Tensor:
        """``x`` is the whole input, or (with ``static`` from :meth:`static_terms`) the input without the
        static channels."""
        if static is None:
            hx = torch.cat([h, x], 1)
            z = torch.sigmoid(self.convz(hx))
            r = torch.sigmoid(self.convr(hx))
            q = torch.tanh(self.convq(torch.cat([r * h, x], 1)))
            return (1 - z) * h + z * q
        k = h.shape[1] + x.shape[1]
        sz, sr, sq = static
        hx = torch.cat([h, x], 1)
        z = torch.sigmoid(F.conv2d(hx, self.convz.weight[:, :k], padding=1) + sz)
        r = torch.sigmoid(F.conv2d(hx, self.convr.weight[:, :k], padding=1) + sr)
        q = torch.tanh(F.conv2d(torch.cat([r * h, x], 1), self.convq.weight[:, :k], padding=1) + sq)
        return (1 - z) * h + z * q


def _head(hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(hidden, HEAD_WIDTH, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(HEAD_WIDTH, out, 3, padding=1))


class UpdateOperator(nn.Module):
    """One GRU iteration over all edges.

    Inputs per edge (E edges, h x w grid): hidden ``net`` (E,hidden,h,w), context ``inp`` (E,cdim,h,w),
    correlation lookup ``corr`` (E,corr_ch,h,w), ``motion`` (E,4,h,w) (grid pixels, see
    :func:`frontend.clip_solver.motion_input`).
    Outputs: net, delta (E,2,h,w) flow revision, w_r (E,2,h,w), w_f (E,1,h,w) in (0,1), w_u (E,) in
    (``imu_weight_min``, 2) (:func:`imu_weight`).
    """

    def __init__(self, hidden: int, cdim: int, corr_ch: int, imu_weight_min: float = 0.0,
                 imu_weight_residual: bool = False):
        super().__init__()
        self.corr_enc = nn.Sequential(nn.Conv2d(corr_ch, 96, 1), nn.ReLU(), nn.Conv2d(96, 64, 3, padding=1),
                                      nn.ReLU())
        self.flow_enc = nn.Sequential(nn.Conv2d(MOTION_CHANNELS, 32, 7, padding=3), nn.ReLU(), nn.Conv2d(32, 32, 3, padding=1),
                                      nn.ReLU())
        self.gru = ConvGRU(hidden, 64 + 32 + cdim)
        self.delta = _head(hidden, 2)
        self.w_r = _head(hidden, 2)
        self.w_f = _head(hidden, 1)
        self.imu_weight_min = imu_weight_min
        self.w_u = ImuWeightConv(hidden, imu_weight_min)
        if imu_weight_residual:
            # one more input to the w^u logit: log(1 + the edge's mean residual of the previous targets against
            # the solver's correspondences). A faulty IMU pair pins the solve where the images disagree, so its
            # edge keeps a large residual; the pooled hidden state carries the residual signed, which averages
            # out. Starts at 0: the head computes what it did without it.
            self.w_u_residual = nn.Parameter(torch.zeros(1))

    def static_terms(self, inp: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The context's share of the GRU convolutions, the same at every iteration (pass to forward)."""
        return self.gru.static_terms(inp)

    def forward(self, net, inp, corr, motion, static: tuple[torch.Tensor, ...] | None = None):
        """One iteration; ``static`` (from :meth:`static_terms` of this ``inp``) skips recomputing the
        context's share of the GRU."""
        resd = motion[:, 2:4] if hasattr(self, "w_u_residual") else None
        motion = [self.corr_enc(corr), self.flow_enc(motion)]
        if static is None:
            net = self.gru(net, torch.cat(motion + [inp], 1))
        else:
            net = self.gru(net, torch.cat(motion, 1), static)
        delta = self.delta(net)
        w_r = torch.sigmoid(self.w_r(net))
        w_f = torch.sigmoid(self.w_f(net))
        logit = F.adaptive_avg_pool2d(self.w_u(net), 1).reshape(-1)
        if resd is not None:
            logit = logit + self.w_u_residual * torch.log1p(resd.norm(dim=1).mean((1, 2)))
        w_u = imu_weight(logit, self.imu_weight_min)
        return net, delta, w_r, w_f, w_u


OPTIONAL_HEAD_KEYS = ("update.w_u_residual",)
"""Parameters of optional heads (net options) that a checkpoint trained without them lacks: loading it with
:func:`load_weights` leaves them at their initial value, at which the head computes what the old one did."""


def load_weights(model: nn.Module, state: dict) -> None:
    """``model.load_state_dict(state)``, strict but for :data:`OPTIONAL_HEAD_KEYS` the state lacks."""
    missing, unexpected = model.load_state_dict(state, strict=False)
    bad_missing = [k for k in missing if k not in OPTIONAL_HEAD_KEYS]
    if bad_missing or unexpected:
        raise RuntimeError(f"weights do not fit the network: missing {bad_missing}, unexpected {list(unexpected)}")


def upgrade_state_dict(state: dict) -> dict:
    """A state dict of an older network (motion input = induced flow only, 2 channels) for this one: the
    residual channels get zero weights, so the upgraded network computes exactly what the old one did."""
    key = "update.flow_enc.0.weight"
    w = state.get(key)
    if w is not None and w.shape[1] < MOTION_CHANNELS:
        pad = w.new_zeros(w.shape[0], MOTION_CHANNELS - w.shape[1], *w.shape[2:])
        state = {**state, key: torch.cat([w, pad], 1)}
    return state
