"""The DVI network: encoders + appearance U-Net + correlation pyramid + multi-head ConvGRU."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from .config import NetConfig
from .corr import CorrPyramid
from .layers import AppearanceUNet, Encoder, normalise_images
from .update import UpdateOperator

ENCODER_STRIDE = 8


@dataclass
class Encoded:
    """Per-frame encoder outputs: fmap (N,fdim,h,w), net0 (N,hidden,h,w), inp (N,cdim,h,w),
    app (N,adim,H,W) appearance features."""

    fmap: torch.Tensor
    net0: torch.Tensor
    inp: torch.Tensor
    app: torch.Tensor | None


class DVINet(nn.Module):
    """Network of DVI-SLAM. Images are (N,1,H,W) grey in [0,1] with H, W multiples of 8."""

    def __init__(self, cfg: NetConfig | None = None):
        super().__init__()
        self.cfg = cfg or NetConfig()
        c = self.cfg
        self.fnet = Encoder(c.fdim, c.enc_base, norm=True)
        self.cnet = Encoder(c.hidden + c.cdim, c.enc_base, norm=False)
        self.unet = AppearanceUNet(c.adim, c.unet_base)
        self.update = UpdateOperator(c.hidden, c.cdim, c.corr_channels, c.imu_weight_min, c.imu_weight_residual)

    def encode(self, images: torch.Tensor, appearance: bool = True) -> Encoded:
        """Run the encoders once per frame."""
        if images.shape[-1] % ENCODER_STRIDE or images.shape[-2] % ENCODER_STRIDE:
            raise ValueError(f"image size {tuple(images.shape[-2:])} must be a multiple of {ENCODER_STRIDE}")
        x = normalise_images(images)
        fmap = self.fnet(x)
        ctx = self.cnet(x)
        net0, inp = ctx.split([self.cfg.hidden, self.cfg.cdim], 1)
        app = self.unet(x) if appearance else None
        return Encoded(fmap, torch.tanh(net0), torch.relu(inp), app)

    def correlation(self, enc: Encoded, ii: torch.Tensor, jj: torch.Tensor) -> CorrPyramid:
        """Correlation pyramid for edges (ii -> jj)."""
        return CorrPyramid(enc.fmap[ii], enc.fmap[jj], self.cfg.corr_levels, self.cfg.corr_radius)
