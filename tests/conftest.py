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


@pytest.fixture
def bench_on_tiny_checkpoint(tmp_path):
    """``run(script, clips, extra=()) -> dict``: the JSON that ``launch_scripts/<script>`` writes for a one-step
    stage-1 checkpoint of the tiny network (64x48, 7 frames, torch seed 0), run as a subprocess with
    ``--clips clips`` (omitted when None) and the arguments ``extra``."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    from frontend.net.config import TINY_NET
    from frontend.train.trainer import TrainConfig, Trainer

    def run(script: str, clips: int | None, extra: tuple[str, ...] = ()) -> dict:
        cfg = TrainConfig(stage=1, steps=1, width=64, height=48, frames=7, iters=2, edge_radius=1)
        torch.manual_seed(0)
        Trainer(tmp_path / "run", cfg, TINY_NET).run(progress=False)
        path = Path(__file__).resolve().parents[1] / "launch_scripts" / script
        out = tmp_path / f"{Path(script).stem}.json"
        args = ([] if clips is None else ["--clips", str(clips)]) + list(extra)
        r = subprocess.run([sys.executable, str(path), "--weights", str(tmp_path / "run" / "last.pt"), *args,
                            "--out", str(out)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        return json.loads(out.read_text())

    return run
