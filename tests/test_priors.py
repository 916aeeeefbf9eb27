"""The gauge priors: a pose prior whose heading sigma is apart from its tilt sigma."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from backend.priors import pose_prior

TILT_SIGMA, YAW_SIGMA, TRANS_SIGMA = 0.05, 1e-4, 1e-3


def _chi2(f: gtsam.NonlinearFactor, pose: gtsam.Pose3) -> float:
    v = gtsam.Values()
    v.insert(X(0), pose)
    return 2.0 * f.error(v)


@pytest.mark.parametrize("ypr", [(0.3, 0.4, -0.2), (0.0, 0.0, 0.0), (-2.5, 1.2, 0.7)])
def test_heading_and_tilt_get_their_own_sigmas(ypr):
    """A world-frame rotation of one sigma about z (heading) or x / y (tilt) costs chi^2 = 1, whatever the
    prior pose's attitude; so does one sigma of translation."""
    R = gtsam.Rot3.Ypr(*ypr)
    pose = gtsam.Pose3(R, np.array([1.0, 2.0, 3.0]))
    f = pose_prior(X(0), pose, TILT_SIGMA, TRANS_SIGMA, YAW_SIGMA)
    for turn in (gtsam.Rot3.Rz(YAW_SIGMA), gtsam.Rot3.Rx(TILT_SIGMA), gtsam.Rot3.Ry(TILT_SIGMA)):
        assert _chi2(f, gtsam.Pose3(turn.compose(R), pose.translation())) == pytest.approx(1.0, rel=1e-6)
    shifted = gtsam.Pose3(R, pose.translation() + R.matrix() @ np.array([TRANS_SIGMA, 0.0, 0.0]))
    assert _chi2(f, shifted) == pytest.approx(1.0, rel=1e-6)


def test_without_a_heading_sigma_the_prior_is_isotropic():
    R = gtsam.Rot3.Ypr(0.3, 0.4, -0.2)
    pose = gtsam.Pose3(R, np.zeros(3))
    f = pose_prior(X(0), pose, TILT_SIGMA, TRANS_SIGMA)
    assert _chi2(f, gtsam.Pose3(gtsam.Rot3.Rz(TILT_SIGMA).compose(R), np.zeros(3))) == pytest.approx(1.0, rel=1e-6)


@pytest.mark.parametrize("sigmas", [(0.0, TRANS_SIGMA, None), (TILT_SIGMA, -1.0, None), (TILT_SIGMA, TRANS_SIGMA, 0.0),
                                    (TILT_SIGMA, TRANS_SIGMA, float("nan"))])
def test_a_sigma_that_is_not_positive_is_refused(sigmas):
    with pytest.raises(ValueError, match="sigma"):
        pose_prior(X(0), gtsam.Pose3(), *sigmas)
