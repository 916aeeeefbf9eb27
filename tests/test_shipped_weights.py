"""The network weights packaged with dvi-slam: what they hold, and that every learned command defaults to them."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import torch

from dvi_slam.cli import build_parser
from dvi_common.errors import DataError
from frontend.shipped_weights import (AVERAGED_KEY, PROVENANCE_KEYS, SHIPPED, SHIPPED_SOURCE, UNTRAINED,
                                      describe_weights, file_sha256, require_checkpoint, shipped_weights_path,
                                      weights_arg, write_inference_checkpoint)
from frontend.train.trainer import load_model
from frontend.train.weight_average import EMA_KEY, checkpoint_weights

REPO = Path(__file__).resolve().parents[1]


def test_packaged_weights_are_the_shipped_checkpoints_weight_average():
    """The packaged file is the averaged weights of SHIPPED_SOURCE, bit for bit, with its configurations."""
    source = REPO / SHIPPED_SOURCE
    ck = torch.load(source, map_location="cpu", weights_only=False)
    packaged = torch.load(shipped_weights_path(), map_location="cpu", weights_only=False)
    assert packaged["source"] == SHIPPED_SOURCE and packaged["source_sha256"] == file_sha256(source)
    assert packaged["step"] == ck["step"] and packaged["train_config"] == ck["train_config"]
    assert packaged["net_config"] == ck["net_config"] and EMA_KEY not in packaged and "optimizer" not in packaged
    assert packaged[AVERAGED_KEY] is True
    want = checkpoint_weights(ck, averaged=True)
    assert ck.get(EMA_KEY) is not None  # so the average, not the raw weights, is what ships
    assert packaged["model"].keys() == want.keys()
    for name, tensor in want.items():
        assert torch.equal(packaged["model"][name], tensor), name
    model, _ = load_model(shipped_weights_path())  # loads as any checkpoint does
    assert not model.training


def test_write_inference_checkpoint_keeps_the_average_or_the_raw_weights(tmp_path):
    from frontend.net.config import TINY_NET as TINY
    from frontend.net.model import DVINet
    from frontend.train.trainer import TrainConfig, save_checkpoint

    raw_model, avg_model = DVINet(TINY), DVINet(TINY)
    for k, path in enumerate((tmp_path / "raw.pt", tmp_path / "avg.pt")):
        extra = {EMA_KEY: avg_model.state_dict()} if k else None
        save_checkpoint(path, raw_model, None, None, 3, TINY, TrainConfig(width=64, height=48), extra=extra)
    for name, want, averaged in (("raw", raw_model, False), ("avg", avg_model, True)):
        src = tmp_path / f"{name}.pt"
        got = write_inference_checkpoint(src, tmp_path / f"{name}_slim.pt")
        assert set(got) == set(PROVENANCE_KEYS) and got["step"] == 3 and got["source"] == str(src)
        assert got["source_sha256"] == file_sha256(src)
        slim = torch.load(tmp_path / f"{name}_slim.pt", map_location="cpu", weights_only=False)
        assert slim[AVERAGED_KEY] is averaged and slim["train_config"]["width"] == 64
        assert all(torch.equal(slim["model"][k], v) for k, v in want.state_dict().items()), name
    assert not all(torch.equal(raw_model.state_dict()[k], v) for k, v in avg_model.state_dict().items())


def test_weights_argument_words():
    assert weights_arg(UNTRAINED) is None
    assert weights_arg(SHIPPED) == str(shipped_weights_path())
    assert weights_arg("runs/x/last.pt") == "runs/x/last.pt"  # a path is checked where it is opened
    with pytest.raises(argparse.ArgumentTypeError, match="empty"):  # an unset shell variable is not "untrained"
        weights_arg("")
    assert describe_weights(None) == UNTRAINED and describe_weights("runs/x/last.pt") == "runs/x/last.pt"
    assert describe_weights(shipped_weights_path()) == f"{SHIPPED} ({SHIPPED_SOURCE})"


@pytest.mark.parametrize("argv", [["run", "seq", "--out", "o"], ["demo"], ["eval-clips", "synthetic"],
                                  ["eval-rotation", "synthetic"], ["confidence", "synthetic", "--out", "o"],
                                  ["export-onnx", "--out", "o"]])
def test_every_learned_command_defaults_to_the_packaged_weights(argv):
    top = build_parser()
    assert top.parse_args(argv).weights == str(shipped_weights_path())
    assert top.parse_args([*argv, "--weights", UNTRAINED]).weights is None


def test_frontend_process_gets_the_runs_weights_or_untrained(tmp_path):
    """In process mode the frontend's argv always names the weights: a run asked for an untrained network
    must not get the frontend's own default (the packaged weights)."""
    from dvi_slam.processes import add_frontend_options, common_parser
    from dvi_slam.run import RunOptions, process_argv

    endpoints = {name: f"tcp/127.0.0.1:{7440 + i}" for i, name in enumerate(("player", "frontend", "backend"))}
    parser = common_parser("dvi-frontend")
    add_frontend_options(parser)
    for weights in (None, str(shipped_weights_path()), "w.pt"):
        argv = process_argv(str(tmp_path), tmp_path / "out", RunOptions(system="dvi", weights=weights), "ns",
                            endpoints)["frontend"]
        assert parser.parse_args(argv[argv.index(str(tmp_path)):]).weights == weights


def test_missing_weights_are_a_clear_error_only_where_the_network_is_loaded(monkeypatch, tmp_path):
    """A broken install without the packaged file still parses and runs the classic system; a learned command
    then fails with a DataError (exit 2) naming the file."""
    import frontend.shipped_weights as sw
    from dvi_slam import cli

    monkeypatch.setattr(sw, "SHIPPED_FILE", "no_such_weights.pt")
    args = build_parser().parse_args(["run", "seq", "--out", "o", "--system", "classic"])
    assert args.weights.endswith("no_such_weights.pt")
    with pytest.raises(DataError, match="packaged network weights are missing"):
        require_checkpoint(args.weights)
    with pytest.raises(DataError, match="no such checkpoint"):
        require_checkpoint(tmp_path / "nothing.pt")
    assert cli.main(["eval-clips", "synthetic", "--clips", "1"]) == 2
    assert cli.main(["export-onnx", "--out", str(tmp_path / "onnx")]) == 2


def test_raw_weights_of_the_packaged_file_are_refused():
    from dvi_slam import cli

    assert cli.main(["eval-clips", "synthetic", "--clips", "1", "--raw-weights"]) == 2
