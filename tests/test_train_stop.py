"""Stopping a training run by signal: the step in progress finishes and its checkpoint is written."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
import torch
import yaml


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_training_after_the_step_with_a_checkpoint(tmp_path, sig):
    """SIGTERM, or SIGINT in a job that a non-interactive shell started in the background (which ignores
    SIGINT), ends ``dvi-slam train`` cleanly: exit 0, and last.pt holds the last step that log.csv lists."""
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({
        "net": {"fdim": 16, "hidden": 16, "cdim": 16, "corr_levels": 2, "corr_radius": 2, "adim": 4,
                "unet_base": 8, "enc_base": 8},
        "train": {"width": 64, "height": 48, "frames": 7, "iters": 2, "edge_radius": 1, "steps": 10_000,
                  "checkpoint_every": 10_000, "validate_every": 0, "ema_decay": 0}}))
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "dvi_slam.cli", "train", "--stage", "1", "--config", str(cfg),
                             "--out", str(out), "--threads", "1", "--quiet", "--no-plot"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        deadline = time.time() + 240
        while not ((out / "log.csv").is_file() and len((out / "log.csv").read_text().splitlines()) >= 3):
            assert proc.poll() is None and time.time() < deadline, proc.communicate()[1]
            time.sleep(0.2)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stop requested: checkpoint written" in err
    steps = [int(line.split(",")[0]) for line in (out / "log.csv").read_text().splitlines()[1:]]
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ck["step"] == steps[-1] >= 2


def _rank_answer(rank: int, init: str, flags: tuple[bool, bool], out: str) -> None:
    import torch.distributed as dist

    from frontend.train.trainer import any_rank

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=2)
    try:
        answer = any_rank(flags[rank], torch.device("cpu"), True)
    finally:
        dist.destroy_process_group()
    with open(f"{out}.{rank}", "w") as f:
        f.write(str(answer))


@pytest.mark.parametrize("flags", [(False, True), (True, False), (False, False)])
def test_a_stop_asked_on_any_rank_stops_every_rank(tmp_path, flags):
    """Two gloo ranks: when one rank was signalled, both decide to stop, so neither waits in an all-reduce
    the other never joins."""
    import torch.multiprocessing as mp

    out = str(tmp_path / "answer")
    mp.spawn(_rank_answer, args=(f"file://{tmp_path / 'rendezvous'}", flags, out), nprocs=2, join=True)
    answers = [open(f"{out}.{r}").read() for r in range(2)]
    assert answers == [str(any(flags))] * 2
