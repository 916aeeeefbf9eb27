"""Diagnostic scripts: paired per-clip statistics from bench_ablation JSON files (ablation_paired.py) and
the per-iteration trace of one clip (trace_clip.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "launch_scripts" / "ablation_paired.py"


def _row(fm, imu, poses, flows=None):
    clips = [{"pose_err_final": p} | ({} if flows is None else {"flow_epe_final": f})
             for p, f in zip(poses, flows or poses)]
    return {"fm_mode": fm, "imu_mode": imu, "per_clip": clips}


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=60)


def test_paired_differences_mean_error_and_count(tmp_path):
    ref = _row("off", "off", [0.10, 0.20, 0.30, 0.40], [2.0, 2.0, 2.0, 2.0])
    new = _row("learned", "off", [0.08, 0.21, 0.26, 0.40], [1.5, 1.0, 2.5, 1.0])
    f = tmp_path / "a.json"
    f.write_text(json.dumps({"rows": [ref, new]}))
    out = _run(str(f), "--pair", "learned/off=off/off")
    assert out.returncode == 0, out.stderr
    # pose differences -0.02, +0.01, -0.04, 0: mean -0.0125, sample std 0.0221, sem 0.0111; lower on 2 of 4;
    # signed ranks without the zero: +1 against 2 + 3, so W = 1 of n = 3, exact two-sided p = 2 * 2/8
    assert "pose_err_final -0.0125 +- 0.0111 m, better on 2/4, signed-rank p 0.5;" in out.stdout
    assert "flow_epe_final -0.50 +- 0.35 px, better on 3/4" in out.stdout
    same = _run(str(f), "--pair", "off/off=off/off")
    assert "pose_err_final +0.0000 +- 0.0000 m, better on 0/4, signed-rank p 1" in same.stdout


def test_rows_from_two_files_and_bad_input(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"rows": [_row("off", "off", [0.1, 0.2])]}))
    b.write_text(json.dumps({"rows": [_row("learned", "off", [0.1, 0.1, 0.1])]}))
    assert "unknown row" in _run(str(a), "--pair", "fixed/off=off/off").stderr
    mismatch = _run(str(a), str(b), "--pair", "learned/off=off/off")
    assert mismatch.returncode != 0 and "not the same clips" in mismatch.stderr
    b.write_text(json.dumps({"rows": [_row("learned", "off", [0.05, 0.3])]}))
    ok = _run(str(a), str(b), "--pair", f"learned/off={a}:off/off")
    assert ok.returncode == 0 and "better on 1/2" in ok.stdout and "flow" not in ok.stdout


def test_trace_clip_records_every_iteration_and_edge(bench_on_tiny_checkpoint):
    d = bench_on_tiny_checkpoint("trace_clip.py", None, ("--clip", "3", "--fm", "off,learned", "--iters", "3"))
    assert d["clip"] == 3 and [r["fm_mode"] for r in d["runs"]] == ["off", "learned"]
    for r in d["runs"]:
        assert len(r["pose_err"]) == len(r["flow_epe"]) == len(r["mean_w_f"]) == 3
        assert all(v >= 0 for v in r["pose_err"] + r["flow_epe"] + r["target_epe"])
        assert len(r["edges"]) > 0 and all(e["i"] != e["j"] for e in r["edges"])
    off, learned = d["runs"]
    assert off["pose_err"] != learned["pose_err"]  # the feature-metric factor changed the solve
