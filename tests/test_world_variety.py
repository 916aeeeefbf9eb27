"""Training-world families (``train.world_variety``, ``eval-clips --variety``) and the synth shape options."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from dvi_common.synth.generator import (FLIGHT_Z_M, WIDE_FLIGHT_LOW_M, WIDE_FLIGHT_SPAN_M, WIDE_PITCH_MAX_RAD,
                                       WIDE_ROOM_MARGIN_MAX_M, WORLD_VARIETIES, SynthConfig, SyntheticWorld,
                                       draw_world_shape, random_clip)
from dvi_slam import cli
from frontend.net.config import TINY_NET as TINY
from frontend.train.trainer import TrainConfig, Trainer, train_config_from

RUN = dict(stage=1, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1, checkpoint_every=1)


def test_wide_world_shapes_stay_in_their_ranges_and_standard_draws_nothing():
    assert draw_world_shape(np.random.default_rng(0), "standard") == {}
    with pytest.raises(ValueError, match="world variety"):
        draw_world_shape(np.random.default_rng(0), "huge")
    shapes = [draw_world_shape(np.random.default_rng(s), "wide") for s in range(200)]
    lows = np.array([s["flight_z"][0] for s in shapes])
    spans = np.array([s["flight_z"][1] - s["flight_z"][0] for s in shapes])
    pitches = np.array([s["camera_pitch"] for s in shapes])
    margins = np.array([s["room_margin"][1] for s in shapes])
    assert WIDE_FLIGHT_LOW_M[0] <= lows.min() and lows.max() <= WIDE_FLIGHT_LOW_M[1]
    assert WIDE_FLIGHT_SPAN_M[0] <= spans.min() and spans.max() <= WIDE_FLIGHT_SPAN_M[1]
    assert (pitches >= 0).all() and pitches.max() <= WIDE_PITCH_MAX_RAD
    assert 0.3 < (pitches > 0).mean() < 0.7  # about half the mounts pitched, the rest level
    assert margins.max() <= WIDE_ROOM_MARGIN_MAX_M and margins.max() > 6.0


def test_a_pitched_low_flight_renders_inside_its_band_and_looks_down():
    low, high = 0.3, 0.6
    world = SyntheticWorld(SynthConfig(seed=3, duration=4.0, width=96, height=64, flight_z=(low, high),
                                       camera_pitch=0.5))
    level = SyntheticWorld(SynthConfig(seed=3, duration=4.0, width=96, height=64))
    ts = world.frame_times()[::5]
    z = world.body_pose(ts)[:, 2, 3]
    assert low - 1e-9 <= z.min() and z.max() <= high + 1e-9
    axis_z = lambda w: (w.body_pose(ts) @ w.cameras[0].T_bc)[:, 2, 2]  # noqa: E731  optical axis, world z
    assert axis_z(world).mean() < axis_z(level).mean() - 0.3  # the pitched mount looks down
    _, depth = world.render_view(float(ts[len(ts) // 2]))
    _, depth_level = level.render_view(float(ts[len(ts) // 2]))
    assert np.isfinite(depth).all() and depth.min() > 0.05
    assert np.median(depth) < np.median(depth_level)  # the floor close below fills the view
    with pytest.raises(ValueError, match="flight heights"):
        SyntheticWorld(SynthConfig(seed=3, duration=1.0, flight_z=(0.8, 0.5)))
    with pytest.raises(ValueError, match="camera pitch"):
        SyntheticWorld(SynthConfig(seed=3, duration=1.0, camera_pitch=2.0))
    with pytest.raises(ValueError, match="room_margin"):
        SyntheticWorld(SynthConfig(seed=3, duration=1.0, room_margin=(2.0, -1.0)))
    assert SyntheticWorld(SynthConfig(seed=3, duration=1.0, flight_z=FLIGHT_Z_M)).scene is not None


def test_wide_clips_differ_from_standard_ones_and_repeat_by_seed():
    a = random_clip(7, n_frames=3, width=64, height=48, variety="wide")
    b = random_clip(7, n_frames=3, width=64, height=48, variety="wide")
    s = random_clip(7, n_frames=3, width=64, height=48)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.T_wc, b.T_wc)
    assert not np.allclose(a.T_wc, s.T_wc)


def test_standard_clips_are_the_ones_from_before_the_option():
    """Seed 3's standard clip as the generator drew it before world varieties existed (values read off the
    code of commit 9aa354d): the variety's draws must come after every standard one."""
    c = random_clip(3, n_frames=3, width=64, height=48)
    before = [[0.9979859821, -0.0021985566, -0.0633967339, 0.4712744749],
              [0.0630730285, -0.0721979535, 0.9953940168, 0.2666743232],
              [-0.0067655445, -0.9973878994, -0.0719138759, 1.2099093763]]
    assert np.allclose(c.T_wc[2][:3], before, atol=1e-8)
    assert np.allclose(c.times, [1.25, 1.4, 1.55])
    assert abs(float(c.images.mean()) - 0.37875393) < 1e-3  # the same texture, noise and exposure draws


def _first_loss(out) -> float:
    with open(out / "log.csv") as f:
        return float(next(csv.DictReader(f))["loss"])


def test_the_trainer_draws_wide_worlds_when_asked_and_a_resume_keeps_the_family(tmp_path):
    assert train_config_from({}).world_variety == "standard"
    with pytest.raises(ValueError, match="world_variety"):
        TrainConfig(world_variety="huge")
    losses = {}
    for name, variety in (("standard", "standard"), ("wide", "wide")):
        torch.manual_seed(0)
        Trainer(tmp_path / name, TrainConfig(**RUN, world_variety=variety), TINY).run(max_steps=1, progress=False)
        losses[name] = _first_loss(tmp_path / name)
    assert np.isfinite(list(losses.values())).all() and losses["standard"] != losses["wide"]
    assert Trainer(tmp_path / "wide", TrainConfig(**RUN), TINY).cfg.world_variety == "wide"
    with pytest.raises(ValueError, match="world_variety shapes synthetic worlds"):
        Trainer(tmp_path / "data", TrainConfig(**RUN, world_variety="wide", data=str(tmp_path)), TINY)


def test_cli_varieties_match_the_generator_and_synth_checks_its_shape_options(tmp_path, capsys):
    assert tuple(cli.WORLD_VARIETY_NAMES) == WORLD_VARIETIES
    assert cli.main(["synth", str(tmp_path / "bad"), "--flight-z", "0.9", "0.4", "--duration", "1"]) == 2
    assert cli.main(["synth", str(tmp_path / "bad2"), "--camera-pitch", "85", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "flight heights" in err and "camera pitch" in err
    assert cli.main(["eval-clips", str(tmp_path), "--variety", "wide"]) == 2
    assert cli.main(["eval-clips", "synthetic", "--imu-bias", "estimate", "--imu", "learned"]) == 2
    assert cli.main(["eval-clips", str(tmp_path), "--imu-bias", "zero"]) == 2
    err = capsys.readouterr().err
    assert "--variety shapes synthetic clips" in err and err.count("--imu-bias is for dataset clips") == 2
    assert cli.main(["synth", str(tmp_path / "low"), "--flight-z", "0.3", "0.5", "--camera-pitch", "25",
                     "--duration", "1", "--width", "96", "--height", "64", "--workers", "1", "--quiet"]) == 0
    from dvi_common.data.euroc import EurocSequence

    seq = EurocSequence(tmp_path / "low")
    assert seq.ground_truth.positions[:, 2].max() <= 0.5 + 1e-6
    capsys.readouterr()
    assert cli.main(["eval-clips", "synthetic", "--variety", "wide", "--clips", "1", "--iters", "1",
                     "--resolution", "64x48", "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["variety"] == "wide"
