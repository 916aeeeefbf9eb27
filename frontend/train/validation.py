"""Periodic validation during training (``validate_every``): clip pose error of the weights being trained, a
``val.csv`` row per check, and ``best.pt``, a copy of the checkpoint with the lowest mean error so far.

Why: with a batch of one clip, the weights wander. Measured on 48 validation clips, checkpoints 375-775
steps apart differed by 0.04 m of mean pose error, so the last checkpoint is a noisy pick. The clips are
the synthetic validation seeds (from ``VALIDATION_SEED_START``, never trained on, distinct from the
held-out seeds that are reported) or, with ``validate_data``, evenly spaced clips of a dataset folder.
The average weights are validated when the run keeps them (``ema_decay``).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import torch

from ..evaluate_clips import ClipEvalSettings, dataset_clips, evaluate_clips, synthetic_clips
from ..net.model import DVINet
from .data import VALIDATION_SEED_START
from .step_log import read_rows, truncate_rows, write_rows

VAL_FIELDS = ("step", "pose_err_init", "pose_err_final", "pose_err_final_median", "flow_epe_final", "averaged")


class Validator:
    """Validation clips (built once) and the run's validation log ``out/val.csv``.

    settings: the clip settings (size, graph, iterations and factors as trained); data: ``synthetic`` or a
    dataset folder."""

    def __init__(self, out: Path, settings: ClipEvalSettings, data: str = "synthetic"):
        self.out = Path(out)
        self.settings = settings
        self.clips = (synthetic_clips(settings, VALIDATION_SEED_START) if data == "synthetic"
                      else dataset_clips(data, settings))
        self.path = self.out / "val.csv"

    def rows(self) -> list[dict]:
        return read_rows(self.path)[0]

    def truncate(self, step: int) -> None:
        """Drop rows after ``step`` (a resumed run re-validates them)."""
        truncate_rows(self.path, step, VAL_FIELDS)

    def check(self, probe: DVINet, state: dict[str, torch.Tensor], step: int, averaged: bool,
              checkpoint: Path, device: torch.device) -> dict:
        """Validate ``state`` at ``step``, loaded into ``probe`` (a network the caller gives up, on ``device``):
        append to ``val.csv``; when it is the best so far, copy ``checkpoint`` (already written for this step)
        to ``best.pt``. Returns the row, with ``best`` True/False."""
        probe.load_state_dict(state)
        probe.eval()
        res = evaluate_clips(probe, self.clips, self.settings, device=str(device))
        row = {"step": step, "pose_err_init": round(res["pose_err_init"], 5),
               "pose_err_final": round(res["pose_err_final"], 5),
               "pose_err_final_median": round(res["pose_err_final_median"], 5),
               "flow_epe_final": round(res.get("flow_epe_final", float("nan")), 4), "averaged": int(averaged)}
        rows = self.rows()
        is_best = res["pose_err_final"] < min((float(r["pose_err_final"]) for r in rows), default=float("inf"))
        write_rows(self.path, rows + [row], VAL_FIELDS)
        if is_best:
            tmp = self.out / "best.tmp"
            shutil.copyfile(checkpoint, tmp)
            os.replace(tmp, self.out / "best.pt")
        return {**row, "best": is_best}
