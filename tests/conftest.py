"""Shared pytest fixtures."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture
def float64():
    """Run a test with float64 as torch's default dtype, restoring the previous default afterwards (so other
    test modules are unaffected)."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture
def whole_and_resumed(tmp_path):
    """``run(cfg, first_steps) -> (whole, resumed, resumed_at)``: the same training run (tiny network, torch seed
    0, ``TrainConfig(**cfg)``) once uninterrupted in ``tmp_path/whole``, and once stopped after ``first_steps``
    and finished by a new Trainer resuming ``tmp_path/resumed``; ``resumed_at`` is the step it resumed at."""
    from frontend.net.config import TINY_NET
    from frontend.train.trainer import TrainConfig, Trainer

    def run(cfg: dict, first_steps: int):
        torch.manual_seed(0)
        whole = Trainer(tmp_path / "whole", TrainConfig(**cfg), TINY_NET)
        whole.run(progress=False)
        torch.manual_seed(0)
        Trainer(tmp_path / "resumed", TrainConfig(**cfg), TINY_NET).run(max_steps=first_steps, progress=False)
        resumed = Trainer(tmp_path / "resumed", TrainConfig(**cfg), TINY_NET)
        resumed_at = resumed.step
        resumed.run(progress=False)
        return whole, resumed, resumed_at

    return run
