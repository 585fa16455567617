"""Gradients of steady-state metrics (implicit function theorem) against finite differences."""

import numpy as np
import pytest

import cvsjax
from cvsjax.simulate import SolverConfig
from cvsjax.steady import periodic_state, steady_metric_gradient

NAMES = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
CONFIG = SolverConfig(rtol=1e-9, atol=1e-9)


@pytest.fixture(scope="module")
def imi_fixed_point(steady):
    p = cvsjax.preset("imi")
    y_star, iterations, converged = periodic_state(p, steady("imi", "smooth").y_start, config=CONFIG)
    assert converged
    return p, y_star


def test_newton_fixed_point_is_a_brute_force_steady_state(imi_fixed_point, steady):
    p, y_star = imi_fixed_point
    brute = steady("imi", "smooth").y_start  # brute force to a change < 1e-6
    assert np.max(np.abs(np.asarray(y_star) - brute) / (np.abs(brute) + 1)) < 2e-5


@pytest.mark.parametrize("metric", ["ESV", "SV_forward"])
def test_steady_state_gradient_matches_central_differences(imi_fixed_point, metric):
    p, y_star = imi_fixed_point
    value, grad = steady_metric_gradient(p, NAMES, y_star, metric=metric, config=CONFIG)
    for name in NAMES:
        x = float(getattr(p, name))
        h = 1e-4 * x
        vals = []
        for sign in (1, -1):
            q = cvsjax.with_values(p, **{name: x + sign * h})
            yq, _, ok = periodic_state(q, y_star, config=CONFIG)
            assert ok
            vals.append(steady_metric_gradient(q, (name,), yq, metric=metric, config=CONFIG)[0])
        fd = (vals[0] - vals[1]) / (2 * h)
        assert grad[name] == pytest.approx(fd, rel=1e-4, abs=1e-6 * abs(value) / x), name
