"""The native baseline (tests/reference_native.py, numba) computes cvsjax's smooth law: the
same right-hand side to 1e-11 and Jacobian to 1e-6 (relative to the size of each rate's
terms) on every configuration, and the same brute-force steady state to 1e-7 (ml, ml/s,
cm^2) on the paper's presets. Its speed is measured in benchmarks/bench_native.py only."""

import jax
import numpy as np
import pytest

pytest.importorskip("numba", reason="the native baseline needs numba: pip install -e '.[bench]'")

import reference_native as native  # noqa: E402

import cvsjax  # noqa: E402
from cvsjax.integrate import beat  # noqa: E402
from cvsjax.layout import layout_of  # noqa: E402
from cvsjax.model import vector_field  # noqa: E402

CONFIGURATIONS = {
    **{name: {} for name in cvsjax.PRESETS},
    "imi_poiseuille": {"rl_form": "poiseuille"},
    "healthy_dynamic_valves_amax": {"aperture_stop": "amax"},
}
BASE = {"imi_poiseuille": "imi", "healthy_dynamic_valves_amax": "healthy_dynamic_valves"}


def _params(name):
    return cvsjax.with_values(cvsjax.preset(BASE.get(name, name)), **CONFIGURATIONS[name])


def _states(params):
    """Six (tau, y) of one smooth beat from the start state: valves open and closed."""
    b = beat(params, cvsjax.initial_state(params), valve_law="smooth", n_points=6)
    return list(zip(np.asarray(b.ts), np.asarray(b.trace)))


@pytest.mark.parametrize("name", list(CONFIGURATIONS))
def test_rhs_and_jacobian_equal_cvsjax(name):
    params = _params(name)
    model = native.Model(params.to_dict())
    assert model.names == layout_of(params).names
    smoothing = cvsjax.Smoothing()
    field = jax.jit(lambda t, y: vector_field(t, y, params, "smooth", smoothing))
    jac = jax.jit(jax.jacfwd(lambda ty: vector_field(ty[0], ty[1:], params, "smooth", smoothing)))
    kinds = [[i for i, n in enumerate(model.names) if n.split("_")[0] == k]
             for k in ("V", "Q", "A", "dA")]  # fmt: skip
    for tau, y in _states(params):
        f_ref = np.asarray(field(tau, y))
        j_ref = np.asarray(jac(np.concatenate([[tau], y])))
        f, j = native.rhs(model, tau, y), native.jacobian(model, tau, y)
        x = np.abs(np.concatenate([[tau], y])) + 1.0
        # the size of each rate: the larger of its terms, |df/dy| (|y| + 1) (a flow's rate
        # (dP - R Q) / L is ~1e6 ml/s^2 per 100 mmHg: the septum's round-off in P_lv, times
        # 1 / L), and the largest rate of its unit (a closed valve's gate 0.5 (1 + tanh) ~
        # 1e-9 keeps ~7 digits, and XLA's tanh is not libm's to the last bit)
        size = np.abs(j_ref) @ x
        for rows in filter(None, kinds):
            size[rows] = np.maximum(size[rows], np.max(np.abs(f_ref[rows])))
        assert np.max(np.abs(f - f_ref) / (size + 1e-300)) < 1e-11, (tau, f - f_ref)
        # the Jacobian as it acts on the state, on the same scale; 1e-6, because a nearly
        # closed gate's derivative 0.5 (1 + tanh) (1 - tanh) / w carries that round-off
        # (measured up to 4e-8); it only sets Rodas4's W, not the solution
        assert np.max((np.abs(j - j_ref) @ x) / (size + 1e-300)) < 1e-6, tau


@pytest.mark.parametrize("name", ["imi", pytest.param("healthy", marks=pytest.mark.slow)])
def test_brute_force_steady_state_equals_cvsjax(name):
    """The same Rodas4 beat map, beat by beat to a change < 1e-6: the same beats and state."""
    params = _params(name)
    model = native.Model(params.to_dict())
    y0 = native.initial_state(params.to_dict())
    np.testing.assert_array_equal(y0, np.asarray(cvsjax.initial_state(params)))
    solver = cvsjax.Rodas4(rtol=1e-6, atol=1e-6)
    sol = cvsjax.simulate(params, method="brute", tol=1e-6, solver=solver, n_points=2)
    y, beats, _, converged = native.steady_state_brute(model, y0, tol=1e-6)
    assert converged and sol.result == "converged"
    assert beats == sol.beats
    np.testing.assert_allclose(y, np.asarray(sol.y_start), rtol=0, atol=1e-7)
    assert abs(np.sum(y[model.volume_idx]) - params.V_total) < 1e-9 * float(params.V_total)
