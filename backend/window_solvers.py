"""Sliding-window solvers with marginalisation, behind one interface.

A window holds the states X(k), V(k), B(k) of the last ``window`` keyframes. Every update adds a
keyframe's values and factors, optionally removes factors, solves, and marginalises the keyframes
that fall out. Factors are named by integer *handles* chosen by the caller, so the caller can replace
a factor (a smart factor that got a new observation) without knowing the solver's bookkeeping; the
update reports the handles of the factors that marginalisation consumed (their information now lives
in the prior on the remaining states, the caller must not re-add their measurements).

- :class:`Isam2Window`: ``gtsam.IncrementalFixedLagSmoother`` (iSAM2 with marginalisation of the leaves),
  timestamps = keyframe index, lag = ``window - 0.5``.
- :class:`LmWindow`: batch Levenberg-Marquardt over the window; the dropped keyframe's factors are
  linearised at the current estimate, the keyframe is eliminated (Schur complement), and the result is
  carried as ``LinearContainerFactor`` priors on the states it connected to.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

log = logging.getLogger(__name__)


def copy_state(src: gtsam.Values, dst: gtsam.Values, key: int) -> None:
    """Insert or overwrite ``key`` (an X pose, V velocity or B bias) of ``src`` in ``dst``."""
    kind = chr(gtsam.Symbol(key).chr())
    value = {"x": src.atPose3, "v": src.atVector, "b": src.atConstantBias}[kind](key)
    if dst.exists(key):
        dst.update(key, value)
    else:
        dst.insert(key, value)


def keyframe_keys(k: int) -> set[int]:
    """The three state keys of keyframe k."""
    return {X(k), V(k), B(k)}


@dataclass
class SolverOptions:
    """Tuning shared by both windows.

    Attributes:
        window: number of keyframes kept.
        lm_iterations: LM iterations per update (LmWindow).
        isam2_relinearize_threshold: iSAM2 relinearisation threshold (tangent-space norm).
        isam2_extra_updates: empty iSAM2 updates after each keyframe (more relinearisation).
        isam2_rebuild_stale: re-create the iSAM2 smoother in one batch at the current estimate when a
            state's estimate stays further than the relinearisation threshold from its linearisation point.
    """

    window: int = 10
    lm_iterations: int = 4
    isam2_relinearize_threshold: float = 0.01
    isam2_extra_updates: int = 1
    isam2_rebuild_stale: bool = True


class _WindowBase:
    def __init__(self, options: SolverOptions):
        self.options = options
        self._keys: dict[int, frozenset[int]] = {}  # handle -> factor keys
        self._keyframes: list[int] = []

    def _consumed(self, marg_keys: set[int]) -> list[int]:
        return [h for h, ks in self._keys.items() if ks & marg_keys]


class Isam2Window(_WindowBase):
    """iSAM2 fixed-lag smoother over the last ``options.window`` keyframes.

    If an incremental update fails with an indeterminate system, the window continues as an
    :class:`LmWindow` from the same factors, marginal prior and estimate, with a logged warning. We have
    seen this on a mono static start: the full Hessian was positive definite (condition ~1e10, the
    IMU bias links against the weak mono scale) and a batch multifrontal elimination with GTSAM's
    default ordering succeeded, but the smoother's timestamp-constrained ordering failed, also when
    rebuilt from scratch in one batch update. ``fallbacks`` counts these events.
    """

    def __init__(self, options: SolverOptions):
        super().__init__(options)
        self._factors: dict[int, gtsam.NonlinearFactor] = {}
        self._marginals: list[gtsam.NonlinearFactor] = []
        self._estimate = gtsam.Values()
        self._smoother = self._new_smoother()
        self._slots: dict[int, int] = {}
        self._fallback: LmWindow | None = None
        self.fallbacks = 0
        self.rebuilds = 0
        self.retired = gtsam.Values()  # states of marginalised keyframes (their estimate before the last update)

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.options.isam2_relinearize_threshold)
        p.relinearizeSkip = 1
        p.cacheLinearizedFactors = False  # smart factors re-triangulate: cached linearisations go stale
        p.findUnusedFactorSlots = True
        return gtsam.IncrementalFixedLagSmoother(self.options.window - 0.5, p)

    def update(self, k: int, values: gtsam.Values, factors: dict[int, gtsam.NonlinearFactor],
               remove: list[int]) -> tuple[gtsam.Values, list[int]]:
        """Add keyframe k (its ``values``) and ``factors``, drop ``remove``, solve, marginalise.

        Returns:
            the estimate of the window, and the handles consumed by marginalisation.
        """
        if self._fallback is not None:
            return self._fallback.update(k, values, factors, remove)
        remove = list(remove) + [h for h in factors if h in self._slots and h not in remove]  # replaced
        slots = [self._slots.pop(h) for h in remove if h in self._slots]
        for h in remove:
            self._keys.pop(h, None), self._factors.pop(h, None)
        handles = list(factors)
        graph = gtsam.NonlinearFactorGraph()
        for h in handles:
            graph.add(factors[h])
            self._keys[h] = frozenset(factors[h].keys())
            self._factors[h] = factors[h]
        stamps = {key: float(k) for key in values.keys()}
        try:
            self._smoother.update(graph, values, stamps, slots)
            for h, slot in zip(handles, self._smoother.getISAM2Result().getNewFactorsIndices()):
                self._slots[h] = slot
            for _ in range(self.options.isam2_extra_updates):
                self._smoother.update()
        except RuntimeError as exc:
            if "ndetermin" not in str(exc):
                raise
            log.warning("iSAM2 update at keyframe %d failed (indeterminate system); the window continues "
                        "with batch LM", k)
            return self._fall_back(k, values)
        if k not in self._keyframes:
            self._keyframes.append(k)
        marg = [j for j in self._keyframes if j <= k - self.options.window]
        marg_keys = set().union(*[keyframe_keys(j) for j in marg]) if marg else set()
        for key in marg_keys:
            if self._estimate.exists(key):
                copy_state(self._estimate, self.retired, key)
        consumed = self._consumed(marg_keys)
        for h in consumed:
            self._keys.pop(h), self._slots.pop(h, None), self._factors.pop(h, None)
        self._keyframes = [j for j in self._keyframes if j not in marg]
        self._anchor_marginals()
        if self.options.isam2_rebuild_stale and self._stale():
            self._rebuild(k)
        self._estimate = self._smoother.calculateEstimate()
        self._marginals = self._marginal_factors()
        return self._estimate, consumed

    def _anchor_marginals(self) -> None:
        """Give the smoother's new marginal factors their linearisation point.

        ``ISAM2.marginalizeLeaves`` stores the marginal as a ``LinearContainerFactor`` *without* a
        linearisation point (its nonlinear error is 0 everywhere; it only makes sense on the delta from
        the smoother's current, frozen linearisation point). :meth:`_rebuild` moves the marginals into a
        new smoother linearised elsewhere, so each new marginal is replaced by the same linear factor
        anchored at the point it was computed at (as :class:`LmWindow` carries its priors); the anchored
        factor is relinearised consistently (gradient-corrected) and is also what :meth:`_fall_back`
        hands to the LM window.
        """
        mine = set(self._slots.values())
        g = self._smoother.getFactors()
        theta = self._smoother.getLinearizationPoint()
        new, graph = [], gtsam.NonlinearFactorGraph()
        for i in range(g.size()):
            f = g.at(i)
            if i in mine or f is None or not isinstance(f, gtsam.LinearContainerFactor):
                continue
            lin, far = gtsam.Values(), gtsam.Values()
            for key in f.keys():
                c = gtsam.Symbol(key).chr()
                if c == ord("x"):
                    p = theta.atPose3(key)
                    lin.insert(key, p), far.insert(key, p.retract(np.ones(6)))
                elif c == ord("v"):
                    v = theta.atVector(key)
                    lin.insert(key, v), far.insert(key, v + 1.0)
                else:
                    bb = theta.atConstantBias(key)
                    lin.insert(key, bb), far.insert(key, gtsam.imuBias.ConstantBias(bb.accelerometer() + 1.0,
                                                                                     bb.gyroscope() + 1.0))
            if f.error(far) != 0.0:
                continue  # already anchored
            new.append(i)
            graph.add(gtsam.LinearContainerFactor(f.factor(), lin))
        if new:
            self._smoother.update(graph, gtsam.Values(), {}, new)

    def _stale(self) -> bool:
        """Whether some state's estimate is further from its linearisation point than the
        relinearisation threshold after the updates. iSAM2 relinearises every such state except the
        ones it keeps fixed because they touch a marginal factor (GTSAM's ``fixedVariables_``). Smart
        factors link the marginalised keyframe to most of the window, so after the first marginalisation
        most window states stay at a stale linearisation point and the updates are linear steps around
        it; on mono the weakly observed scale drifts (fast synthetic sequence: ATE 0.36 m vs 0.06 m)."""
        delta = self._smoother.getDelta()
        thr = max(self.options.isam2_relinearize_threshold, 1e-9)
        v = delta.vector()
        return v.size > 0 and float(np.max(np.abs(v))) > thr

    def _rebuild(self, k: int) -> None:
        """Re-create the smoother in one batch at the current estimate: all window factors plus the
        (anchored) marginal priors, none fixed."""
        estimate = self._smoother.calculateEstimate()
        marginals = self._marginal_factors()
        handles = list(self._factors)
        graph = gtsam.NonlinearFactorGraph()
        for h in handles:
            graph.add(self._factors[h])
        for f in marginals:
            graph.add(f)
        stamps = {key: float(gtsam.Symbol(key).index()) for key in estimate.keys()}
        smoother = self._new_smoother()
        try:
            smoother.update(graph, estimate, stamps, [])
        except RuntimeError as exc:
            if "ndetermin" not in str(exc):
                raise
            log.info("iSAM2 rebuild at keyframe %d skipped (indeterminate system)", k)
            return
        self._smoother = smoother
        self._slots = dict(zip(handles, smoother.getISAM2Result().getNewFactorsIndices()))
        self.rebuilds += 1

    def _marginal_factors(self) -> list[gtsam.NonlinearFactor]:
        mine = set(self._slots.values())
        g = self._smoother.getFactors()
        return [g.at(i) for i in range(g.size()) if i not in mine and g.at(i) is not None]

    def _fall_back(self, k: int, new_values: gtsam.Values) -> tuple[gtsam.Values, list[int]]:
        """Hand the window (factors already updated for keyframe k) over to an LmWindow and solve."""
        self.fallbacks += 1
        lm = LmWindow(self.options)
        lm._factors, lm._keys = dict(self._factors), dict(self._keys)
        lm._marginals = list(self._marginals)
        lm._keyframes = list(self._keyframes)
        lm._values = gtsam.Values(self._estimate)
        lm.retired = self.retired
        self._fallback = lm
        return lm.update(k, new_values, {}, [])


class LmWindow(_WindowBase):
    """Batch LM over the window; marginalised keyframes become linear priors."""

    def __init__(self, options: SolverOptions):
        super().__init__(options)
        self._factors: dict[int, gtsam.NonlinearFactor] = {}
        self._marginals: list[gtsam.LinearContainerFactor] = []
        self._values = gtsam.Values()
        self._params = gtsam.LevenbergMarquardtParams()
        self._params.setMaxIterations(options.lm_iterations)
        self.retired = gtsam.Values()  # the states of marginalised keyframes, at their last estimate

    def update(self, k: int, values: gtsam.Values, factors: dict[int, gtsam.NonlinearFactor],
               remove: list[int]) -> tuple[gtsam.Values, list[int]]:
        """Same contract as :meth:`Isam2Window.update`."""
        self._values.insert(values)
        for h in remove:
            self._factors.pop(h, None), self._keys.pop(h, None)
        for h, f in factors.items():
            self._factors[h] = f
            self._keys[h] = frozenset(f.keys())
        if k not in self._keyframes:
            self._keyframes.append(k)
        graph = gtsam.NonlinearFactorGraph()
        for f in list(self._factors.values()) + self._marginals:
            graph.add(f)
        self._values = gtsam.LevenbergMarquardtOptimizer(graph, self._values, self._params).optimize()
        consumed = []
        for j in [j for j in self._keyframes if j <= k - self.options.window]:
            consumed += self._marginalise(j)
        return gtsam.Values(self._values), consumed

    def refine(self, max_iterations: int) -> gtsam.Values:
        """Run LM on the current window to convergence (at most ``max_iterations``)."""
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(max_iterations)
        graph = gtsam.NonlinearFactorGraph()
        for f in list(self._factors.values()) + self._marginals:
            graph.add(f)
        self._values = gtsam.LevenbergMarquardtOptimizer(graph, self._values, params).optimize()
        return gtsam.Values(self._values)

    def _marginalise(self, j: int) -> list[int]:
        mk = keyframe_keys(j)
        handles = self._consumed(mk)
        involved = gtsam.NonlinearFactorGraph()
        for h in handles:
            involved.add(self._factors.pop(h))
            self._keys.pop(h)
        keep = []
        for f in self._marginals:
            (involved.add(f) if set(f.keys()) & mk else keep.append(f))
        linear = involved.linearize(self._values)
        present = set(involved.keys())  # a visual-only window has no V / B keys
        _, remaining = linear.eliminatePartialMultifrontal(sorted(k for k in mk if k in present))
        for i in range(remaining.size()):
            g = remaining.at(i)
            if g is not None and len(g.keys()) > 0:
                keep.append(gtsam.LinearContainerFactor(g, self._values))
        self._marginals = keep
        for key in mk:
            if self._values.exists(key):
                copy_state(self._values, self.retired, key)
        for key in mk:
            if self._values.exists(key):
                self._values.erase(key)
        self._keyframes.remove(j)
        return handles
