"""The ``dvi-slam`` console script end to end: synth -> info --json -> eval --json, and bad-input exits."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dvi_slam.cli import EXIT_BAD_INPUT, dvi_run_resolution
from dvi_common.data.euroc import EurocSequence
from dvi_common.trajectory_io import write_tum

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dvi_slam.cli", *args], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "seq"
    r = _cli("synth", str(out), "--seed", "3", "--duration", "1.5", "--stereo", "--width", "128",
             "--height", "80", "--quiet")
    assert r.returncode == 0, r.stderr
    return out


def test_synth_then_info_json(synth_dir):
    r = _cli("info", str(synth_dir), "--json")
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["cameras"] == {"cam0": 31, "cam1": 31}
    assert info["imu_samples"] == 301
    assert info["duration_s"] == pytest.approx(1.5)
    assert info["has_ground_truth"] is True
    assert info["resolution"] == [128, 80]


def test_eval_json_gt_is_zero_and_perturbed_is_known(synth_dir, tmp_path):
    gt = EurocSequence(synth_dir).ground_truth
    est = tmp_path / "est.tum"
    write_tum(est, gt)
    r = _cli("eval", str(est), str(synth_dir), "--json", "--align", "se3")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["ate_rmse"] < 1e-6 and out["rpe_trans_rmse"] < 1e-6 and out["n_matched"] == len(gt)
    assert Path(out["plot"]).is_file()
    # a constant offset survives "none" alignment exactly
    T = gt.T.copy()
    T[:, 0, 3] += 0.1
    write_tum(est, type(gt)(gt.t, T))
    r = _cli("eval", str(est), str(synth_dir), "--json", "--align", "none", "--no-plot")
    assert json.loads(r.stdout)["ate_rmse"] == pytest.approx(0.1, abs=1e-6)


@pytest.mark.skipif(not SHARED.is_dir(), reason=f"shared EuRoC data not found at {SHARED}")
def test_info_on_real_euroc():
    r = _cli("info", str(SHARED / "euroc_V1_01_excerpt"), "--json")
    info = json.loads(r.stdout)
    assert info["cameras"] == {"cam0": 95, "cam1": 95} and info["imu_samples"] == 29120
    assert "4 row(s) list images that do not exist" in r.stderr


def test_bad_input_exits_with_clear_error(tmp_path):
    r = _cli("info", str(tmp_path))
    assert r.returncode == EXIT_BAD_INPUT and "error:" in r.stderr and str(tmp_path) in r.stderr
    bad = tmp_path / "bad.tum"
    bad.write_text("0 0 0 0 0 0 0 1\n1 0 0 nan 0 0 0 1\n")
    r = _cli("eval", str(bad), str(bad), "--json")
    assert r.returncode == EXIT_BAD_INPUT and f"{bad}:2" in r.stderr
    unordered = tmp_path / "unordered.tum"
    unordered.write_text("".join(f"{t} 0 0 0 0 0 0 1\n" for t in (0.0, 2.0, 1.0)))
    r = _cli("eval", str(unordered), str(unordered))
    assert r.returncode == EXIT_BAD_INPUT and f"{unordered}:3" in r.stderr
    r = _cli("synth", str(tmp_path / "x"), "--duration", "-1")
    assert r.returncode == EXIT_BAD_INPUT


def test_bench_helpers(tmp_path):
    from dvi_slam.bench import markdown_table, run_cli_json

    table = markdown_table([{"d": "a", "x": 0.12345, "n": 7}, {"d": "b", "error": "boom"}], ["d"],
                           [("x", "X (m)"), ("n", "N")])
    assert table.splitlines() == ["| d | X (m) | N |", "|---|---|---|", "| a | 0.123 | 7 |", "| b | failed: boom |  |"]
    out = run_cli_json(["info", str(tmp_path / "missing"), "--json"], timeout_s=120)
    assert "error" in out and "missing" in out["error"]


@pytest.mark.parametrize("system", ["classic", "dvi"])
def test_demo_runs_end_to_end(tmp_path, system):
    """The README's main job, on a short sequence: synth once, then run the system (three processes)."""
    fast = ["--resolution", "160x96"] if system == "dvi" else []  # the network's training size: 4x fewer pixels
    r = _cli("demo", "--out", str(tmp_path), "--duration", "4", "--system", system, "--solver", "lm", "--json", *fast)
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["system"] == system and m["keyframes"] >= 2 and m["ate_rmse"] is not None
    assert m["resolution"] == ("160x96" if system == "dvi" else "376x240")


def test_learned_run_resolution_doubles_only_networks_trained_below_320_wide():
    assert dvi_run_resolution(160, 96) == (320, 192)  # the shipped weights: twice their training size
    assert dvi_run_resolution(64, 48) == (128, 96)
    assert dvi_run_resolution(320, 192) == (320, 192)  # already wide enough: the training size itself
    assert dvi_run_resolution(512, 384) == (512, 384)


def test_resolution_parsing_native_and_stride_check():
    import argparse

    from dvi_slam.processes import common_parser
    from dvi_slam.resolution import parse_resolution, parse_resolution_or_native, resolution_text, stride_error

    assert parse_resolution("320X192") == (320, 192)
    assert parse_resolution_or_native("native") is None and parse_resolution_or_native("64x48") == (64, 48)
    for bad in ("320", "axb", "0x96", "-8x8"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_resolution(bad)
    assert resolution_text(None) == "native" and resolution_text((376, 240)) == "376x240"
    assert stride_error((320, 192), 8) is None
    assert "multiple of 8" in stride_error((324, 192), 8) and "324x192" in stride_error((324, 192), 8)
    p = common_parser("dvi-frontend")  # the processes' parser: native or WxH, a usage error otherwise
    assert p.parse_args(["seq", "--resolution", "native"]).resolution is None
    with pytest.raises(SystemExit):
        p.parse_args(["seq", "--resolution", "big"])


def _options(parser) -> dict:
    """``{dest: (default, choices, type)}`` of a parser's optional arguments."""
    return {a.dest: (a.default, a.choices, a.type) for a in parser._actions if a.option_strings}


def test_learned_run_options_are_the_same_for_run_demo_and_the_frontend_process():
    """``dvi-slam run``, ``dvi-slam demo`` and ``dvi-frontend`` take the learned-run options from one
    declaration: same defaults, choices and types, and bad values are usage errors."""
    import argparse

    from dvi_slam.cli import build_parser
    from dvi_slam.learned_options import LEARNED_RUN_OPTIONS, add_learned_run_options
    from dvi_slam.processes import add_frontend_options, common_parser

    subparsers = build_parser()._subparsers._group_actions[0].choices
    run, demo = _options(subparsers["run"]), _options(subparsers["demo"])
    frontend_parser = common_parser("dvi-frontend")
    add_frontend_options(frontend_parser)
    frontend = _options(frontend_parser)
    for name in LEARNED_RUN_OPTIONS:
        assert run[name] == frontend[name], name
    for name in ("weights", "precision", "keyframe_flow"):
        assert demo[name] == run[name], name
    assert run["brightness"][:2] == ("auto", ("auto", "off"))
    top = build_parser()
    for bad in (["--keyframe-flow", "-1"], ["--precision", "fp16"], ["--brightness", "on"]):
        with pytest.raises(SystemExit):
            frontend_parser.parse_args(["seq", *bad])
        with pytest.raises(SystemExit):
            top.parse_args(["run", "seq", "--out", "o", *bad])
    with pytest.raises(SystemExit):
        top.parse_args(["demo", "--precision", "fp16"])
    assert top.parse_args(["run", "seq", "--out", "o", "--keyframe-flow", "2"]).keyframe_flow == 2.0
    with pytest.raises(ValueError, match="unknown learned-run option"):
        add_learned_run_options(argparse.ArgumentParser(), ("weight",))
