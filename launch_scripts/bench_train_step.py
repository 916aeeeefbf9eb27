"""Benchmark: seconds per training step of the default (CPU) model, forward + backward + optimiser.

Also the median of each phase (clip generation, forward, backward, optimiser).

Usage: python launch_scripts/bench_train_step.py [--config configs/train_cpu.yaml] [--steps 10]
       [--threads 2] [--stage 1] [--init-from CKPT] [--autocast off|bf16] [--resolution WxH]
       [--out logs/bench_train_step.json] [--count-flops]
The first two steps (allocation warm-up) are excluded from the median. ``--count-flops`` runs one more step
under the torch profiler and reports the forward pass's floating-point operations (the profiler counts the
convolutions and matrix products) and the host's matrix-product rate at the same thread count, which bound
what any implementation of the same step can reach on that host.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from dvi_slam.resolution import parse_resolution
from frontend.clip_solver import clip_edges, resolve_net_dtype
from frontend.net.config import net_config_from
from frontend.train.trainer import Trainer, load_config_file, train_config_from

WARMUP_STEPS = 2
MATMUL_SIZE = 1024  # square float32 product timed for the host's rate
MATMUL_REPEATS = 20


def forward_gflop(trainer: Trainer) -> float:
    """GFLOP of one training step's forward pass as the torch profiler counts them (one extra step)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        trainer.train_step()
        trainer.step += 1
    return sum(e.flops for e in prof.key_averages()) / 1e9


def matmul_gflops() -> float:
    """The host's float32 rate (GFLOP/s) on a square matrix product at the current thread count."""
    a = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
    b = torch.randn(MATMUL_SIZE, MATMUL_SIZE)
    a @ b  # warm-up
    t0 = time.perf_counter()
    for _ in range(MATMUL_REPEATS):
        a @ b
    return 2 * MATMUL_SIZE ** 3 * MATMUL_REPEATS / (time.perf_counter() - t0) / 1e9


SPEED_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")  # the vector units the step's kernels can use


def cpu_model() -> str:
    """The host CPU's model name and which of ``SPEED_FLAGS`` it has (``/proc/cpuinfo``; the platform's
    processor string elsewhere)."""
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or "unknown"
    name = next((ln.split(":", 1)[1].strip() for ln in info if ln.startswith("model name")), "unknown")
    flags = set(next((ln.split(":", 1)[1].split() for ln in info if ln.startswith("flags")), []))
    return f"{name} ({' '.join(f for f in SPEED_FLAGS if f in flags) or 'none of ' + '/'.join(SPEED_FLAGS)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/train_cpu.yaml")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--stage", type=int, default=1)
    ap.add_argument("--init-from", default=None, help="checkpoint to start from (stages 2-3 need one)")
    ap.add_argument("--autocast", default=None, help="override the config's autocast (off | bf16)")
    ap.add_argument("--resolution", type=parse_resolution, default=None,
                    help="WxH clips instead of the config's size, e.g. 320x192")
    ap.add_argument("--out", default="logs/bench_train_step.json")
    ap.add_argument("--count-flops", action="store_true",
                    help="also count the forward pass's FLOPs (one profiled step) and time the host's matmul rate")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    net_d, train_d = load_config_file(args.config)
    if args.resolution:
        train_d = {**train_d, "width": args.resolution[0], "height": args.resolution[1]}
    cfg = train_config_from(train_d, stage=args.stage, steps=args.steps + WARMUP_STEPS, base_seed=123456,
                             autocast=args.autocast, validate_every=0,
                             init_from=args.init_from)  # the step alone, no validation clips
    times, phases = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(tmp, cfg, net_config_from(net_d))
        for _ in range(args.steps + WARMUP_STEPS):
            t0 = time.perf_counter()
            tr.train_step()
            tr.step += 1
            times.append(time.perf_counter() - t0)
            phases.append(dict(tr.phase_seconds))
        flops = forward_gflop(tr) if args.count_flops else None
    steady = times[WARMUP_STEPS:]
    phase_median = {}
    for k in ("data", "forward", "backward", "optimiser"):
        vals = [p[k] for p in phases[WARMUP_STEPS:] if k in p]  # a skipped (non-finite) step has no backward
        phase_median[k] = round(statistics.median(vals), 3) if vals else None
    res = {"benchmark": "train_step", "config": args.config, "stage": args.stage, "init_from": args.init_from,
           "threads": args.threads,
           "width": cfg.width, "height": cfg.height, "frames": cfg.frames, "iters": cfg.iters,
           "edges": len(clip_edges(cfg.frames, cfg.edge_radius)[0]), "autocast": cfg.autocast,
           "median_s": round(statistics.median(steady), 3), "min_s": round(min(steady), 3),
           "max_s": round(max(steady), 3), "phase_median_s": phase_median, "steps": len(steady),
           "date": time.strftime("%Y-%m-%d"),
           # the step's time depends on the host far more than on the code: say which one, and what auto chose
           "net_dtype": str(resolve_net_dtype(cfg.autocast, torch.device("cpu"))), "cpu": cpu_model()}
    if flops is not None:
        rate = matmul_gflops()
        res.update({"forward_gflop": round(flops, 1), "host_matmul_gflops": round(rate, 1),
                    # backward costs about twice the forward (gradients of inputs and of weights)
                    "step_gflop_estimate": round(3 * flops, 1),
                    "seconds_at_matmul_rate": round(3 * flops / rate, 2)})
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
