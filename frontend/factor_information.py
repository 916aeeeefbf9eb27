"""How much each visual factor tells the solver about the poses, per iteration of a visual-only clip.

The confidences w^r and w^f scale residuals of different units (grid px against feature units), so their
levels cannot be compared. Their Gauss-Newton information on the poses can: both are in the units of the pose
tangent. For each factor alone, with the inverse depths eliminated from that factor's own rows (the Schur
complement the solver forms, per factor), :func:`feature_metric_information_share` gives the feature-metric
factor's part of the sum of the two factors' traces, per iteration, at the point where that iteration's first
solver step linearised and with the weights that step used (gate and scale included). Schur complements do
not add up, so this is a ratio of the two factors' stand-alone information, not a partition of the joint
one; the translation and rotation blocks are reported apart as well as summed, since their units differ.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from .clip_solver import ClipResult, grid_intrinsics
from .dba import DbaSettings, appearance_maps, depth_reduced_system, linearise, normal_equations

REPROJECTION_ROWS = 2  # linearise stacks the re-projection rows (x, y) first, then one row per feature channel
TRANSLATION, ROTATION = slice(0, 3), slice(3, 6)  # the se(3) tangent order of frontend.lie_torch
SHARE_CURVES = ("fm_information_share", "fm_information_share_translation", "fm_information_share_rotation")


@dataclass(frozen=True)
class PoseInformation:
    """Traces of one factor's reduced information on the free poses: translation block (1/m^2), rotation
    block (1/rad^2)."""

    translation: float
    rotation: float

    @property
    def total(self) -> float:
        return self.translation + self.rotation


def pose_information_traces(G: torch.Tensor, disps: torch.Tensor, intr: torch.Tensor, ii: torch.Tensor,
                            jj: torch.Tensor, n_fixed: int, target: torch.Tensor, weight: torch.Tensor,
                            maps, fweight: torch.Tensor,
                            settings: DbaSettings) -> tuple[PoseInformation, PoseInformation]:
    """The free poses' Gauss-Newton information from the re-projection rows and from the feature-metric
    rows, each alone, with the inverse depths eliminated from those rows (the Schur complement that
    :func:`frontend.dba.dba_step` solves, its depth damping ``settings.eta`` included, no pose damping).

    Args:
        G (N,4,4) camera-from-world, disps (N,h,w), intr (4,) grid intrinsics, ii / jj (E,) edges;
        n_fixed: poses held fixed (not counted); target, weight (E,h,w,2): the re-projection term (required:
            its rows are the first ``REPROJECTION_ROWS``); maps: the clip's :class:`frontend.dba.AppearanceMaps`;
            fweight (E,h,w): the feature-metric weight the solver used (w^f in the learned mode);
            settings: the step's settings (``fm_scale`` and ``fm_gate_px`` as the solver used them).
    Returns:
        (re-projection, feature-metric) :class:`PoseInformation`.
    """
    if target is None or weight is None:
        raise ValueError("the re-projection term is needed (its rows come first in the stacked system)")
    r, Wt, Ji, Jj, Jz = linearise(G, disps, intr, ii, jj, target, weight, maps, fweight, settings)
    N = G.shape[0]
    rows = torch.arange(Wt.shape[-1], device=Wt.device)
    out = []
    for keep in (rows < REPROJECTION_ROWS, rows >= REPROJECTION_ROWS):
        S = depth_reduced_system(*normal_equations(r, Wt * keep.to(Wt.dtype), Ji, Jj, Jz, ii, jj, N, settings.eta),
                                 n_fixed)[0]
        diag = torch.diagonal(S).reshape(N - n_fixed, 6)
        out.append(PoseInformation(float(diag[:, TRANSLATION].sum()), float(diag[:, ROTATION].sum())))
    return out[0], out[1]


def _share(part: float, other: float) -> float:
    return part / (part + other) if part + other > 0 else 0.0


def feature_metric_information_share(res: ClipResult, G0: torch.Tensor, disps0: torch.Tensor,
                                     intr_full: torch.Tensor, ii: torch.Tensor, jj: torch.Tensor, n_fixed: int,
                                     settings: DbaSettings | None = None) -> dict[str, list[float]]:
    """Per iteration of ``res``: the feature-metric factor's information over the sum of both factors'.

    ``res`` is a visual-only :func:`frontend.clip_solver.run_clip` result in the learned feature-metric mode
    (its ``w_f`` is then the solver's weight), without state kicks, so that iteration k started from the
    state iteration k-1 ended at (``G0`` (N,4,4), ``disps0`` (N,h,w) for the first). ``intr_full`` (4,)
    full-resolution intrinsics; ``settings`` as given to ``run_clip``.

    Returns:
        the ``SHARE_CURVES``: ``fm_information_share`` (both blocks' traces summed),
        ``fm_information_share_translation`` and ``fm_information_share_rotation``, each a list over the
        iterations, in [0, 1].
    """
    if res.app is None:
        raise ValueError("the clip was run without the feature-metric factor (no appearance features)")
    s = settings or DbaSettings()
    maps = appearance_maps(res.app)
    intr = grid_intrinsics(intr_full)
    total, trans, rot = [], [], []
    with torch.no_grad():
        G, disps = G0, disps0
        for st in res.states:
            i_r, i_f = pose_information_traces(G, disps, intr, ii, jj, n_fixed, st.target, st.w_r, maps, st.w_f,
                                               replace(s, fm_scale=st.fm_scale))
            total.append(_share(i_f.total, i_r.total))
            trans.append(_share(i_f.translation, i_r.translation))
            rot.append(_share(i_f.rotation, i_r.rotation))
            G, disps = st.G, st.disps
    return dict(zip(SHARE_CURVES, (total, trans, rot)))
