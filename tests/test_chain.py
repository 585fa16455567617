"""Beats chained as a heart beats them (`cvsjax.solve.chain`): against the periodic steady state
(an RR sequence of one interval), an independent SciPy solution of the same equations
chained beat by beat, and central differences of its forward-mode derivative."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_scipy import reference_beat, state_names, state_scale

import cvsjax
from cvsjax.model.parameters import with_values
from cvsjax.solve.chain import chain, run_in_rr
from cvsjax.solve.steady import steady_state

TIGHT = cvsjax.Rodas4(rtol=1e-10, atol=1e-10)
RR_FACTORS = np.array([1.0, 0.65, 1.35, 0.97])
"""A normal beat, a premature one, its compensatory pause, a normal one (x the preset's RR)."""


@pytest.fixture(scope="module")
def imi_steady():
    p = cvsjax.preset("imi")
    return p, steady_state(p, tol=1e-9, max_beats=200).y_start


def _grid(rr, m=41):
    return jnp.linspace(0.0, 1.0, m)[None] * jnp.asarray(rr)[:, None]


@pytest.fixture(scope="module")
def chained_fn():
    return jax.jit(chain, static_argnames=("valve_law",))


def test_one_rr_interval_repeats_the_periodic_steady_state(imi_steady, chained_fn):
    p, y_star = imi_steady
    rr = np.full(3, float(p.period))
    out = chained_fn(p, y_star, rr, _grid(rr))
    assert bool(jnp.all(out.ok))
    scale = np.asarray(out.layout.scale)
    change = np.max(np.abs(np.asarray(out.y_starts) - y_star) / (np.abs(y_star) + scale))
    assert change < 1e-7, change  # the steady state's own beat change is 1e-9
    # each beat's trace is the steady beat's (to the integrator's rtol 1e-6): beat 2 against 0
    size = np.max(np.abs(np.asarray(out.trace[0])), axis=0) + scale
    assert np.max(np.abs(np.asarray(out.trace[2] - out.trace[0])) / size) < 1e-5
    # blood volume is conserved along the chain
    volumes = np.asarray(out.y_starts)[:, list(out.layout.volume_idx)].sum(axis=1)
    np.testing.assert_allclose(volumes, volumes[0], rtol=1e-9)


def test_exact_law_chain_matches_scipy_beat_by_beat(imi_steady, chained_fn):
    """The exact law chained through a premature beat and its pause, against SciPy's Radau
    chained the same way (each beat from the last one's end, at its own heart rate)."""
    p, _ = imi_steady
    y_star = steady_state(p, valve_law="exact", tol=1e-9, max_beats=200).y_start
    rr = RR_FACTORS * float(p.period)
    ts = _grid(rr)
    out = chained_fn(p, y_star, rr, ts, valve_law="exact", solver=TIGHT)
    assert bool(jnp.all(out.ok))
    names = state_names(p.to_dict())
    scale = state_scale(names)
    y = np.asarray(y_star)
    for k, r in enumerate(rr):
        y_end, ys, _ = reference_beat(with_values(p, HR=60.0 / r).to_dict(), y, np.asarray(ts[k]))
        err = np.max(np.abs(np.asarray(out.trace[k]) - ys) / (np.max(np.abs(ys), 0) + scale))
        assert err < 1e-6, (k, err)
        y = y_end
    err_end = np.max(np.abs(np.asarray(out.y_end) - y) / (np.abs(y) + scale))
    assert err_end < 1e-6, err_end


def test_chained_beats_are_not_each_rr_interval_s_steady_state(imi_steady, chained_fn):
    """What the chain is for: after a premature beat and its pause the chained beat differs
    from the steady state of its own RR interval by tens of ml (`each` assumes they agree)."""
    p, y_star = imi_steady
    rr = RR_FACTORS * float(p.period)
    out = chained_fn(p, y_star, rr, _grid(rr))
    pause = with_values(p, HR=60.0 / rr[2])
    own = steady_state(pause, y_star, tol=1e-9, max_beats=200).y_start
    i = out.layout.names.index("V_lv")
    assert abs(float(out.y_starts[3, i]) - float(own[i])) > 5.0


def test_forward_derivative_matches_central_differences(imi_steady):
    p, y_star = imi_steady
    rr = jnp.asarray(RR_FACTORS[:3] * float(p.period))
    ts = _grid(rr, 21)

    def signals_of(theta):
        q = with_values(p, Ks=theta[0], Ees_lvf=theta[1])
        return chain(q, y_star, rr, ts, solver=TIGHT).trace

    theta = jnp.array([float(p.Ks), float(p.Ees_lvf)])
    jac = jax.jit(jax.jacfwd(signals_of))(theta)
    plain = jax.jit(signals_of)
    for j in range(2):
        h = 1e-4 * float(theta[j])
        fd = (plain(theta.at[j].add(h)) - plain(theta.at[j].add(-h))) / (2 * h)
        scale = float(jnp.max(jnp.abs(fd)))
        err = float(jnp.max(jnp.abs(fd - jac[..., j])))
        assert err < 1e-5 * scale, (j, err, scale)


def test_run_in_rr_is_the_median_of_the_first_beats():
    assert run_in_rr([0.8, 0.5, 1.1, 0.82, 0.79, 2.0]) == pytest.approx(0.8)
    with pytest.raises(ValueError, match="each > 0"):
        run_in_rr([0.8, -0.1])


def test_shapes_are_checked():
    p = cvsjax.preset("imi")
    with pytest.raises(ValueError, match=r"expected \(beats,\) and \(beats, m\)"):
        chain(p, jnp.zeros(12), jnp.ones(3), jnp.zeros((2, 5)))
