"""The degraded-image test both frontends use (dvi_common.image_quality), on rendered flights."""

from __future__ import annotations

import numpy as np
import pytest

from dvi_common.data.types import PinholeCamera
from dvi_common.image_quality import DegradedFrameGate, image_quality, looks_degraded
from dvi_common.synth.generator import SynthConfig, SyntheticWorld
from dvi_common.synth.image_faults import FAULT_MODES, degrade
from frontend.dvi_frontend import DviFrontend, DviFrontendConfig
from frontend.net.config import TINY_NET
from frontend.net.model import DVINet

W, H = 160, 96  # the frontend tests' size (a blur streak of 6-16 px)
QUALITY_SIZE = (320, 192)  # the learned system's run size: a blur streak of 4-10 % of the width is 13-32 px there


def _flight(motion: str, n: int, seed: int = 5, size=(W, H)) -> list[np.ndarray]:
    world = SyntheticWorld(SynthConfig(seed=seed, motion=motion, width=size[0], height=size[1],
                                       duration=n / 20.0 + 0.5))
    return [world.render_frame(i, float(t))[0][0] for i, t in enumerate(world.frame_times()[:n])]


def _spoil(image: np.ndarray, mode: str, seed: int = 0) -> np.ndarray:
    out = degrade(image.astype(np.float32) / 255.0, mode, np.random.default_rng(seed))
    return np.round(out * 255).astype(np.uint8)


def test_consecutive_frames_never_look_degraded_and_spoiled_ones_do():
    for motion in ("slow", "fast"):
        frames = _flight(motion, 12, size=QUALITY_SIZE)
        q = [image_quality(f) for f in frames]
        assert not any(looks_degraded(b, a) for a, b in zip(q, q[1:])), motion
        for k, mode in enumerate(FAULT_MODES * 3):
            spoiled = image_quality(_spoil(frames[k + 1], mode, k))
            assert looks_degraded(spoiled, q[k]), (motion, mode)
    q = image_quality(np.zeros(frames[0].shape, np.uint8))  # black: finite, and far darker than any lit frame
    assert q.mean_grey == 0.0 and looks_degraded(q, image_quality(frames[0]))
    assert not looks_degraded(image_quality(frames[0]), image_quality(frames[0]))


def test_the_learned_frontend_passes_over_degraded_frames_two_at_most():
    frames = _flight("slow", 6)
    cam = PinholeCamera("cam0", W, H, 50.0, 50.0, (W - 1) / 2, (H - 1) / 2)
    fe = DviFrontend(DVINet(TINY_NET).eval(), cam, DviFrontendConfig(keyframe_flow=0.0))
    assert fe.add_frame(0, 0.0, frames[0])
    kept = [fe.add_frame(i, 0.05 * i, _spoil(frames[i], "dark", i)) for i in (1, 2, 3)]
    assert kept == [False, False, True]  # the third in a row is taken as it is (keyframe_flow 0: a keyframe)
    assert fe.skipped_total == 2 and [k.frame for k in fe.keyframes] == [0, 3]
    # frame 3 was taken only because of the cap: the lit frame 4 looks sound against the lit reference, so it is taken
    assert fe.add_frame(4, 0.2, frames[4]) and fe.skipped_total == 2
    off = DviFrontend(DVINet(TINY_NET).eval(), cam, DviFrontendConfig(keyframe_flow=0.0, max_skipped_frames=0))
    off.add_frame(0, 0.0, frames[0])
    assert off.add_frame(1, 0.05, _spoil(frames[1], "blur")) and off.skipped_total == 0


@pytest.mark.parametrize("mode", FAULT_MODES)
def test_a_passed_over_frame_leaves_the_graph_as_it_was(mode):
    frames = _flight("fast", 4)
    cam = PinholeCamera("cam0", W, H, 50.0, 50.0, (W - 1) / 2, (H - 1) / 2)
    fe = DviFrontend(DVINet(TINY_NET).eval(), cam, DviFrontendConfig(keyframe_flow=0.0))
    fe.add_frame(0, 0.0, frames[0])
    fe.add_frame(1, 0.05, frames[1])
    edges = set(fe.hidden)
    assert fe.add_frame(2, 0.1, _spoil(frames[2], mode)) is False
    assert set(fe.hidden) == edges and fe.keyframe_flow is None
    assert fe.add_frame(3, 0.15, frames[3]) and fe.keyframes[-1].frame == 3


def test_the_gate_costs_no_good_frame_after_a_burst_and_takes_a_lasting_change_of_light():
    lit = image_quality(_flight("slow", 1, size=QUALITY_SIZE)[0])
    dark = image_quality(_spoil(_flight("slow", 1, size=QUALITY_SIZE)[0], "dark"))
    gate = DegradedFrameGate(max_run=2)
    burst = [gate.pass_over(q) for q in [lit, dark, dark, dark, lit, lit]]
    assert burst == [False, True, True, False, False, False]  # 2 passed over, the 3rd taken, then lit again at once
    assert gate.total == 2 and gate.reference == lit and gate.forced is None
    gate = DegradedFrameGate(max_run=2)
    lasting = [gate.pass_over(q) for q in [lit, dark, dark, dark, dark, dark]]
    assert lasting == [False, True, True, False, False, False] and gate.reference == dark
    assert not DegradedFrameGate(max_run=0).pass_over(dark) and DegradedFrameGate().pass_over(lit) is False
    gate = DegradedFrameGate()
    gate.pass_over(lit)
    assert gate.pass_over(dark, suspect=False) is False and gate.reference == lit  # taken, the reference kept
    with pytest.raises(ValueError):
        DegradedFrameGate(max_run=-1)


def test_the_gate_says_when_a_lasting_change_of_light_is_confirmed():
    lit = image_quality(_flight("slow", 1, size=QUALITY_SIZE)[0])
    dark = image_quality(_spoil(_flight("slow", 1, size=QUALITY_SIZE)[0], "dark"))
    blurred = image_quality(_spoil(_flight("slow", 1, size=QUALITY_SIZE)[0], "blur"))
    gate = DegradedFrameGate(max_run=2)
    changed = []
    for q in [lit, dark, dark, dark, dark, dark]:
        gate.pass_over(q)
        changed.append(gate.light_changed)
    assert changed == [False, False, False, False, True, False]  # the 4th dark frame confirms the forced 3rd
    gate = DegradedFrameGate(max_run=2)
    changed = []
    for q in [lit, dark, dark, dark, lit]:  # a burst: the lit frame after the forced one is no change of light
        gate.pass_over(q)
        changed.append(gate.light_changed)
    assert not any(changed)
    gate = DegradedFrameGate(max_run=2)
    for q in [lit, blurred, blurred, blurred, blurred]:  # a lasting loss of sharpness keeps the light
        gate.pass_over(q)
        assert not gate.light_changed
    gate = DegradedFrameGate(max_run=0)  # nothing passed over: forced at once, confirmed by the next frame
    changed = []
    for q in [lit, dark, dark, dark]:
        assert not gate.pass_over(q)
        changed.append(gate.light_changed)
    assert changed == [False, False, True, False]
    gate = DegradedFrameGate(max_run=2)  # frames not suspect (the classic frontend's tracks survived) are taken
    changed = []
    for q in [lit, dark, dark]:
        assert not gate.pass_over(q, suspect=False)
        changed.append(gate.light_changed)
    assert changed == [False, False, True]


def test_a_dark_first_frame_does_not_fix_the_learned_frontends_brightness_gain_for_the_run():
    """A camera whose first frame is badly exposed (auto-exposure still settling): the gain that first frame
    fixed is fixed again once the gate confirms the light has changed, at frame 4 and not before. The band
    sits above the renders' brightness, so every frame's own gain differs from 1 and from the others'."""
    from frontend.brightness import brightness_gain

    frames = _flight("slow", 6)
    cam = PinholeCamera("cam0", W, H, 50.0, 50.0, (W - 1) / 2, (H - 1) / 2)
    band = (0.3, 0.9)

    def own_gain(image):
        return brightness_gain(float((image.astype(np.float32) / 255.0).mean()), band)

    assert len({own_gain(f) for f in frames}) == len(frames) and all(own_gain(f) > 1.05 for f in frames)
    fe = DviFrontend(DVINet(TINY_NET).eval(), cam, DviFrontendConfig(keyframe_flow=0.0, brightness_band=band))
    dark0 = _spoil(frames[0], "dark")
    assert fe.add_frame(0, 0.0, dark0)
    first_gain = fe.gain
    assert first_gain == own_gain(dark0) and first_gain > 2 * own_gain(frames[0])
    kept = [fe.add_frame(i, 0.05 * i, frames[i]) for i in range(1, 4)]
    assert kept == [False, False, True] and fe.gain == first_gain  # 2 passed over; 3 forced, maybe a burst's last
    assert fe.add_frame(4, 0.2, frames[4]) and fe.gain == own_gain(frames[4])  # 4 confirms the change of light
    assert fe.add_frame(5, 0.25, frames[5]) and fe.gain == own_gain(frames[4])  # and it holds
    steady = DviFrontend(DVINet(TINY_NET).eval(), cam, DviFrontendConfig(keyframe_flow=0.0, brightness_band=band))
    for i in range(6):  # a sound start and a burst of 3 dark frames: the first frame's gain stays
        steady.add_frame(i, 0.05 * i, frames[i] if i not in (2, 3, 4) else _spoil(frames[i], "dark", i))
        assert steady.gain == own_gain(frames[0]), i
    none = DviFrontend(DVINet(TINY_NET).eval(), cam, DviFrontendConfig(keyframe_flow=0.0, brightness_band=band,
                                                                       max_skipped_frames=0))
    none.add_frame(0, 0.0, dark0)
    none.add_frame(1, 0.05, frames[1])  # no pass-over: taken at once, forced
    assert none.gain == first_gain
    none.add_frame(2, 0.1, frames[2])  # confirms at once
    assert none.gain == own_gain(frames[2])
