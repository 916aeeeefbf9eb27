"""Helpers shared by the benchmark scripts in ``launch_scripts/``: run the CLI for one JSON result, and
print rows as a Markdown table."""

from __future__ import annotations

import json
import subprocess
import sys


def run_cli_json(args: list[str], timeout_s: float = 3600.0) -> dict:
    """``dvi-slam ARGS --json`` in a subprocess: its last stdout line as a dict, or ``{"error": ...}``."""
    r = subprocess.run([sys.executable, "-m", "dvi_slam.cli", *args], capture_output=True, text=True,
                       timeout=timeout_s)
    if r.returncode != 0:
        return {"error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else f"exit {r.returncode}"}
    return json.loads(r.stdout.strip().splitlines()[-1])


def markdown_table(rows: list[dict], label_keys: list[str], value_keys: list[tuple[str, str]]) -> str:
    """A Markdown table: ``label_keys`` as they are, ``value_keys`` (key, header) formatted to 3 decimals;
    a row with an ``error`` gets it in the first value column."""
    headers = label_keys + [h for _, h in value_keys]
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    for r in rows:
        labels = [str(r.get(k, "")) for k in label_keys]
        if "error" in r:
            vals = [f"failed: {r['error']}"] + [""] * (len(value_keys) - 1)
        else:
            vals = ["n/a" if r.get(k) is None else (f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k]))
                    for k, _ in value_keys]
        lines.append("| " + " | ".join(labels + vals) + " |")
    return "\n".join(lines)
