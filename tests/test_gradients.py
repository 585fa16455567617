"""Gradients of steady-state metrics (implicit function theorem) against finite differences."""

import functools

import numpy as np
import pytest

import cvsjax
from cvsjax.solve.steady import periodic_state, steady_metric_gradient, steady_metrics

NAMES = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
METRICS = ("ESV", "SV_forward")
SOLVER = cvsjax.Rodas4(rtol=1e-8, atol=1e-8)


@pytest.fixture(scope="module")
def imi_fixed_point(steady):
    p = cvsjax.preset("imi")
    y_star, iterations, converged = periodic_state(
        p, steady("imi", "smooth").y_start, solver=SOLVER
    )
    assert converged
    return p, y_star


def test_newton_fixed_point_is_a_brute_force_steady_state(imi_fixed_point, steady):
    p, y_star = imi_fixed_point
    brute = steady("imi", "smooth").y_start  # brute force to a change < 1e-6
    assert np.max(np.abs(np.asarray(y_star) - brute) / (np.abs(brute) + 1)) < 2e-5


def test_steady_state_gradients_match_central_differences(imi_fixed_point):
    p, y_star = imi_fixed_point
    grads = {
        m: steady_metric_gradient(p, NAMES, y_star, metric=m, solver=SOLVER)[1] for m in METRICS
    }
    for name in NAMES:
        x = float(getattr(p, name))
        h = 1e-3 * x  # 1e-4 drowns in the integrator noise of a 1e-8 solve
        vals = []
        for sign in (1, -1):
            q = cvsjax.with_values(p, **{name: x + sign * h})
            yq, _, ok = periodic_state(q, y_star, solver=SOLVER)
            assert ok
            vals.append(steady_metrics(q, yq, solver=SOLVER))
        for m in METRICS:
            fd = (vals[0][m] - vals[1][m]) / (2 * h)
            assert grads[m][name] == pytest.approx(fd, rel=1e-4), (m, name)


@pytest.mark.parametrize(
    "solver", [cvsjax.Rodas4, pytest.param(cvsjax.NativeRodas4, marks=pytest.mark.slow)]
)
def test_the_heart_rate_moves_the_end_of_the_beat(imi_fixed_point, solver):
    """HR sets the beat's end, T = 60 / HR, which the step sizes (not differentiated) do
    not carry: d/dHR of a beat's end state and of its samples equals central differences
    (it was zero before rosenbrock.solve added dy(T)/dT = f(T, y(T)))."""
    import jax
    import jax.numpy as jnp

    from cvsjax.solve.integrate import beat

    p, y_star = imi_fixed_point
    tight = solver(rtol=1e-10, atol=1e-10)

    def end_and_samples(hr):
        b = beat(cvsjax.with_values(p, HR=hr), y_star, n_points=7, solver=tight)
        return jnp.concatenate([b.y_end, b.trace[1:-1].reshape(-1)])

    hr = float(p.HR)
    d = np.asarray(jax.jit(jax.jacfwd(end_and_samples))(hr))
    h = 1e-3 * hr
    fd = np.asarray(end_and_samples(hr + h) - end_and_samples(hr - h)) / (2 * h)
    assert np.abs(fd[:12]).max() > 0.1  # the end state does move with HR
    np.testing.assert_allclose(d, fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


@pytest.mark.slow  # ~85 s; the default suite's test_front_door checks jax.grad of this path
def test_forward_derivative_through_traceable_steady_state(imi_fixed_point):
    """jax.jacfwd of a loss through steady.steady_state (custom IFT rule) equals the
    IFT gradient checked against finite differences above."""
    import diffrax
    import jax
    import jax.numpy as jnp

    from cvsjax.model.metrics import beat_metrics
    from cvsjax.solve.integrate import beat
    from cvsjax.solve.steady import steady_state

    p, y_star = imi_fixed_point
    names = ("Ks", "Ees_lvf")

    def esv(theta):
        q = cvsjax.with_values(p, **dict(zip(names, theta)))
        y = steady_state(q, y_star, solver=SOLVER, tol=1e-9).y_start
        b = beat(q, y, solver=SOLVER, adjoint=diffrax.ForwardMode())
        return beat_metrics(q, b.ts, b.trace)["ESV"]

    theta = jnp.array([float(p.Ks), float(p.Ees_lvf)])
    grad = jax.jit(jax.jacfwd(esv))(theta)
    _, ref = steady_metric_gradient(p, names, y_star, metric="ESV", solver=SOLVER)
    np.testing.assert_allclose(np.asarray(grad), [ref[n] for n in names], rtol=1e-5)


@pytest.mark.slow
def test_ift_gradient_equals_the_derivative_of_a_long_brute_force_run(steady):
    """Forward-mode derivative through 150 plain beats from the steady state (the slowest
    beat-to-beat mode decays ~0.88 per beat: 150 beats leave ~1e-8 of it) equals the IFT
    gradient; through 5 beats it does not, so the comparison has teeth."""
    import jax
    import jax.numpy as jnp

    from cvsjax.model.metrics import beat_metrics
    from cvsjax.solve.integrate import beat

    p = cvsjax.preset("imi")
    y_star = jnp.asarray(steady("imi", "smooth").y_start)
    names = ("Ks", "Ees_lvf", "dc")

    def esv_after(theta, n_beats):
        q = cvsjax.with_values(p, **dict(zip(names, theta)))
        y = jax.lax.fori_loop(0, n_beats, lambda i, y: beat(q, y, n_points=2).y_end, y_star)
        b = beat(q, y)
        return beat_metrics(q, b.ts, b.trace)["ESV"]

    theta = jnp.array([float(getattr(p, n)) for n in names])
    _, ift = steady_metric_gradient(p, names, y_star, metric="ESV")
    ift = np.array([ift[n] for n in names])
    long_run = jax.jit(jax.jacfwd(lambda th: esv_after(th, 150)))(theta)
    np.testing.assert_allclose(np.asarray(long_run), ift, rtol=1e-4)
    few = jax.jit(jax.jacfwd(lambda th: esv_after(th, 5)))(theta)
    assert np.max(np.abs(np.asarray(few) - ift) / np.abs(ift)) > 1e-2


# The model family (MODEL.md 11), per new configuration: an atrial parameter and a
# non-mitral one (a venous connection's; the aortic aperture's Ks). Steady states by the
# compiled Anderson loop of the shared steady states (conftest; tol 1e-10: no new compilation,
# ~5-15 s each, where Newton shooting costs minutes); one metric each, one compilation of
# the IFT. Amax_av would be a poor choice: with the scaled R/L form (Aref = Amax) the
# aperture equations depend on A / Amax only, so Amax_av moves nothing but eps's share
# (elasticities ~1e-5).
FAMILY = [
    # ~50 s: in the slow suite with the other (the default suite is over its budget)
    pytest.param("imi_atria", ("AV_delay", "R_pula"), "ESV", marks=pytest.mark.slow),
    # the IFT through four aperture valves costs ~3.5 minutes (compilation included)
    pytest.param("healthy_dynamic_valves", ("E_act_la", "Ks_av"), "SV_forward",
                 marks=pytest.mark.slow),
]  # fmt: skip


def _anderson(p, y0):
    sol = cvsjax.simulate(p, solver=SOLVER, y0=y0, tol=1e-10)
    assert sol.converged
    return sol


@pytest.mark.parametrize("preset,names,metric", FAMILY)
def test_model_family_gradients_match_central_differences(steady, preset, names, metric):
    p = cvsjax.preset(preset)
    base = _anderson(p, steady(preset, "smooth").y_start)
    value, grads = steady_metric_gradient(p, names, base.y_start, metric=metric, solver=SOLVER)
    assert value == pytest.approx(cvsjax.metrics(base)[metric], rel=1e-12)  # the same beat
    for name in names:
        x = float(getattr(p, name))
        h = 1e-3 * x
        q = [cvsjax.with_values(p, **{name: x + sign * h}) for sign in (1, -1)]
        up, down = (cvsjax.metrics(_anderson(qq, base.y_start))[metric] for qq in q)
        fd = (up - down) / (2 * h)
        # the metric depends on the parameter: Ks_av's elasticity of SV_forward is -4.4e-3
        # (the aortic aperture's opening rate moves the forward stroke little), its differences
        # 9e-6 of the value, far above the steady states' noise at tol 1e-10
        assert abs(fd * x / value) > 1e-3
        assert grads[name] == pytest.approx(fd, rel=1e-4), (name, grads[name], fd)


# Reverse mode (jax.grad) through steady_state, per preset: two parameters each, one of
# them the configuration's own (aperture, atrium, aortic aperture). The loss weighs every
# state of y* (a fixed random projection), so a whole row of dy*/dtheta is checked.
REVERSE = {
    "smith2004": ("Ees_lvf", "R_sys"),
    "healthy_heaviside": ("Ees_lvf", "R_sys"),
    "healthy": ("Ks", "Ees_lvf"),
    "imi": ("Ks", "Ees_lvf"),
    "healthy_atria": ("E_act_la", "Ees_lvf"),
    "imi_atria": ("AV_delay", "R_pula"),
    "healthy_dynamic_valves": ("Ks_av", "E_act_la"),
}
REVERSE_SOLVER = cvsjax.Rodas4(rtol=1e-10, atol=1e-10)
"""At rtol 1e-8 the derivative of the scheme on its step sequence and the differences of
solves that choose their own steps part by 1e-5 on smith2004 (R_sys)."""


SENSITIVITY_SOLVER = cvsjax.Ros34PW2(rtol=1e-9, atol=1e-9, max_steps=50_000)
"""ROS34PW2's first-order sensitivities. Order 3, so a tighter rtol than Rodas4's would need
for the same accuracy: at 1e-8 (~7000 steps an IMI beat) healthy_dynamic_valves's Ks_av was
6e-5 off the differences, the other presets within 1e-5; at 1e-9 all are within."""

RULES = {"Rodas4": REVERSE_SOLVER, "Ros34PW2": SENSITIVITY_SOLVER}
"""The two derivative rules: Rodas4's (the derivative of its scheme, second derivatives of
the vector field inside each step) and ROS34PW2's (the forward sensitivity equations with
each step's own W, first derivatives only)."""

RULE_CASES = [
    pytest.param(preset, rule, marks=() if (preset, rule) == ("imi", "Rodas4") else
                 pytest.mark.slow)
    for preset in REVERSE for rule in RULES
]  # fmt: skip
"""Rodas4 on imi by default (~2 min); every other (preset, rule) in the slow suite."""


@functools.cache
def _reverse_case(preset, y_ref):
    """The loss of a preset (a fixed random projection of y*, jitted over the integrator)
    and its central differences by Rodas4 at rtol 1e-10 (shared by both rules)."""
    import jax
    import jax.numpy as jnp

    from cvsjax.solve.steady import steady_state

    p, names = cvsjax.preset(preset), REVERSE[preset]
    y_ref = jnp.asarray(y_ref)
    weights = jnp.asarray(np.random.default_rng(0).uniform(0.5, 1.5, y_ref.shape))

    @jax.jit
    def loss(theta, solver):
        q = cvsjax.with_values(p, **dict(zip(names, theta)))
        s = steady_state(q, y_ref, solver=solver, tol=1e-10)
        return weights @ s.y_start, s.converged

    theta = jnp.array([float(getattr(p, n)) for n in names])
    fds = []
    for k, name in enumerate(names):

        def central(h):
            ends = [loss(theta.at[k].add(sign * h), REVERSE_SOLVER) for sign in (1, -1)]
            assert all(bool(ok) for _, ok in ends), name
            return (float(ends[0][0]) - float(ends[1][0])) / (2 * h)

        h = 3e-3 * float(theta[k])
        fd = (4 * central(h / 2) - central(h)) / 3  # Richardson: the h^2 error removed
        # it does depend: the noise of tol-1e-10 steady states is ~2e-4 on fd * theta
        assert abs(fd * float(theta[k])) > 1e-2, (preset, name, fd)
        fds.append(fd)
    return loss, theta, names, fds


@pytest.mark.parametrize("preset,rule", RULE_CASES)
def test_reverse_mode_through_the_steady_state_matches_central_differences(steady, preset,
                                                                           rule):  # fmt: skip
    """jax.grad of a projection of steady_state's y* equals central differences of steady
    states at tol 1e-10 (rtol 1e-10 solves) to 1e-5 relative, by either derivative rule
    (`RULES`). The differences are Richardson-extrapolated from steps of 3e-3 and 1.5e-3
    relative: plain ones at 1e-3 were 1-3e-5 off on smith2004 and imi_atria, and on
    healthy_dynamic_valves smaller steps drown in the steady states' noise (its Ks_av:
    1.7e-5 off at 3e-4, 1.1e-5 at 1e-3, 3.6e-6 at 3e-3)."""
    import jax

    y_ref = tuple(float(v) for v in steady(preset, "smooth").y_start)
    loss, theta, names, fds = _reverse_case(preset, y_ref)
    grad = np.asarray(jax.grad(lambda th: loss(th, RULES[rule])[0])(theta))
    for k, name in enumerate(names):
        assert grad[k] == pytest.approx(fds[k], rel=1e-5), (preset, name, rule)
