"""Command-line options of a learned (``--system dvi``) run, declared once.

``dvi-slam run``, ``dvi-slam demo`` and the ``dvi-frontend`` process all take these options. Each parser
asks :func:`add_learned_run_options` for the ones it needs, so the names, types, defaults and help texts
stay the same everywhere and a new option is added in one place.
"""

from __future__ import annotations

import argparse

from frontend.brightness import BRIGHTNESS_MODES
from frontend.shipped_weights import SHIPPED, UNTRAINED, weights_arg

INFERENCE_PRECISIONS = ("fp32", "bf16", "auto")
"""``--precision`` of the learned frontend: the network's layers in float32, under bfloat16 autocast, or bf16
where the CPU has native kernels (``auto``); see :func:`dvi_slam.dvi_run.load_network`."""

LEARNED_RUN_OPTIONS = ("weights", "onnx", "precision", "iterations", "keyframe_flow", "brightness",
                       "global_iterations")
"""Every option :func:`add_learned_run_options` can declare, by its ``args`` attribute name."""


WEIGHTS_HELP = (f"dvi: network checkpoint (.pt), {SHIPPED} (default: the weights packaged with dvi-slam, "
                f"frontend/shipped_weights.py) or {UNTRAINED} (random weights, for tests and timing)")


def nonnegative_float(s: str) -> float:
    """A finite number >= 0: an argparse ``type`` (usage error otherwise), e.g. ``--keyframe-flow``."""
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number (got {s!r})") from None
    if not (v >= 0 and v != float("inf")):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0 (got {s})")
    return v


def _declare(p: argparse.ArgumentParser, name: str) -> None:
    if name == "weights":
        p.add_argument("--weights", type=weights_arg, default=SHIPPED, help=WEIGHTS_HELP)
    elif name == "onnx":
        p.add_argument("--onnx", default=None,
                       help="dvi: run the network on onnxruntime from this export folder (dvi-slam export-onnx; "
                            "--weights still gives its config)")
    elif name == "precision":
        p.add_argument("--precision", choices=INFERENCE_PRECISIONS, default="fp32",
                       help="dvi: the network's layers in float32 (default) or under bfloat16 autocast (bf16; "
                            "auto: bf16 where the CPU has native kernels)")
    elif name == "iterations":
        p.add_argument("--iterations", type=int, default=4, help="dvi: network + backend iterations per keyframe")
    elif name == "keyframe_flow":
        p.add_argument("--keyframe-flow", type=nonnegative_float, default=None,
                       help="dvi: motion-filter threshold, the mean flow to the last keyframe in 1/8-grid pixels "
                            "(default: frontend.dvi_frontend.KEYFRAME_FLOW_GRID_PX)")
    elif name == "brightness":
        p.add_argument("--brightness", choices=BRIGHTNESS_MODES, default="auto",
                       help="dvi: auto (default) scales the run's images by one gain, fixed by the first frame "
                            "(and again after a lasting change of light), "
                            "that brings its mean brightness into the band the network was trained on (our "
                            "renders: 0.16-0.37 of full scale; real cameras are often brighter); off: as delivered")
    elif name == "global_iterations":
        p.add_argument("--global-iterations", type=int, default=0,
                       help="dvi: after the run, this many iterations of the global (VI-SLAM) phase over every "
                            "keyframe (temporal + spatial edges, batch LM); writes global.tum. Its edges start "
                            "from fresh GRU states: 6 or more (2 left the keyframes worse than the window, see "
                            "the README)")
    else:
        raise ValueError(f"unknown learned-run option {name!r} (one of {LEARNED_RUN_OPTIONS})")


def add_learned_run_options(p: argparse.ArgumentParser, names: tuple[str, ...] = LEARNED_RUN_OPTIONS) -> None:
    """Declare the learned-run options ``names`` (a subset of :data:`LEARNED_RUN_OPTIONS`) on parser ``p``."""
    for name in names:
        _declare(p, name)
