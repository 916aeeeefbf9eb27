"""Brightness matching (frontend/brightness.py): the gain rule, the trained band, one gain per run in the
learned frontend, and dataset clips brought into the band as a run brings its frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dvi_common.data.types import PinholeCamera
from dvi_common.synth.generator import random_clip
from dvi_slam.dvi_run import frontend_config
from frontend.brightness import RENDERED_BRIGHTNESS_BAND, apply_gain, brightness_gain, trained_brightness_band
from frontend.dvi_frontend import DviFrontend, DviFrontendConfig
from frontend.net.config import TINY_NET
from frontend.net.model import DVINet

EUROC_EXCERPT = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_V1_01_excerpt"


def test_the_gain_brings_a_mean_to_the_nearer_edge_of_the_band():
    band = (0.2, 0.4)
    assert brightness_gain(0.3, band) == 1.0 and brightness_gain(0.2, band) == 1.0
    assert brightness_gain(0.8, band) == pytest.approx(0.5)
    assert brightness_gain(0.1, band) == pytest.approx(2.0)
    assert brightness_gain(0.0, band) == 1.0 and brightness_gain(float("nan"), band) == 1.0
    assert brightness_gain(0.8, None) == 1.0  # no band: as recorded
    assert brightness_gain(0.01, band) == 4.0  # a nearly black first frame is raised no further than GAIN_LIMITS
    raised = apply_gain(np.array([0.1, 0.6]), 2.0)
    assert np.allclose(raised, [0.2, 1.0])  # saturates at full scale


def test_the_band_is_the_checkpoints_brightness_range_or_the_renderers():
    assert trained_brightness_band({}) == RENDERED_BRIGHTNESS_BAND == trained_brightness_band(None)
    assert trained_brightness_band({"brightness_range": [0.15, 0.65]}) == (0.15, 0.65)
    assert trained_brightness_band({"data": "/data/tum"}) is None  # trained on recorded images: left as they are
    assert frontend_config(brightness="auto", train_config={"data": "/data/tum"}).brightness_band is None
    assert frontend_config(brightness="auto", train_config={"brightness_range": [0.1, 0.5]}).brightness_band == (0.1, 0.5)
    assert frontend_config(brightness="off").brightness_band is None
    with pytest.raises(ValueError, match="brightness"):
        frontend_config(brightness="bright")


def test_the_generator_still_renders_inside_the_rendered_band():
    means = np.array([random_clip(s, n_frames=2, width=160, height=96).images[0].mean() for s in range(20)])
    inside = (means >= RENDERED_BRIGHTNESS_BAND[0]) & (means <= RENDERED_BRIGHTNESS_BAND[1])
    assert inside.sum() >= 15, means  # the band is the 5th-95th percentile of 100 clips
    assert RENDERED_BRIGHTNESS_BAND[0] < np.median(means) < RENDERED_BRIGHTNESS_BAND[1]


class _Recorder(torch.nn.Module):
    """A real tiny network that keeps the images it was asked to encode."""

    def __init__(self):
        super().__init__()
        self.net = DVINet(TINY_NET).eval()
        self.cfg = self.net.cfg
        self.update = self.net.update
        self.seen: list[torch.Tensor] = []

    def encode(self, images, appearance=True):
        self.seen.append(images.clone())
        return self.net.encode(images, appearance)

    def correlation(self, *args):
        return self.net.correlation(*args)


def test_the_frontend_scales_a_run_by_the_first_frames_gain():
    cam = PinholeCamera("cam0", 64, 48, 50.0, 50.0, 31.5, 23.5)
    rng = np.random.default_rng(0)
    bright = rng.integers(180, 230, (48, 64)).astype(np.uint8)  # mean about 0.8
    dark = (bright // 4).astype(np.uint8)
    model = _Recorder()
    # max_skipped_frames 0: a frame four times darker than the one before would otherwise be passed over
    fe = DviFrontend(model, cam, DviFrontendConfig(keyframe_flow=0.0, brightness_band=(0.2, 0.4), max_skipped_frames=0))
    fe.add_frame(0, 0.0, bright)
    fe.add_frame(1, 0.1, dark)
    gain = 0.4 / (bright.mean() / 255.0)
    assert fe.gain == pytest.approx(gain, rel=1e-6)
    assert float(model.seen[0].mean()) == pytest.approx(0.4, rel=1e-4)
    assert torch.allclose(model.seen[1], torch.from_numpy(dark / 255.0 * gain).float()[None, None], atol=1e-6)
    plain = _Recorder()
    fe = DviFrontend(plain, cam, DviFrontendConfig(keyframe_flow=0.0))
    fe.add_frame(0, 0.0, bright)
    assert fe.gain is None and torch.allclose(plain.seen[0], torch.from_numpy(bright / 255.0).float()[None, None])


@pytest.mark.skipif(not EUROC_EXCERPT.is_dir(), reason=f"real EuRoC excerpt not found at {EUROC_EXCERPT}")
def test_dataset_clips_are_brought_into_the_band_unless_turned_off():
    from frontend.evaluate_clips import ClipEvalSettings, dataset_clips

    auto = dataset_clips(str(EUROC_EXCERPT), ClipEvalSettings(clips=1))[0]
    off = dataset_clips(str(EUROC_EXCERPT), ClipEvalSettings(clips=1, brightness="off"))[0]
    assert float(off.images[0].mean()) > 0.5  # the real frames are brighter than any rendered band ...
    assert float(auto.images[0].mean()) == pytest.approx(RENDERED_BRIGHTNESS_BAND[1], abs=0.01)  # ... brought to it
    assert torch.allclose(auto.G_gt, off.G_gt)
