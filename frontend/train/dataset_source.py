"""Training clips from recorded sequences with ground-truth poses and depth (TartanAir, TUM RGB-D, ETH3D,
our synthetic ASL output), as an alternative to the generator.

Clip k of a run is drawn from ``seed + k`` (sequence, start, target flow), so resuming at step k
reproduces the data stream, as with synthetic clips. Frames are spaced like the generator's clips: the
smallest step whose mean consecutive flow (from the first frame's depth and the ground-truth poses)
reaches a target drawn from ``flow_range`` (default ``CLIP_MEAN_FLOW_GRID_PX``; the training option of that name).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from dvi_common.data.open import detect_format, open_sequence
from dvi_common.errors import DataError
from dvi_common.geometry import interpolate_poses
from dvi_common.synth.generator import (CLIP_MEAN_FLOW_GRID_PX, FLOW_GRID_STRIDE, MAX_CLIP_FRAME_STEP,
                                        pick_frame_step, probe_points)

from ..evaluate_clips import frames_with_ground_truth, sequence_clip
from .data import ClipTensors

log = logging.getLogger(__name__)
SAMPLER_STREAM = 104_729  # mixes into the clip seed so dataset draws differ from synthetic-world seeds


def sequence_folders(root: str | Path) -> list[Path]:
    """``root`` itself if it is a dataset folder, else its immediate sub-folders that are (sorted)."""
    root = Path(root)
    try:
        detect_format(root)
        return [root]
    except DataError:
        pass
    if not root.is_dir():
        raise DataError("training data must be 'synthetic' or a dataset folder (or a folder of them)", root)
    found = []
    for p in sorted(root.iterdir()):
        try:
            detect_format(p)
            found.append(p)
        except DataError:
            continue
    if not found:
        raise DataError("no dataset folder (EuRoC ASL, TartanAir, TUM RGB-D) here or one level down", root)
    return found


class DatasetClipSampler:
    """Random training clips over one or more sequences (mono, first camera, resized to width x height)."""

    def __init__(self, root: str | Path, width: int, height: int, n_frames: int = 7, edge_radius: int = 2,
                 flow_range: tuple[float, float] = CLIP_MEAN_FLOW_GRID_PX):
        self.width, self.height, self.n_frames = width, height, n_frames
        self.edge_radius, self.flow_range = edge_radius, flow_range
        self.seqs, self.usable, self.T_wc = [], [], []
        for path in sequence_folders(root):
            seq = open_sequence(path, stereo=False, resolution=(width, height))
            ok = frames_with_ground_truth(seq, path)
            if len(ok) < n_frames:
                log.warning("%s: only %d frames with ground truth, skipped", path, len(ok))
                continue
            if seq.frame(int(ok[0])).depth is None:
                raise DataError("training needs ground-truth depth (for the flow loss)", path)
            gt = seq.ground_truth
            self.seqs.append((seq, path))
            self.usable.append(ok)
            self.T_wc.append(interpolate_poses(seq.frame_times[ok], gt.t, gt.T) @ seq.camera.T_bc)
        if not self.seqs:
            raise DataError(f"no sequence with at least {n_frames} ground-truth frames", root)

    def clip(self, seed: int, n_fixed: int = 2, with_imu: bool = False) -> ClipTensors:
        """The clip for ``seed`` (deterministic)."""
        rng = np.random.default_rng([seed, SAMPLER_STREAM])
        s = int(rng.integers(len(self.seqs)))
        (seq, path), ok, T_wc = self.seqs[s], self.usable[s], self.T_wc[s]
        n = self.n_frames
        start = int(rng.integers(0, len(ok) - n + 1))
        stop = min(len(ok), start + (n - 1) * MAX_CLIP_FRAME_STEP + 1)
        target_px = float(rng.uniform(*self.flow_range)) * FLOW_GRID_STRIDE
        cam = seq.camera
        depth0 = seq.frame(int(ok[start])).depth
        step = pick_frame_step(probe_points(depth0, cam.K, T_wc[start]), cam.K, T_wc[start:stop], n, target_px,
                               self.width, self.height)
        idx = ok[start + np.arange(n) * step]
        # zero bias, as the synthetic training clips (a calibrated IMU) and as before eval-clips learned to
        # use the ground truth's (IMU_BIAS_MODES): runs on recorded data stay as they were
        return sequence_clip(seq, idx, n_fixed, self.edge_radius, with_imu, path, bias_at=lambda t: None)
