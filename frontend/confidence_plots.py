"""Confidence visualisation: w^r / w^f maps per iteration and their averages against iteration."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .clip_solver import ClipResult


def confidence_summary(res: ClipResult) -> dict:
    """Mean re-projection / feature-metric confidence (over valid points and edges) per iteration."""
    wr, wf = [], []
    for st in res.states:
        v = st.valid
        n = float(v.sum().clamp_min(1.0))
        wr.append(float((st.w_r.mean(-1) * v).sum()) / n)
        wf.append(float((st.w_f * v).sum()) / n)
    return {"iteration": list(range(1, len(wr) + 1)), "mean_w_r": wr, "mean_w_f": wf}


def mean_confidence_summary(summaries: list[dict]) -> dict:
    """The per-iteration mean of several clips' :func:`confidence_summary` (all with the same iterations)."""
    if not summaries:
        raise ValueError("no confidence summaries to average")
    iters = summaries[0]["iteration"]
    if any(x["iteration"] != iters for x in summaries):
        raise ValueError("confidence summaries with different iteration counts")
    return {"iteration": iters,
            **{k: np.mean([x[k] for x in summaries], 0).tolist() for k in ("mean_w_r", "mean_w_f")}}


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
    fig = Figure(figsize=(5, 3.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(summ["iteration"], summ["mean_w_r"], "o-", label="re-projection w^r")
    ax.plot(summ["iteration"], summ["mean_w_f"], "s-", label="feature-metric w^f")
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean confidence")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "curve.png", dpi=90)
    (out / "summary.json").write_text(json.dumps(summ, indent=2))
    return out
