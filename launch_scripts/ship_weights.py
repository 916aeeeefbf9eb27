"""Write the packaged network weights (``frontend/weights/dvi_default.pt``) from a training checkpoint.

The file holds the checkpoint's weight average, its network and training configurations and its provenance
(:func:`frontend.shipped_weights.write_inference_checkpoint`); it is what ``--weights shipped``, the default
of every learned command, loads. Re-run it whenever the shipped checkpoint changes, and change
``frontend.shipped_weights.SHIPPED_SOURCE`` with it (a test compares the two):

    python launch_scripts/ship_weights.py checkpoints/stage2_320l/last.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from frontend.shipped_weights import SHIPPED_FILE, shipped_weights_path, write_inference_checkpoint

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", help="training checkpoint (.pt)")
    ap.add_argument("--out", default=None, help=f"default: the package's weights/{SHIPPED_FILE}")
    args = ap.parse_args()
    out = Path(args.out) if args.out else shipped_weights_path()
    src = Path(args.checkpoint).resolve()
    # recorded relative to the repository root wherever the script was started from (a test compares it)
    name = src.relative_to(REPO).as_posix() if src.is_relative_to(REPO) else str(src)
    provenance = write_inference_checkpoint(src, out, source_name=name)
    print(json.dumps({"out": str(out), "bytes": out.stat().st_size, **provenance}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
