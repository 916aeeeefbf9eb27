"""The network weights that ship inside the package, and what ``--weights`` means on the command line.

The training runs keep their full checkpoints under ``checkpoints/`` in the repository (optimiser, schedule,
data position and weight average: what a resume needs). An installed package cannot reach those, so the
checkpoint we ship is also written, inference-only, into the package itself (:data:`SHIPPED_FILE`): its
weight average as the model, its network and training configurations (the training size and brightness band
a run takes from them) and where it came from. ``launch_scripts/ship_weights.py`` writes that file; a test
checks it holds exactly the averaged weights of :data:`SHIPPED_SOURCE`.

On the command line ``--weights`` is a checkpoint path, ``shipped`` (the default: this file) or ``untrained``
(a randomly initialised network, for tests and timing only).
"""

from __future__ import annotations

import argparse
import hashlib
from importlib import resources
from pathlib import Path

SHIPPED_SOURCE = "checkpoints/stage2_320l/last.pt"
"""The repository checkpoint the packaged weights are taken from (its weight average)."""
SHIPPED_FILE = "dvi_default.pt"
"""File name of the packaged weights, in ``frontend/weights/``."""
SHIPPED = "shipped"
"""``--weights`` word for the packaged weights (the default)."""
UNTRAINED = "untrained"
"""``--weights`` word for a randomly initialised network (torch seed 0): meaningless results."""
PROVENANCE_KEYS = ("source", "source_sha256", "step")
"""What the packaged file records of where it came from."""
AVERAGED_KEY = "averaged"
"""True in the packaged file when its ``model`` is the source's weight average (it keeps no raw weights)."""


def shipped_weights_path() -> Path:
    """Path of the packaged weights (not checked: :func:`require_checkpoint` does that where they are opened, so
    a command that never loads the network runs without them)."""
    return Path(str(resources.files("frontend") / "weights" / SHIPPED_FILE))


def is_shipped(path: str | Path | None) -> bool:
    """Whether ``path`` is the packaged weights' file."""
    return path is not None and Path(path).resolve() == shipped_weights_path().resolve()


def weights_arg(text: str) -> str | None:
    """argparse ``type`` of ``--weights``: ``shipped`` -> the packaged file's path, ``untrained`` -> None, any
    other non-empty text -> itself (a checkpoint path, checked where it is opened). An empty text (an unset
    shell variable) is a usage error, not an untrained network."""
    if not text:
        raise argparse.ArgumentTypeError(f"expected a checkpoint path, {SHIPPED} or {UNTRAINED} (got an empty "
                                         f"string)")
    if text == UNTRAINED:
        return None
    if text == SHIPPED:
        return str(shipped_weights_path())
    return text


def require_checkpoint(path: str | Path) -> None:
    """DataError unless the checkpoint file ``path`` exists (the packaged weights: a broken install)."""
    from dvi_common.errors import DataError

    if not Path(path).is_file():
        if is_shipped(path):
            raise DataError(f"the packaged network weights are missing ({path}): reinstall dvi-slam or give "
                            f"--weights")
        raise DataError(f"--weights {path}: no such checkpoint file")


def describe_weights(path: str | Path | None) -> str:
    """How a run's metrics name its weights: ``untrained``, ``shipped (<source checkpoint>)`` or the path."""
    if path is None:
        return UNTRAINED
    return f"{SHIPPED} ({SHIPPED_SOURCE})" if is_shipped(path) else str(path)


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def inference_checkpoint(ck: dict, source: str, source_sha256: str) -> dict:
    """An inference-only checkpoint dict from a training checkpoint ``ck``: its weight average (or raw weights
    when it keeps none) as ``model``, :data:`AVERAGED_KEY` saying which, its ``net_config`` and
    ``train_config``, and the provenance keys."""
    from frontend.train.weight_average import EMA_KEY, checkpoint_weights

    return {"model": {k: v.clone() for k, v in checkpoint_weights(ck, averaged=True).items()},
            "net_config": ck["net_config"], "train_config": ck.get("train_config", {}),
            AVERAGED_KEY: ck.get(EMA_KEY) is not None,
            "source": source, "source_sha256": source_sha256, "step": ck.get("step")}


def write_inference_checkpoint(src: str | Path, dst: str | Path, source_name: str | None = None) -> dict:
    """Write :func:`inference_checkpoint` of the checkpoint file ``src`` to ``dst``; returns its provenance
    (``source_name`` is recorded as the source, ``src`` itself by default)."""
    import torch

    ck = torch.load(src, map_location="cpu", weights_only=False)
    slim = inference_checkpoint(ck, source_name or str(src), file_sha256(src))
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    torch.save(slim, dst)
    return {k: slim[k] for k in PROVENANCE_KEYS}
