"""Injected camera-frame defects (training / evaluation option ``vision_fault``)."""

from __future__ import annotations

import numpy as np
import pytest

from dvi_common.synth.image_faults import BRIGHT_GAIN, DARK_GAIN, degrade, motion_blur
from frontend.train.data import synthetic_clip
from frontend.train.vision_fault import VISION_FAULT_MODES, with_vision_fault


def _texture(h=48, w=64, seed=0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.1, 0.6, (h, w)).astype(np.float32)


def test_motion_blur_smears_along_its_angle_only():
    img = np.zeros((31, 31), np.float32)
    img[15, 15] = 1.0
    horizontal = motion_blur(img, 9, 0.0)
    assert horizontal.sum() == pytest.approx(1.0, rel=1e-5)  # energy kept
    assert np.count_nonzero(horizontal[15]) == 9 and np.count_nonzero(horizontal) == 9
    vertical = motion_blur(img, 9, np.pi / 2)
    assert np.count_nonzero(vertical[:, 15]) == 9 and np.count_nonzero(vertical) == 9
    flat = np.full((20, 20), 0.3, np.float32)
    assert np.allclose(motion_blur(flat, 7, 0.7), 0.3, atol=1e-6)


def test_each_defect_does_what_it_says():
    img = _texture()
    rng = np.random.default_rng(1)
    blurred = degrade(img, "blur", rng)
    grad = lambda x: float(np.abs(np.diff(x, axis=1)).mean() + np.abs(np.diff(x, axis=0)).mean())  # noqa: E731
    assert grad(blurred) < 0.5 * grad(img) and blurred.mean() == pytest.approx(img.mean(), abs=0.01)
    dark = degrade(img, "dark", rng)
    assert DARK_GAIN[0] * 0.5 < dark.mean() / img.mean() < DARK_GAIN[1] * 1.5
    assert np.allclose(dark * 255, np.round(dark * 255), atol=1e-4)  # 8-bit quantised, as a camera delivers it
    bright = degrade(img, "bright", rng)
    assert bright.max() == 1.0 and bright.mean() > min(BRIGHT_GAIN) * img.mean() * 0.6
    for out in (blurred, dark, bright):
        assert out.dtype == np.float32 and out.shape == img.shape and 0.0 <= out.min() and out.max() <= 1.0
    with pytest.raises(ValueError, match="mode"):
        degrade(img, "fog", rng)


def test_one_free_frame_is_degraded_and_the_input_is_left_alone():
    images = np.stack([_texture(seed=s) for s in range(5)])
    before = images.copy()
    seen_frames, seen_modes = set(), set()
    for s in range(40):
        out, k, mode = with_vision_fault(images, 2, np.random.default_rng(s))
        assert np.array_equal(images, before)
        changed = [j for j in range(5) if not np.array_equal(out[j], images[j])]
        assert changed == [k] and 2 <= k <= 4 and mode in VISION_FAULT_MODES
        seen_frames.add(k)
        seen_modes.add(mode)
    assert seen_frames == {2, 3, 4} and seen_modes == set(VISION_FAULT_MODES)
    for bad in (0, 5):
        with pytest.raises(ValueError, match="first_free"):
            with_vision_fault(images, bad, np.random.default_rng(0))


def test_synthetic_clip_faults_follow_the_seed_and_touch_only_their_frame():
    kw = dict(n_frames=4, edge_radius=1, n_fixed=1, with_imu=True)
    clean = synthetic_clip(13, 64, 48, **kw)
    assert clean.vision_fault_frame is None and clean.vision_fault_mode is None
    a = synthetic_clip(13, 64, 48, vision_fault=1.0, **kw)
    b = synthetic_clip(13, 64, 48, vision_fault=1.0, **kw)
    k = a.vision_fault_frame
    assert k is not None and 1 <= k <= 3 and (b.vision_fault_frame, b.vision_fault_mode) == (k, a.vision_fault_mode)
    assert np.array_equal(a.images.numpy(), b.images.numpy())
    for j in range(4):
        same = np.array_equal(a.images[j].numpy(), clean.images[j].numpy())
        assert same == (j != k)
    # the truth is untouched: poses, depths, IMU
    assert np.array_equal(a.G_gt.numpy(), clean.G_gt.numpy()) and np.array_equal(a.disps_gt.numpy(), clean.disps_gt.numpy())
    assert all(np.array_equal(np.asarray(x.dR), np.asarray(y.dR)) for x, y in zip(a.imu.deltas, clean.imu.deltas))
    # the fault's own draw: a probability of 0 < p < 1 faults some seeds and not others
    faulted = [synthetic_clip(s, 64, 48, vision_fault=0.5, **kw).vision_fault_frame is not None for s in range(20, 30)]
    assert any(faulted) and not all(faulted)
    with pytest.raises(ValueError, match="vision_fault"):
        synthetic_clip(13, 64, 48, vision_fault=1.5, **kw)


def test_a_training_step_draws_the_degraded_frame_and_a_resume_keeps_the_option(tmp_path):
    import torch

    from frontend.net.config import TINY_NET
    from frontend.train.trainer import TrainConfig, Trainer

    cfg = dict(stage=1, steps=1, width=64, height=48, frames=3, iters=2, edge_radius=1, lr=1e-4, checkpoint_every=1)
    tr = Trainer(tmp_path / "run", TrainConfig(**cfg, vision_fault=1.0), TINY_NET)
    assert np.isfinite(tr.train_step()["loss"])
    tr.run(max_steps=1, progress=False)
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=False)["train_config"]["vision_fault"] == 1.0
    resumed = Trainer(tmp_path / "run", TrainConfig(**{**cfg, "steps": 2}), TINY_NET)  # asked for 0: the run's 1 wins
    assert resumed.cfg.vision_fault == 1.0
    with pytest.raises(ValueError, match="vision_fault"):
        TrainConfig(stage=1, vision_fault=-0.1)
    with pytest.raises(ValueError, match="vision_fault"):
        Trainer(tmp_path / "data", TrainConfig(**cfg, vision_fault=0.5, data=str(tmp_path)), TINY_NET)


def test_clip_evaluation_reports_the_frames_a_degraded_one_leaves(tmp_path):
    import torch

    from frontend.evaluate_clips import ClipEvalSettings, evaluate_clips, pose_err_without_frame, synthetic_clips
    from frontend.net.config import TINY_NET
    from frontend.net.model import DVINet

    G_gt = torch.eye(4).repeat(4, 1, 1)
    G = G_gt.clone()
    G[3, :3, 3] = torch.tensor([0.3, 0.0, 0.4])  # frame 3 is 0.5 m off, frame 2 exact
    assert pose_err_without_frame(G, G_gt, 2, 3) == pytest.approx(0.0, abs=1e-7)
    assert pose_err_without_frame(G, G_gt, 2, 2) == pytest.approx(0.5, rel=1e-6)
    assert np.isnan(pose_err_without_frame(G, G_gt, 3, 3))
    s = ClipEvalSettings(clips=2, frames=4, iters=2, width=64, height=48, edge_radius=1, vision_fault=1.0)
    clips = synthetic_clips(s)
    torch.manual_seed(0)
    res = evaluate_clips(DVINet(TINY_NET).eval(), clips, s)
    assert res["vision_faults"] == 2 and np.isfinite(res["pose_err_final_other_frames"])
    assert all("pose_err_final_other_frames" in row for row in res["per_clip"])
    clean = evaluate_clips(DVINet(TINY_NET).eval(), synthetic_clips(ClipEvalSettings(**{**s.__dict__, "vision_fault": 0.0})), s)
    assert "vision_faults" not in clean


def _asl_camera(root, n=20, dt_ns=50_000_000):
    import cv2

    data = root / "mav0" / "cam0" / "data"
    data.mkdir(parents=True)
    rows = ["#timestamp [ns],filename"]
    for k in range(n):
        t = 1_000_000_000 + k * dt_ns
        cv2.imwrite(str(data / f"{t}.png"), (_texture(seed=k) * 255).astype(np.uint8))
        rows.append(f"{t},{t}.png")
    (root / "mav0" / "cam0" / "data.csv").write_text("\n".join(rows) + "\n")
    (root / "mav0" / "imu0").mkdir()
    (root / "mav0" / "imu0" / "data.csv").write_text("#t,w,a\n1,0,0\n")
    return data


def test_a_faulted_sequence_copy_degrades_its_drawn_frames_only(tmp_path):
    import csv

    from dvi_common.synth.image_faults import FAULTS_FILE, fault_asl_frames

    src_data = _asl_camera(tmp_path / "src")
    before = {p.name: p.read_bytes() for p in src_data.iterdir()}
    faults = fault_asl_frames(tmp_path / "src", tmp_path / "dst", 0.25, seed=3, spared_start_s=0.3)
    # a quarter of the 20 frames, drawn from the 13 after the spared 0.3 s
    assert len(faults) == 5 and all(t > 1_300_000_000 for t, _ in faults)
    assert {p.name: p.read_bytes() for p in src_data.iterdir()} == before  # the source is untouched
    dst_data = tmp_path / "dst" / "mav0" / "cam0" / "data"
    changed = {int(p.stem) for p in dst_data.iterdir() if p.read_bytes() != before[p.name]}
    assert changed == {t for t, _ in faults}
    assert (tmp_path / "dst" / "mav0" / "imu0" / "data.csv").read_text() == "#t,w,a\n1,0,0\n"
    with open(tmp_path / "dst" / FAULTS_FILE) as f:
        listed = [(int(r[0]), r[1]) for r in csv.reader(f) if not r[0].startswith("#")]
    assert listed == faults
    assert fault_asl_frames(tmp_path / "src", tmp_path / "again", 0.25, seed=3, spared_start_s=0.3) == faults
    assert len(fault_asl_frames(tmp_path / "src", tmp_path / "all", 1.0, spared_start_s=0.3)) == 13  # capped
    with pytest.raises(FileExistsError):
        fault_asl_frames(tmp_path / "src", tmp_path / "dst", 0.25)
    with pytest.raises(ValueError, match="fraction"):
        fault_asl_frames(tmp_path / "src", tmp_path / "other", 1.5)
    with pytest.raises(FileNotFoundError):
        fault_asl_frames(tmp_path / "nothing", tmp_path / "other", 0.1)
    (src_data / "1500000000.png").write_bytes(b"not a png")  # a corrupt image drawn for a fault: a clear error
    with pytest.raises(ValueError, match="readable"):
        fault_asl_frames(tmp_path / "src", tmp_path / "corrupt", 1.0)


def test_a_copy_with_its_first_frames_degraded(tmp_path):
    """The auto-exposure start of bench_frame_faults.py --first-frames: the first frames by time, one mode."""
    import cv2

    from dvi_common.synth.image_faults import fault_first_frames

    src_data = _asl_camera(tmp_path / "src")
    faults = fault_first_frames(tmp_path / "src", tmp_path / "dst", 2, "dark")
    assert faults == [(1_000_000_000, "dark"), (1_050_000_000, "dark")]
    dst_data = tmp_path / "dst" / "mav0" / "cam0" / "data"
    for t in (1_000_000_000, 1_050_000_000, 1_100_000_000):
        before = cv2.imread(str(src_data / f"{t}.png"), cv2.IMREAD_GRAYSCALE).astype(float)
        after = cv2.imread(str(dst_data / f"{t}.png"), cv2.IMREAD_GRAYSCALE).astype(float)
        assert (after.mean() < 0.2 * before.mean()) == (t < 1_100_000_000)
    with pytest.raises(ValueError, match="mode"):
        fault_first_frames(tmp_path / "src", tmp_path / "x", 1, "foggy")
    with pytest.raises(ValueError, match="count"):
        fault_first_frames(tmp_path / "src", tmp_path / "x", 21, "dark")
    with pytest.raises(FileExistsError):
        fault_first_frames(tmp_path / "src", tmp_path / "dst", 1, "dark")


def test_the_defect_draws_are_pinned():
    """A change to the defects or their draws would silently change the vision_fault training data of a resumed
    run (checkpoints/stage1_320l_vf was trained on these): the frames and modes drawn for six held-out seeds,
    and each defect's output on a fixed image, are pinned (statistics, not bytes: filters may round differently
    on other CPUs)."""
    drawn = [(c.vision_fault_frame, c.vision_fault_mode) for c in
             (synthetic_clip(seed, 96, 64, n_fixed=1, with_imu=True, vision_fault=1.0)
              for seed in range(10_000_000, 10_000_006))]
    assert drawn == [(6, "blur"), (4, "bright"), (5, "dark"), (1, "dark"), (5, "blur"), (1, "blur")]
    img = np.random.default_rng(0).uniform(0.1, 0.6, (48, 64)).astype(np.float32)
    pinned = {"blur": (0.348826, 0.064238), "dark": (0.028391, 0.015914), "bright": (0.93262, 0.141794)}
    for mode, (mean, std) in pinned.items():
        out = degrade(img, mode, np.random.default_rng(1))
        assert float(out.mean()) == pytest.approx(mean, abs=2e-5) and float(out.std()) == pytest.approx(std, abs=2e-5)
