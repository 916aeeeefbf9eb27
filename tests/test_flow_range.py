"""The training clips' flow range (``train.flow_range``): parsed, checked, reaching the clips, kept on resume."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from dvi_common.synth.generator import CLIP_MEAN_FLOW_GRID_PX
from frontend.net.config import TINY_NET as TINY
from frontend.projective import coords_grid
from frontend.train.data import synthetic_clip
from frontend.train.trainer import TrainConfig, Trainer, apply_overrides, train_config_from

RUN = dict(stage=1, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1, checkpoint_every=1)


def test_flow_range_is_parsed_and_checked():
    assert train_config_from({}).flow_range == CLIP_MEAN_FLOW_GRID_PX
    assert train_config_from(apply_overrides({}, ["flow_range=[2, 8]"])).flow_range == (2.0, 8.0)
    for bad in ("[4, 2]", "[0, 3]", "3", "'28'", "[1, .nan]", "[1, 2, 3]"):
        with pytest.raises(ValueError, match="flow_range"):
            train_config_from(apply_overrides({}, [f"flow_range={bad}"]))
    assert TrainConfig(flow_range=[2, 8]).flow_range == (2.0, 8.0)  # built directly too (tests, scripts)


def _mean_flow(seed: int, flow_range) -> float:
    """Mean ground-truth flow (grid px) over the edges of a 3-frame synthetic clip."""
    c = synthetic_clip(seed, 64, 48, 3, 1, flow_range=flow_range)
    flow = (c.coords_gt - coords_grid(*c.coords_gt.shape[1:3], c.coords_gt.dtype)).norm(dim=-1)
    return float(flow[c.valid_gt > 0].mean())


def test_a_wider_flow_range_spaces_the_clip_frames_further():
    near = [_mean_flow(s, (0.3, 0.3)) for s in (1, 8, 10)]
    far = [_mean_flow(s, (4.0, 4.0)) for s in (1, 8, 10)]
    assert all(a <= b for a, b in zip(near, far)) and sum(near) < 0.5 * sum(far)


def _first_loss(out) -> float:
    with open(out / "log.csv") as f:
        return float(next(csv.DictReader(f))["loss"])


def test_the_trainer_draws_its_clips_with_the_range_and_a_resume_keeps_it(tmp_path):
    losses = {}
    for name, fr in (("default", CLIP_MEAN_FLOW_GRID_PX), ("again", CLIP_MEAN_FLOW_GRID_PX), ("wide", [6.0, 8.0])):
        torch.manual_seed(0)
        Trainer(tmp_path / name, TrainConfig(**RUN, flow_range=fr), TINY).run(max_steps=1, progress=False)
        losses[name] = _first_loss(tmp_path / name)
    assert np.isfinite(list(losses.values())).all()
    assert losses["default"] == losses["again"]  # a step is deterministic ...
    assert losses["default"] != losses["wide"]  # ... so only the clip spacing makes this differ
    resumed = Trainer(tmp_path / "wide", TrainConfig(**RUN), TINY)  # resumed without the option
    assert resumed.cfg.flow_range == (6.0, 8.0)


def test_a_run_from_before_the_option_resumes_on_the_default_range(tmp_path):
    torch.manual_seed(0)
    Trainer(tmp_path / "old", TrainConfig(**RUN), TINY).run(max_steps=1, progress=False)
    ck = torch.load(tmp_path / "old" / "last.pt", map_location="cpu", weights_only=False)
    del ck["train_config"]["flow_range"]  # as saved before the option existed
    torch.save(ck, tmp_path / "old" / "last.pt")
    resumed = Trainer(tmp_path / "old", TrainConfig(**RUN, flow_range=(6.0, 8.0)), TINY)
    assert resumed.cfg.flow_range == CLIP_MEAN_FLOW_GRID_PX
