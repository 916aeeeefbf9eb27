"""Benchmark: the update operator's share of a training step, eager and under ``torch.compile``.

Runs the default model's multi-head ConvGRU for a clip's iterations (15) on the training graph's edges
(22 at 160x96: a 20x12 grid), forward and backward, in the config's autocast precision, and profiles one
such pass to split convolutions from everything else. With ``--compile`` also times the operator under
``torch.compile`` (the first call, which compiles, is reported separately). Writes JSON.

Usage: python launch_scripts/bench_update_operator.py [--config configs/train_cpu.yaml] [--threads 2]
       [--repeats 5] [--compile] [--layout fast|nchw] [--out logs/bench_update_operator.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from frontend.clip_solver import clip_edges, net_precision, resolve_net_dtype, use_fast_layout
from frontend.net.config import net_config_from
from frontend.net.model import ENCODER_STRIDE
from frontend.net.update import MOTION_CHANNELS, UpdateOperator
from frontend.train.trainer import load_config_file, train_config_from

CONV_OPS = ("aten::mkldnn_convolution", "aten::convolution_backward", "aten::_convolution", "aten::conv2d")


def _pass(op: UpdateOperator, inputs: dict, iters: int, dtype) -> None:
    """One clip's iterations, forward and backward (the loss: the sum of the flow revisions and w^r)."""
    net = inputs["net"]
    with net_precision(net.device, dtype):
        static = op.static_terms(inputs["inp"])
        total = 0.0
        for _ in range(iters):
            net, delta, w_r, _, _ = op(net, inputs["inp"], inputs["corr"], inputs["motion"], static)
            total = total + delta.float().sum() + w_r.float().sum()
    total.backward()


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/train_cpu.yaml")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--compile", action="store_true", help="also time torch.compile (inductor)")
    ap.add_argument("--layout", choices=("fast", "nchw"), default="fast",
                    help="weights as training lays them out (fast: frontend.clip_solver.use_fast_layout) or NCHW")
    ap.add_argument("--out", default="logs/bench_update_operator.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    net_d, train_d = load_config_file(args.config)
    cfg, ncfg = train_config_from(train_d, stage=1), net_config_from(net_d)
    E = len(clip_edges(cfg.frames, cfg.edge_radius)[0])
    h, w = cfg.height // ENCODER_STRIDE, cfg.width // ENCODER_STRIDE
    op = UpdateOperator(ncfg.hidden, ncfg.cdim, ncfg.corr_channels)
    inputs = {"net": torch.randn(E, ncfg.hidden, h, w), "inp": torch.randn(E, ncfg.cdim, h, w, requires_grad=True),
              "corr": torch.randn(E, ncfg.corr_channels, h, w, requires_grad=True),
              "motion": torch.randn(E, MOTION_CHANNELS, h, w)}
    dtype = resolve_net_dtype(cfg.autocast, torch.device("cpu"))
    if args.layout == "fast":
        use_fast_layout(op, torch.device("cpu"), dtype)  # what training does (channels-last under bf16 on CPU)
    layout = "channels_last" if op.gru.convz.weight.is_contiguous(memory_format=torch.channels_last) else "nchw"
    def run(m):
        _pass(m, inputs, cfg.iters, dtype)

    run(op)  # warm-up
    eager = _time(lambda: run(op), args.repeats)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run(op)
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    conv = sum(e.self_cpu_time_total for e in events if e.key in CONV_OPS)
    res = {"benchmark": "update_operator", "config": args.config, "threads": args.threads, "edges": E,
           "grid": [h, w], "iters": cfg.iters, "autocast": str(dtype), "layout": layout, "eager_median_s": round(statistics.median(eager), 3),
           "eager_s": [round(t, 3) for t in eager], "convolution_share": round(conv / total, 3) if total else None,
           "date": time.strftime("%Y-%m-%d")}
    if args.compile:
        compiled = torch.compile(op)
        t0 = time.perf_counter()
        run(compiled)
        res["compile_first_call_s"] = round(time.perf_counter() - t0, 1)
        times = _time(lambda: run(compiled), args.repeats)
        res.update(compiled_median_s=round(statistics.median(times), 3), compiled_s=[round(t, 3) for t in times])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
