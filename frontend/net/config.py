"""Network configuration: YAML defaults (``configs/*.yaml``) overridden by keyword / CLI values."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path

import yaml


@dataclass
class NetConfig:
    """Sizes of the DVI network.

    Attributes:
        fdim: correlation feature channels (1/8 resolution).
        hidden: ConvGRU hidden channels; cdim: context input channels.
        corr_levels, corr_radius: correlation pyramid (DROID: 4 levels, radius 3).
        adim: appearance (U-Net) feature channels at full resolution; unet_base: first U-Net width.
        enc_base: first encoder width.
        imu_weight_min: 0 for the sigmoid w^u head in (0, 2); > 0 for a log-scale head in (imu_weight_min, 2)
            that can switch a faulty IMU pair off (:func:`frontend.net.update.imu_weight`).
        imu_weight_residual: add the edge's mean target residual to the w^u logit (one learned factor,
            starting at 0; :class:`frontend.net.update.UpdateOperator`).
    """

    fdim: int = 64
    hidden: int = 64
    cdim: int = 64
    corr_levels: int = 3
    corr_radius: int = 3
    adim: int = 8
    unet_base: int = 16
    enc_base: int = 32
    imu_weight_min: float = 0.0
    imu_weight_residual: bool = False

    def __post_init__(self):
        self.imu_weight_min = float(self.imu_weight_min)  # YAML reads 1e-6 (no dot) as a string
        if not 0.0 <= self.imu_weight_min < 1.0:
            raise ValueError(f"imu_weight_min must be in [0, 1) (w^u = 1 must be inside its range), got {self.imu_weight_min}")

    @property
    def corr_channels(self) -> int:
        return self.corr_levels * (2 * self.corr_radius + 1) ** 2


TINY_NET = NetConfig(fdim=16, hidden=16, cdim=16, corr_levels=2, corr_radius=2, adim=4, unet_base=8, enc_base=8)
"""The smallest sensible network: every code path at a fraction of the cost (tests and smoke runs)."""


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping (empty file -> {})."""
    data = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping")
    return data


def net_config_from(data: dict | None = None, **overrides) -> NetConfig:
    """Build a NetConfig from a mapping (e.g. the ``net:`` section of a YAML file) plus overrides."""
    data = dict(data or {})
    data.update({k: v for k, v in overrides.items() if v is not None})
    known = {f.name for f in fields(NetConfig)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"unknown network option(s) {sorted(unknown)}; known: {sorted(known)}")
    return NetConfig(**data)


def net_config_dict(cfg: NetConfig) -> dict:
    return asdict(cfg)
