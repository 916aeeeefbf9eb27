"""How much each visual factor tells the solver about the poses, per iteration of a clip.

The confidences w^r and w^f scale residuals of different units (grid px against feature units), so their
levels cannot be compared. Their Gauss-Newton information on the poses can: both are in the units of the pose
tangent. :func:`feature_metric_information_share` gives, per iteration, the feature-metric factor's share
of the trace of the free poses' information (the depths eliminated, as the solver's reduced system does) at
the point where that iteration's first solver step linearised, with the weights that step used (gate and
scale included).
"""

from __future__ import annotations

from dataclasses import replace

import torch

from .clip_solver import ClipResult, grid_intrinsics
from .dba import DbaSettings, appearance_maps, linearise, normal_equations

REPROJECTION_ROWS = 2  # linearise stacks the re-projection rows (x, y) first, then one row per feature channel


def pose_information_traces(G: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, ii: torch.Tensor,
                            jj: torch.Tensor, n_fixed: int, target: torch.Tensor, weight: torch.Tensor,
                            maps, fweight: torch.Tensor, settings: DbaSettings) -> tuple[float, float]:
    """Traces of the free poses' Gauss-Newton information from the re-projection rows and from the
    feature-metric rows, each alone, with the inverse depths eliminated (the Schur complement that
    :func:`frontend.dba.dba_step` solves, its depth damping ``settings.eta`` included, no pose damping).

    Args:
        G (N,4,4) camera-from-world, disps (N,h,w), intr (4,) grid intrinsics, ii / jj (E,) edges;
        n_fixed: poses held fixed (not counted); target, weight (E,h,w,2); maps: the clip's
        :class:`frontend.dba.AppearanceMaps`; fweight (E,h,w) w^f; settings: the step's settings
        (``fm_scale`` and ``fm_gate_px`` as the solver used them).
    Returns:
        (re-projection trace, feature-metric trace), in the units of the se(3) tangent's inverse square.
    """
    r, Wt, Ji, Jj, Jz = linearise(G, disps, intr, ii, jj, target, weight, maps, fweight, settings)
    N = G.shape[0]
    nf = N - n_fixed
    rows = torch.arange(Wt.shape[-1], device=Wt.device)
    traces = []
    for keep in (rows < REPROJECTION_ROWS, rows >= REPROJECTION_ROWS):
        H, _, Eb, C, _ = normal_equations(r, Wt * keep.to(Wt.dtype), Ji, Jj, Jz, ii, jj, N, settings.eta)
        Hf = H[n_fixed:, n_fixed:].permute(0, 2, 1, 3).reshape(6 * nf, 6 * nf)
        Ef = Eb[n_fixed:].permute(0, 2, 1, 3).reshape(6 * nf, -1)
        S = Hf - (Ef / C.reshape(-1)) @ Ef.T
        traces.append(float(torch.diagonal(S).sum()))
    return traces[0], traces[1]


def feature_metric_information_share(res: ClipResult, G0: torch.Tensor, disps0: torch.Tensor,
                                     intr_full: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, n_fixed: int,
                                     settings: DbaSettings | None = None) -> list[float]:
    """Per iteration of ``res`` (a :func:`frontend.clip_solver.run_clip` result with the feature-metric
    factor on, no state kicks): feature-metric trace / (re-projection + feature-metric trace) of the free
    poses' information, at the state the iteration started from (``G0`` (N,4,4), ``disps0`` (N,h,w) for the
    first). ``intr_full`` (4,) full-resolution intrinsics; ``settings`` as given to ``run_clip``."""
    if res.app is None:
        raise ValueError("the clip was run without the feature-metric factor (no appearance features)")
    s = settings or DbaSettings()
    maps = appearance_maps(res.app)
    intr = grid_intrinsics(intr_full)
    shares = []
    with torch.no_grad():
        G, disps = G0, disps0
        for st in res.states:
            t_r, t_f = pose_information_traces(G, disps, intr, ii, jj, n_fixed, st.target, st.w_r, maps, st.w_f,
                                               replace(s, fm_scale=st.fm_scale))
            shares.append(t_f / (t_r + t_f) if t_r + t_f > 0 else 0.0)
            G, disps = st.G, st.disps
    return shares
