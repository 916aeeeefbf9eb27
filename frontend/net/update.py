"""Multi-head ConvGRU update operator: flow revision, w^r, w^f and w^u per iteration."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

HEAD_WIDTH = 64
IMU_WEIGHT_MAX = 2.0  # w^u in (0, 2): the network may down- or up-weight the preintegration information


class ConvGRU(nn.Module):
    """h' = (1-z) h + z tanh(W_q [r h, x]) with 3x3 convolutions."""

    def __init__(self, hidden: int, cin: int):
        super().__init__()
        self.convz = nn.Conv2d(hidden + cin, hidden, 3, padding=1)
        self.convr = nn.Conv2d(hidden + cin, hidden, 3, padding=1)
        self.convq = nn.Conv2d(hidden + cin, hidden, 3, padding=1)

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        hx = torch.cat([h, x], 1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], 1)))
        return (1 - z) * h + z * q


def _head(hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(hidden, HEAD_WIDTH, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(HEAD_WIDTH, out, 3, padding=1))


class UpdateOperator(nn.Module):
    """One GRU iteration over all edges.

    Inputs per edge (E edges, h x w grid): hidden ``net`` (E,hidden,h,w), context ``inp`` (E,cdim,h,w),
    correlation lookup ``corr`` (E,corr_ch,h,w), current flow ``flow`` (E,2,h,w) (grid pixels).
    Outputs: net, delta (E,2,h,w) flow revision, w_r (E,2,h,w), w_f (E,1,h,w) in (0,1), w_u (E,) in (0,2).
    """

    def __init__(self, hidden: int, cdim: int, corr_ch: int):
        super().__init__()
        self.corr_enc = nn.Sequential(nn.Conv2d(corr_ch, 96, 1), nn.ReLU(), nn.Conv2d(96, 64, 3, padding=1),
                                      nn.ReLU())
        self.flow_enc = nn.Sequential(nn.Conv2d(2, 32, 7, padding=3), nn.ReLU(), nn.Conv2d(32, 32, 3, padding=1),
                                      nn.ReLU())
        self.gru = ConvGRU(hidden, 64 + 32 + cdim)
        self.delta = _head(hidden, 2)
        self.w_r = _head(hidden, 2)
        self.w_f = _head(hidden, 1)
        self.w_u = nn.Conv2d(hidden, 1, 1)

    def forward(self, net, inp, corr, flow):
        x = torch.cat([self.corr_enc(corr), self.flow_enc(flow), inp], 1)
        net = self.gru(net, x)
        delta = self.delta(net)
        w_r = torch.sigmoid(self.w_r(net))
        w_f = torch.sigmoid(self.w_f(net))
        w_u = IMU_WEIGHT_MAX * torch.sigmoid(F.adaptive_avg_pool2d(self.w_u(net), 1)).reshape(-1)
        return net, delta, w_r, w_f, w_u
