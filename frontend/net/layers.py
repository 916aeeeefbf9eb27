"""Building blocks: residual blocks, stride-8 encoders, the appearance U-Net."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

IMAGE_MEAN = 0.5  # grey images in [0,1] are centred and scaled before the encoders
IMAGE_STD = 0.25


def normalise_images(images: torch.Tensor) -> torch.Tensor:
    """(N,1,H,W) grey in [0,1] -> network input."""
    return (images - IMAGE_MEAN) / IMAGE_STD


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a skip; ``stride`` 2 halves the resolution."""

    def __init__(self, cin: int, cout: int, stride: int = 1, norm: bool = True):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1)
        self.n1 = nn.InstanceNorm2d(cout) if norm else nn.Identity()
        self.n2 = nn.InstanceNorm2d(cout) if norm else nn.Identity()
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride),
                                      nn.InstanceNorm2d(cout) if norm else nn.Identity())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.n1(self.conv1(x)))
        y = F.relu(self.n2(self.conv2(y)))
        return F.relu(y + (x if self.skip is None else self.skip(x)))


class Encoder(nn.Module):
    """Stride-8 encoder: (N,1,H,W) -> (N,out,H/8,W/8)."""

    def __init__(self, out_dim: int, base: int = 32, norm: bool = True):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(1, base, 7, 2, 3),
                                  nn.InstanceNorm2d(base) if norm else nn.Identity(), nn.ReLU())
        self.layer1 = ResidualBlock(base, base, 1, norm)
        self.layer2 = ResidualBlock(base, base * 3 // 2, 2, norm)
        self.layer3 = ResidualBlock(base * 3 // 2, base * 2, 2, norm)
        self.out = nn.Conv2d(base * 2, out_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.layer3(self.layer2(self.layer1(self.stem(x)))))


def _double_conv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1), nn.ReLU(), nn.Conv2d(cout, cout, 3, 1, 1), nn.ReLU())


class AppearanceUNet(nn.Module):
    """U-Net appearance features F^a at full input resolution.

    Encoder: two sub-modules (two 3x3 convolutions each) with 2x downsampling after each; decoder: two
    upsampling sub-modules with skip connections; output (N,adim,H,W). H and W must be multiples of 4.
    """

    def __init__(self, adim: int = 8, base: int = 16):
        super().__init__()
        self.enc1 = _double_conv(1, base)
        self.enc2 = _double_conv(base, 2 * base)
        self.mid = _double_conv(2 * base, 2 * base)
        self.dec2 = _double_conv(4 * base, base)
        self.dec1 = _double_conv(2 * base, base)
        self.out = nn.Conv2d(base, adim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e1 = self.enc1(x)
        e2 = self.enc2(F.avg_pool2d(e1, 2))
        m = self.mid(F.avg_pool2d(e2, 2))
        d2 = self.dec2(torch.cat([F.interpolate(m, scale_factor=2.0, mode="bilinear", align_corners=False), e2], 1))
        d1 = self.dec1(torch.cat([F.interpolate(d2, scale_factor=2.0, mode="bilinear", align_corners=False), e1], 1))
        return self.out(d1)
