"""Periodic validation during training (``validate_every``): clip pose error of the weights being trained, a
``val.csv`` row per check, and ``best.pt``, a copy of the checkpoint with the lowest mean error so far.

Why: with a batch of one clip, the weights wander. Measured on 48 validation clips, checkpoints 375-775
steps apart differed by 0.04 m of mean pose error, so the last checkpoint is a noisy pick. The clips are
the synthetic validation seeds (from ``VALIDATION_SEED_START``, never trained on, distinct from the
held-out seeds that are reported) or, with ``validate_data``, evenly spaced clips of a dataset folder.
The average weights are validated when the run keeps them (``ema_decay``).
"""

from __future__ import annotations

import csv
import os
import shutil
from pathlib import Path

import torch

from ..evaluate_clips import ClipEvalSettings, dataset_clips, evaluate_clips, synthetic_clips
from ..net.model import DVINet
from .data import VALIDATION_SEED_START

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
        if not self.path.is_file():
            return []
        with open(self.path) as fh:
            return list(csv.DictReader(fh))

    def truncate(self, step: int) -> None:
        """Drop rows after ``step`` (a resumed run re-validates them)."""
        rows = self.rows()
        kept = [r for r in rows if int(r["step"]) <= step]
        if len(kept) != len(rows):
            self._write(kept)

    def best(self) -> float:
        """Lowest mean pose error logged so far (inf if none)."""
        return min((float(r["pose_err_final"]) for r in self.rows()), default=float("inf"))

    def _write(self, rows: list[dict]) -> None:
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w", newline="") as fh:
            wr = csv.DictWriter(fh, fieldnames=VAL_FIELDS, extrasaction="ignore")
            wr.writeheader()
            wr.writerows(rows)
        os.replace(tmp, self.path)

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
        is_best = res["pose_err_final"] < self.best()
        self._write(self.rows() + [row])
        if is_best:
            tmp = self.out / "best.tmp"
            shutil.copyfile(checkpoint, tmp)
            os.replace(tmp, self.out / "best.pt")
        return {**row, "best": is_best}
