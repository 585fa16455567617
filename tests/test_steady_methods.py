"""Anderson acceleration gives the brute-force steady state."""

import numpy as np
import pytest
from configurations import slow_beyond

import cvsjax
from cvsjax.model.options import VALVES
from cvsjax.model.parameters import NAMES
from cvsjax.model.valves import law_of


def _compare(p, law, tol):
    # the smooth law's beat map is noisier; so is an exact law without events whose rates
    # have kinks (Mynard's on every valve)
    kinked = not any(law_of(p, v).switches for v in VALVES)
    rtol = 1e-6 if law == "exact" and not kinked else 1e-8
    kw = dict(valve_law=law, tol=tol, max_beats=600, solver=cvsjax.Rodas4(rtol=rtol, atol=rtol))
    fast = cvsjax.simulate(p, **kw)
    brute = cvsjax.simulate(p, method="brute", **kw)
    # steady both ("nonphysical" is steady too: some random sets give a negative V_vc)
    steady = ("converged", "nonphysical")
    assert fast.result == brute.result and fast.result in steady, (fast.result, brute.result)
    state = np.max(np.abs(fast.y_start - brute.y_start) / (np.abs(brute.y_start) + 1.0))
    mf, mb = cvsjax.metrics(fast), cvsjax.metrics(brute)
    worst = max(abs(mf[k] - mb[k]) / (abs(mb[k]) + 1.0)
                for k in mb if k != "pv_corners" and np.isfinite(mb[k]))  # fmt: skip
    return fast, brute, state, worst


# brute force to 1e-8 costs 10-40 s a paper preset, 2-4 minutes a family one: the default
# suite runs one preset of each of the paper's mitral laws, the slow suite every preset
@pytest.mark.parametrize("preset", slow_beyond(("healthy_heaviside", "imi")))
def test_anderson_matches_brute_force_exact_law(preset):
    fast, brute, state, worst = _compare(cvsjax.preset(preset), "exact", 1e-8)
    assert fast.method == "anderson" and fast.beats < brute.beats / 5
    assert state < 1e-6 and worst < 1e-6


def _random_imi(seed):
    rng = np.random.default_rng(seed)
    base = cvsjax.preset("imi")
    skip = {"eps", "mu", "rho", "l_mt"}  # regularisation and unused poiseuille constants
    values = {n: float(getattr(base, n)) * rng.uniform(0.7, 1.3) for n in NAMES if n not in skip}
    return cvsjax.with_values(base, **values)


def _random_sets(n_fast, n_slow):
    return [pytest.param(s) for s in range(n_fast)] + [
        pytest.param(s, marks=pytest.mark.slow) for s in range(n_fast, n_slow)
    ]


@pytest.mark.parametrize("seed", _random_sets(2, 50))
def test_anderson_matches_brute_force_random_imi(seed):
    fast, brute, state, worst = _compare(_random_imi(seed), "exact", 1e-8)
    assert state < 1e-6 and worst < 1e-5


@pytest.mark.parametrize("preset", slow_beyond(("imi",), ("healthy", "imi")))
def test_anderson_smooth_law_reaches_the_newton_fixed_point(preset):
    from cvsjax.solve.steady import periodic_state

    p = cvsjax.preset(preset)
    tight = cvsjax.Rodas4(rtol=1e-8, atol=1e-8)
    fast = cvsjax.simulate(p, tol=1e-8, solver=tight)
    assert fast.converged and fast.method == "anderson" and fast.beats <= 25
    y_star, _, ok = periodic_state(p, fast.y_start, solver=tight)
    assert ok
    assert np.max(np.abs(fast.y_start - np.asarray(y_star)) / (np.abs(y_star) + 1.0)) < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("preset", cvsjax.PRESETS)
def test_anderson_matches_brute_force_smooth_law(preset):
    fast, brute, state, worst = _compare(cvsjax.preset(preset), "smooth", 1e-8)
    assert state < 1e-6 and worst < 1e-5


def test_traceable_steady_state_matches_simulate_and_vmaps():
    import equinox as eqx
    import jax

    from cvsjax.solve.steady import steady_state

    def solve(p):
        s = steady_state(p, valve_law="exact", tol=1e-8)
        return s.y_start, s.change, s.beats, s.converged

    solve = jax.jit(solve)
    base = cvsjax.preset("imi")
    members = [cvsjax.with_values(base, Ks=ks, Ees_lvf=e) for ks, e in [(0.04, 1.3), (0.06, 1.6)]]
    looped = [solve(p) for p in members]
    for p, (y, change, beats, done) in zip(members, looped):
        ref = cvsjax.simulate(p, valve_law="exact", tol=1e-8)
        assert bool(done) and float(change) < 1e-8 and int(beats) <= 30
        assert np.max(np.abs(np.asarray(y) - ref.y_start) / (np.abs(ref.y_start) + 1)) < 1e-6
    batch = jax.tree.map(lambda *xs: jax.numpy.stack(xs), *members)
    y_b, change_b, beats_b, done_b = eqx.filter_jit(jax.vmap(solve))(batch)
    assert bool(done_b.all())
    for i, (y, *_rest) in enumerate(looped):
        np.testing.assert_allclose(np.asarray(y_b[i]), np.asarray(y), rtol=1e-9, atol=1e-9)
