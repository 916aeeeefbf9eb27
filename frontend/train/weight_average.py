"""Exponential moving average of the weights (training option ``ema_decay``).

With a batch of one clip, consecutive checkpoints differ by several centimetres of clip pose error on the
same validation clips: the raw weights wander around a basin. The average over the last ~1/(1-decay)
steps sits nearer its middle. It is kept beside the raw weights in every checkpoint (``"ema"``), advanced
after every optimiser step, and restored on resume, so a resumed run's average is the one an uninterrupted
run would have. Inference (:func:`checkpoint_weights`) and the next stage's ``init_from`` use it when it
is there.
"""

from __future__ import annotations

import torch

EMA_KEY = "ema"


EMA_UPDATES_KEY = "ema_updates"
WARMUP_STEPS = 10  # the decay ramps as (1 + n) / (WARMUP_STEPS + n) up to ``decay``
PAST_WARMUP = 1 << 30  # update count given to an average saved without one: the ramp is long over


class WeightAverage:
    """Shadow copy of a model's floating-point state (parameters and buffers), ``decay`` in (0, 1).

    The n-th update uses min(decay, (1 + n) / (WARMUP_STEPS + n)): a short run (a few hundred steps of stage 2 or 3)
    then averages its recent weights instead of staying near the weights it started from, which at 0.999
    would still hold 60 % of the average after 500 steps."""

    def __init__(self, model: torch.nn.Module, decay: float, updates: int = 0):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"ema_decay must lie in (0, 1) (0 turns it off), not {decay}")
        self.decay = decay
        self.updates = updates
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def current_decay(self) -> float:
        return min(self.decay, (1.0 + self.updates) / (WARMUP_STEPS + self.updates))

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        """shadow <- d * shadow + (1 - d) * weights with d = :meth:`current_decay` (integer buffers copied)."""
        d = self.current_decay()
        for k, v in model.state_dict().items():
            s = self.shadow[k]
            if s.is_floating_point():
                s.lerp_(v.detach(), 1.0 - d)
            else:
                s.copy_(v)
        self.updates += 1

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    def load_state_dict(self, state: dict[str, torch.Tensor], updates: int | None = None) -> None:
        """Restore a saved average (it must cover the same entries as the model) and its update count.
        ``updates`` None (an average saved before the count was kept): past the warm-up, at ``decay``."""
        missing = set(self.shadow) - set(state)
        extra = set(state) - set(self.shadow)
        if missing or extra:
            raise ValueError(f"weight average does not fit the model: missing {sorted(missing)[:3]}, "
                             f"unexpected {sorted(extra)[:3]}")
        for k, v in state.items():
            if v.shape != self.shadow[k].shape:
                raise ValueError(f"weight average {k}: shape {tuple(v.shape)}, model {tuple(self.shadow[k].shape)}")
            self.shadow[k].copy_(v)
        self.updates = updates if updates is not None else PAST_WARMUP


def checkpoint_weights(ck: dict, averaged: bool = True) -> dict[str, torch.Tensor]:
    """The state dict to run a checkpoint with: its weight average when it has one and ``averaged``, else the
    raw weights."""
    if averaged and ck.get(EMA_KEY) is not None:
        return ck[EMA_KEY]
    return ck["model"]
