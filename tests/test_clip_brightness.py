"""Training clips' brightness (``train.brightness_range``): checked, reaching the clips' exposure only,
kept on resume; without it the clips are the ones from before the option."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from dvi_common.synth.generator import random_clip
from frontend.net.config import TINY_NET as TINY
from frontend.train.trainer import TrainConfig, Trainer, apply_overrides, train_config_from

RUN = dict(stage=1, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1, checkpoint_every=1)


def test_brightness_range_is_parsed_and_checked():
    assert train_config_from({}).brightness_range is None
    assert train_config_from(apply_overrides({}, ["brightness_range=[0.15, 0.65]"])).brightness_range == (0.15, 0.65)
    for bad in ("[0.6, 0.2]", "[0, 0.5]", "[0.2, 1.5]", "0.3", "[0.2, .nan]"):
        with pytest.raises(ValueError, match="brightness_range"):
            train_config_from(apply_overrides({}, [f"brightness_range={bad}"]))


def test_a_clip_reaches_its_brightness_by_exposure_alone():
    for seed in (1, 3, 5):
        plain = random_clip(seed, n_frames=3, width=64, height=48)
        for lo, hi in ((0.55, 0.6), (0.1, 0.12)):
            lit = random_clip(seed, n_frames=3, width=64, height=48, brightness_range=(lo, hi))
            assert np.allclose(lit.T_wc, plain.T_wc) and np.allclose(lit.times, plain.times)  # same flight
            assert np.allclose(lit.depths, plain.depths)
            # the first frame sets the exposure; saturation may pull a bright clip's mean a little lower
            assert lo - 0.05 <= float(lit.images[0].mean()) <= hi + 0.01, (seed, lo, float(lit.images[0].mean()))
            # one exposure for the clip: brightness ratios between its frames are as rendered
            ratio = lit.images.mean((1, 2)) / plain.images.mean((1, 2))
            assert ratio.max() / ratio.min() < 1.1


def _first_loss(out) -> float:
    with open(out / "log.csv") as f:
        return float(next(csv.DictReader(f))["loss"])


def test_the_trainer_lights_its_clips_when_asked_and_a_resume_keeps_the_range(tmp_path):
    losses = {}
    for name, br in (("plain", None), ("bright", (0.6, 0.65))):
        torch.manual_seed(0)
        Trainer(tmp_path / name, TrainConfig(**RUN, brightness_range=br), TINY).run(max_steps=1, progress=False)
        losses[name] = _first_loss(tmp_path / name)
    assert np.isfinite(list(losses.values())).all() and losses["plain"] != losses["bright"]
    assert Trainer(tmp_path / "bright", TrainConfig(**RUN), TINY).cfg.brightness_range == (0.6, 0.65)
    assert Trainer(tmp_path / "plain", TrainConfig(**RUN), TINY).cfg.brightness_range is None
    with pytest.raises(ValueError, match="brightness_range sets synthetic clips"):
        Trainer(tmp_path / "data", TrainConfig(**RUN, brightness_range=(0.2, 0.3), data=str(tmp_path)), TINY)
