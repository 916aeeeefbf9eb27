"""Loss curves from a training log (plotting kept apart from training code)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

CURVES = ("loss", "trans_err", "flow_epe", "target_epe", "start_epe", "repro", "feature_landing_px")
SMOOTH_WINDOW = 25


def _smooth(y: np.ndarray, k: int) -> np.ndarray:
    if len(y) < k:
        return y
    return np.convolve(y, np.ones(k) / k, mode="valid")


def plot_training_log(log_csv: str | Path, out_png: str | Path) -> Path:
    """Write a PNG with raw and smoothed curves of the main training metrics."""
    with open(log_csv) as fh:
        rows = list(csv.DictReader(fh))
    fig = Figure(figsize=(12, 3.2))
    FigureCanvasAgg(fig)
    if rows:
        steps = np.array([float(r["step"]) for r in rows])
        series = {name: np.array([float(r[name]) if r.get(name) not in (None, "", "nan") else np.nan
                                  for r in rows]) for name in CURVES}
        shown = [n for n in CURVES if np.isfinite(series[n]).any()]  # a stage logs only some of them
        for k, name in enumerate(shown):
            ax = fig.add_subplot(1, len(shown), k + 1)
            y = series[name]
            ax.plot(steps, y, alpha=0.3, lw=0.8)
            ok = np.isfinite(y)
            ys = _smooth(y[ok], SMOOTH_WINDOW)
            ax.plot(steps[ok][len(steps[ok]) - len(ys):], ys, lw=1.5)
            ax.set_title(name)
            ax.set_xlabel("step")
            ax.set_yscale("log" if np.all(y[ok] > 0) else "linear")
    fig.tight_layout()
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=90)
    return out_png
