"""Plots of evaluation results (PNG, matplotlib).

Figures are built with :class:`matplotlib.figure.Figure` and rendered by the Agg canvas directly, so
importing or using this module never changes matplotlib's global backend or pyplot state.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from .evaluation import EvalResult

FIGURE_SIZE_IN = (12.0, 5.0)
"""(width, height) of the figure in inches."""

FIGURE_DPI = 100
GT_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.2, "label": "ground truth"}
EST_STYLE = {"color": "tab:blue", "linewidth": 1.2, "label": "estimate (aligned)"}
ERROR_STYLE = {"color": "tab:red", "linewidth": 1.0}


def plot_trajectories(result: "EvalResult", path: str | Path, title: str | None = None) -> Path:
    """Write a PNG with the top view (x-y, ground-truth world frame) of ground truth vs aligned estimate,
    and the per-pose ATE (metres) against time (seconds since the first matched pose).

    Args:
        result: an :class:`~dvi_common.evaluation.EvalResult` that holds ``est_aligned`` and ``gt_matched``.
        path: output PNG file; parent folders are created.
        title: figure title; defaults to a one-line summary of the metrics.

    Returns:
        The path written.
    """
    if result.est_aligned is None or result.gt_matched is None:
        raise ValueError("plot_trajectories needs an EvalResult with est_aligned and gt_matched")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    gt_xyz = result.gt_matched.positions
    est_xyz = result.est_aligned.positions
    t_rel = result.gt_matched.t - result.gt_matched.t[0]
    errors = result.ate_errors()

    fig = Figure(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI)
    FigureCanvasAgg(fig)
    ax_top, ax_err = fig.subplots(1, 2)

    ax_top.plot(gt_xyz[:, 0], gt_xyz[:, 1], **GT_STYLE)
    ax_top.plot(est_xyz[:, 0], est_xyz[:, 1], **EST_STYLE)
    ax_top.plot(gt_xyz[0, 0], gt_xyz[0, 1], "o", color="green", label="start")
    ax_top.set_xlabel("x [m]")
    ax_top.set_ylabel("y [m]")
    ax_top.set_title(f"top view (align: {result.align})")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.grid(True, alpha=0.3)
    ax_top.legend(loc="best")

    ax_err.plot(t_rel, errors, **ERROR_STYLE)
    ax_err.axhline(result.ate_rmse, color="gray", linestyle=":", label=f"RMSE {result.ate_rmse:.4f} m")
    ax_err.set_xlabel("time since first matched pose [s]")
    ax_err.set_ylabel("ATE [m]")
    ax_err.set_title("absolute trajectory error")
    ax_err.grid(True, alpha=0.3)
    ax_err.legend(loc="best")

    if title is None:
        title = (f"ATE RMSE {result.ate_rmse:.4f} m, RPE {result.rpe_trans_rmse:.4f} m / "
                 f"{result.rpe_rot_rmse_deg:.3f} deg per {result.rpe_delta:g} {result.rpe_unit}, "
                 f"{result.n_matched} matched poses")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path
