"""Differentiable through the front door: jax.grad, jax.jacfwd, jax.vmap and jax.jit of a
function written with the public API (`simulate`, `metrics`), against finite differences
and the host path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cvsjax
from cvsjax.solve.results import names_of

P = cvsjax.preset("imi")


def esv(ks):
    return cvsjax.metrics(cvsjax.simulate(cvsjax.with_values(P, Ks=ks)))["ESV"]


@pytest.fixture(scope="module")
def finite_difference():
    h, tight = 1e-4, dict(tol=1e-9, solver=cvsjax.Rodas4(rtol=1e-8, atol=1e-8))
    m = [cvsjax.metrics(cvsjax.simulate(cvsjax.with_values(P, Ks=0.05 + s), **tight))["ESV"]
         for s in (h, -h)]  # fmt: skip
    return (m[0] - m[1]) / (2 * h)


def test_grad_of_a_metric(finite_difference):
    g = jax.grad(esv)(0.05)
    assert float(g) == pytest.approx(finite_difference, rel=2e-3)


@pytest.mark.slow
def test_jacfwd_equals_grad():
    """Forward and reverse mode through the same derivative rule (jacfwd compiles its own
    program: ~50 s)."""
    assert float(jax.jacfwd(esv)(0.05)) == pytest.approx(float(jax.grad(esv)(0.05)), rel=1e-10)


def test_jit_and_vmap_give_the_host_values():
    ks = jnp.array([0.04, 0.06])
    batch = jax.jit(jax.vmap(esv))(ks)
    for k, value in zip(ks, batch):
        assert float(value) == pytest.approx(esv(float(k)), rel=1e-7)


def test_under_a_trace_the_solution_is_traced_and_events_refused():
    def inspect(ks):
        sol = cvsjax.simulate(cvsjax.with_values(P, Ks=ks))
        assert sol.is_traced
        with pytest.raises(KeyError, match="no derivative"):
            cvsjax.metrics(sol)["t_mv_open"]
        return sol.status, sol["P_lv"]

    status, p_lv = jax.jit(inspect)(0.05)
    assert names_of(status) == "converged"
    # the same steady state to within its tolerance (1e-6 of the state): Anderson's
    # least squares amplifies the round-off of a differently compiled loop (atol: where
    # P_lv crosses 0 a relative tolerance means nothing; 1e-4 mmHg is 1e-6 of its range)
    np.testing.assert_allclose(np.asarray(p_lv), cvsjax.simulate(P)["P_lv"], rtol=1e-5,
                               atol=1e-4)  # fmt: skip


def test_the_front_door_names_are_the_functions_beside_their_modules():
    """`cvsjax.simulate` and `cvsjax.metrics` are the functions, whichever modules are
    imported: the modules that define them are `cvsjax.solve.simulate` and
    `cvsjax.model.metrics`."""
    import importlib

    simulate_module = importlib.import_module("cvsjax.solve.simulate")
    metrics_module = importlib.import_module("cvsjax.model.metrics")
    assert cvsjax.simulate is simulate_module.simulate
    assert cvsjax.metrics is metrics_module.metrics
    assert set(cvsjax.__all__) <= set(dir(cvsjax))
