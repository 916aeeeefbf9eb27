"""Confidence visualisation: w^r / w^f maps per iteration and their averages against iteration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .clip_solver import ClipResult
from .dba import FM_BASIN_PX, DbaSettings, feature_metric_weight
from .factor_information import SHARE_CURVES

SUMMARY_CURVES = ("mean_w_r", "mean_w_f", "mean_w_f_gated") + SHARE_CURVES  # the shares averaged where present


def confidence_summary(res: ClipResult, gate_px: float = FM_BASIN_PX) -> dict:
    """Mean confidences per iteration.

    ``mean_w_r`` and ``mean_w_f`` are the network's outputs, averaged over the points valid after the
    iteration. ``mean_w_f_gated`` is the feature-metric weight the solver applied at the iteration's first
    step (learned mode): w^f times the basin gate (:func:`frontend.dba.fm_gate` at ``gate_px``; 0 turns the
    gate off, as in ``DbaSettings``) times the iteration's feature-metric scale, on the points valid and
    inside the image where that step linearised, averaged over the points valid there; 0 when the clip ran
    without the factor."""
    wr, wf, wg = [], [], []
    for st in res.states:
        v = st.valid
        n = float(v.sum().clamp_min(1.0))
        wr.append(float((st.w_r.mean(-1) * v).sum()) / n)
        wf.append(float((st.w_f * v).sum()) / n)
        if res.app is None:
            wg.append(0.0)
            continue
        applied = feature_metric_weight(st.w_f, st.target, st.coords_start, st.valid_start, res.app.shape[-2:],
                                        DbaSettings(fm_scale=st.fm_scale, fm_gate_px=gate_px))
        wg.append(float(applied.sum()) / float(st.valid_start.sum().clamp_min(1.0)))
    return {"iteration": list(range(1, len(wr) + 1)), "mean_w_r": wr, "mean_w_f": wf, "mean_w_f_gated": wg}


def mean_confidence_summary(summaries: list[dict]) -> dict:
    """The per-iteration mean of several clips' :func:`confidence_summary` (all with the same iterations and
    curves; the ``SHARE_CURVES`` of :mod:`frontend.factor_information` are averaged when all have them)."""
    if not summaries:
        raise ValueError("no confidence summaries to average")
    iters = summaries[0]["iteration"]
    if any(x["iteration"] != iters for x in summaries):
        raise ValueError("confidence summaries with different iteration counts")
    curves = [k for k in SUMMARY_CURVES if k in summaries[0]]
    if any(x.keys() & set(SUMMARY_CURVES) != set(curves) for x in summaries):
        raise ValueError("confidence summaries with different curves")
    return {"iteration": iters, **{k: np.mean([x[k] for x in summaries], 0).tolist() for k in curves}}


def write_confidence_report(res: ClipResult, image0: np.ndarray, out_dir: str | Path, edge: int = 0,
                            summary: dict | None = None) -> Path:
    """Write ``maps.png`` (edge ``edge``: w^r and w^f per iteration), ``curve.png`` and ``summary.json``.
    ``summary`` (e.g. a mean over clips) replaces the curve of ``res`` alone."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    K = len(res.states)
    fig = Figure(figsize=(2.0 * K + 2, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(2, K + 1, 1)
    ax.imshow(image0, cmap="gray")
    ax.set_title("frame i")
    ax.axis("off")
    for k, st in enumerate(res.states):
        for row, (name, m) in enumerate((("w_r", st.w_r[edge].mean(-1)), ("w_f", st.w_f[edge]))):
            a = fig.add_subplot(2, K + 1, row * (K + 1) + k + 2)
            a.imshow(m.detach().numpy(), vmin=0, vmax=1, cmap="viridis")
            a.set_title(f"{name} it{k + 1}", fontsize=7)
            a.axis("off")
    fig.tight_layout()
    fig.savefig(out / "maps.png", dpi=80)

    summ = summary if summary is not None else confidence_summary(res)
    share = all(k in summ for k in SHARE_CURVES)
    fig = Figure(figsize=(10 if share else 5, 3.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 2 if share else 1, 1)
    ax.plot(summ["iteration"], summ["mean_w_r"], "o-", label="re-projection w^r")
    ax.plot(summ["iteration"], summ["mean_w_f"], "s-", label="feature-metric w^f")
    ax.plot(summ["iteration"], summ["mean_w_f_gated"], "s--", label="w^f as the solver applied it (gated)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean confidence")
    ax.legend(fontsize=7)
    if share:
        ax = fig.add_subplot(1, 2, 2)
        for key, style, label in zip(SHARE_CURVES, ("d-", "^--", "v:"), ("both blocks", "translation", "rotation")):
            ax.plot(summ["iteration"], summ[key], style, label=label)
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7)
        ax.set_xlabel("iteration")
        ax.set_ylabel("feature-metric share\nof pose information")
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=90)
    (out / "summary.json").write_text(json.dumps(summ, indent=2))
    return out
