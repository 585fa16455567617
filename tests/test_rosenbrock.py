"""The Rodas4 integrator's pieces: the Jacobian by coloured tangents and the inverse of
W = I / (gamma h) - J without pivoting, against dense forward mode and LAPACK; events
located on the continuous extension, against closed forms."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configurations import ONE_PER_CONFIGURATION, slow_beyond

import cvsjax
from cvsjax.model.equations import modes_from_state, vector_field
from cvsjax.model.layout import layout_of
from cvsjax.model.smoothing import Smoothing
from cvsjax.solve import rosenbrock
from cvsjax.solve.solver import sparsity_of as _sparsity


@functools.cache
def _jacobians(layout, coloured, law="smooth"):
    """f(t, y) and [df/dt, df/dy] over a batch of states, dense or by coloured tangents:
    compiled once per configuration (the presets' values are arguments). The exact law's
    at the modes each state implies."""
    sparsity = _sparsity(layout) if coloured else None

    def at(p, t, y):
        if law == "smooth":
            f = lambda t, y: vector_field(t, y, p, "smooth", Smoothing())  # noqa: E731
        else:
            modes = modes_from_state(t, y, p)
            f = lambda t, y: vector_field(t, y, p, "exact", None, modes)  # noqa: E731
        return rosenbrock._value_and_jacobian(f, t, y, sparsity)

    return jax.jit(jax.vmap(at, in_axes=(None, 0, 0)))


@pytest.fixture(scope="module")
def beats(steady):
    """Per preset: (params, save times, states) of its smooth-law steady beat (the test
    run's shared one, conftest), every fifth of the 1001 samples."""

    def get(name):
        sol = steady(name, "smooth")
        trace = np.stack([sol[n] for n in layout_of(sol.params).names], axis=-1)
        return sol.params, sol.t[::5], trace[::5]

    return get


@pytest.mark.parametrize("name", cvsjax.PRESETS)
def test_colouring_is_valid(name):
    lay = layout_of(cvsjax.preset(name))
    pattern, colour = lay.jacobian_pattern, _sparsity(lay).colour
    assert colour.max() + 1 < pattern.shape[1]  # fewer tangents than columns
    for c in range(colour.max() + 1):
        rows = pattern[:, colour == c]
        assert (rows.sum(axis=1) <= 1).all()  # structurally orthogonal columns


@pytest.mark.parametrize("law", ["smooth", "exact"])
@pytest.mark.parametrize("name", slow_beyond(ONE_PER_CONFIGURATION))
def test_coloured_jacobian_equals_the_dense_one(name, beats, law):
    """Also the exact law's (both laws share one sparsity pattern)."""
    p, ts, trace = beats(name)
    lay = layout_of(p)
    rng = np.random.default_rng(1)
    # the beat's states, and wild ones around them (every gate state, any sign)
    wild = 1 + 0.5 * rng.standard_normal((21, trace.shape[-1]))
    ys = np.concatenate([np.asarray(trace), np.asarray(trace[::10]) * wild])
    tt = np.concatenate([np.asarray(ts), np.asarray(ts[::10])])  # fmt: skip
    dense = _jacobians(lay, False, law)(p, tt, ys)
    coloured = _jacobians(lay, True, law)(p, tt, ys)
    for a, b in zip(jax.tree.leaves(dense), jax.tree.leaves(coloured)):
        np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-300)
    outside = ~_sparsity(lay).pattern[None, :, 1:]
    assert np.all(np.asarray(dense[1][1])[np.broadcast_to(outside, dense[1][1].shape)] == 0)


@pytest.mark.parametrize("name", slow_beyond(ONE_PER_CONFIGURATION))
def test_inverse_without_pivoting_is_as_good_as_lapack(name, beats):
    """W = I / (gamma h) - J on the steady beat for h from 1e-8 s to 3 s: the residual is
    below the 1e-8 of rosenbrock.inverse_without_pivoting's docstring, and, for the steps a
    beat can take (h <= T), below 1e-9 or 3 x LAPACK's own residual (W's condition number
    reaches 4e10 on healthy_dynamic_valves' beat, LAPACK's residual 8e-10)."""
    p, ts, trace = beats(name)
    jac = _jacobians(layout_of(p), False)(p, ts, trace)[1][1]
    eye = jnp.eye(trace.shape[-1])
    for h in 10.0 ** np.arange(-8.0, 0.6, 0.5):
        w = eye / (rosenbrock.GAMMA * h) - jac
        ours = jax.vmap(rosenbrock.inverse_without_pivoting)(w)
        lapack = jax.vmap(jnp.linalg.inv)(w)
        res = jnp.max(jnp.abs(w @ ours - eye), axis=(1, 2))
        res_lapack = jnp.max(jnp.abs(w @ lapack - eye), axis=(1, 2))
        assert jnp.all(jnp.isfinite(ours)), h
        if h <= float(p.period):  # LAPACK's own residual reaches 8e-10 on the family's beats
            assert float(jnp.max(res)) < max(1e-9, 3 * float(jnp.max(res_lapack))), h
        assert float(jnp.max(res)) < 1e-8, h
        # and never 1e3 x LAPACK's, but where both are round-off (healthy_atria at
        # h = 3.2 s: 6.5e-12 against 2.5e-13 on the Intel Xeon, 1177x)
        assert float(jnp.max(res / (res_lapack + 1e-12))) < 1e3, h


def _oscillator_to_event(y0, ts, start_at_zero=False):
    """y = (cos t, -sin t) from t = 0 (or a quarter period on, where cos = 0): Rodas4 to
    the event cos t = 0, decreasing; at tight tolerances."""
    t0 = 0.5 * np.pi if start_at_zero else 0.0
    return rosenbrock.solve(
        lambda t, y: jnp.stack([y[1], -y[0]]), t0, 5.0, y0, ts, rtol=1e-10, atol=1e-10,
        max_steps=10_000, event=lambda t, y: y[0],
    )  # fmt: skip


def test_an_event_is_located_on_the_continuous_extension():
    ts = jnp.array([0.3, 1.2, 1.5, 2.0, 4.0])
    sol = jax.jit(_oscillator_to_event)(jnp.array([1.0, 0.0]), ts)
    assert bool(sol.ok) and bool(sol.event)
    assert abs(float(sol.t) - 0.5 * np.pi) < 1e-9
    np.testing.assert_allclose(sol.y, [0.0, -1.0], atol=1e-8)
    # the save times before the event filled from the extension, the later ones not
    np.testing.assert_allclose(sol.ys[:3, 0], np.cos(ts[:3]), atol=1e-8)
    assert np.all(np.asarray(sol.ys[3:]) == 0)


def test_a_condition_that_starts_at_zero_does_not_trigger_and_no_event_reaches_t1():
    """diffrax's rule: from > 0 to <= 0. cos t starts a quarter period on at 0 and falls:
    no event, the solve reaches t1 = 5 (and goes past the next zero, rising, at 3 pi/2)."""
    sol = jax.jit(_oscillator_to_event, static_argnums=2)(
        jnp.array([0.0, -1.0]), jnp.array([5.0]), True
    )
    assert bool(sol.ok) and not bool(sol.event) and float(sol.t) == 5.0
    np.testing.assert_allclose(sol.y[0], np.cos(5.0), atol=1e-8)


def test_events_in_vmapped_lanes_are_each_their_own():
    """Lanes with different start phases stop at their own event times."""
    phases = jnp.array([0.0, 0.4, 1.0])
    y0 = jnp.stack([jnp.cos(phases), -jnp.sin(phases)], axis=-1)
    sol = jax.jit(jax.vmap(_oscillator_to_event, in_axes=(0, None)))(y0, jnp.array([0.1]))
    assert np.all(np.asarray(sol.event))
    np.testing.assert_allclose(sol.t, 0.5 * np.pi - phases, atol=1e-9)


def _decaying_oscillator(rate, ts):
    """y = exp(-rate t) (cos t, -sin t) on [0, 6] at loose tolerances: long steps."""
    return rosenbrock.solve(
        lambda t, y: jnp.stack([y[1], -y[0]]) - rate * y, 0.0, 6.0, jnp.array([1.0, 0.0]), ts,
        rtol=1e-7, atol=1e-7, max_steps=10_000,
    )  # fmt: skip


def test_saves_in_any_order_and_many_per_step_are_the_continuous_extension():
    """Save times in any order, at t0 and t1, and many more per step than a window of
    `SAVE_WINDOW`: the closed form at every one, the same in sorted order bit for bit, and
    the same in a vmapped batch whose lanes stop after different numbers of steps."""
    grid = np.linspace(0.0, 6.0, 3001)
    order = np.random.default_rng(0).permutation(grid.size)
    ts = jnp.asarray(grid[order])
    sol = jax.jit(_decaying_oscillator)(0.3, ts)
    assert bool(sol.ok)
    assert int(sol.steps) * 2 * rosenbrock.SAVE_WINDOW < grid.size  # steps over many saves
    exact = np.exp(-0.3 * grid)[:, None] * np.stack([np.cos(grid), -np.sin(grid)], axis=-1)
    np.testing.assert_allclose(np.asarray(sol.ys), exact[order], atol=2e-6)
    in_order = jax.jit(_decaying_oscillator)(0.3, jnp.asarray(grid))
    np.testing.assert_array_equal(np.asarray(sol.ys), np.asarray(in_order.ys)[order])
    rates = jnp.array([0.3, 3.0, 0.0])
    batch = jax.jit(jax.vmap(_decaying_oscillator, in_axes=(0, None)))(rates, ts)
    assert len(set(np.asarray(batch.steps).tolist())) == 3  # lanes stop apart
    for i, rate in enumerate(rates):
        alone = jax.jit(_decaying_oscillator)(rate, ts)
        assert int(batch.steps[i]) == int(alone.steps)
        np.testing.assert_allclose(
            np.asarray(batch.ys[i]), np.asarray(alone.ys), rtol=0, atol=1e-13
        )
        np.testing.assert_allclose(np.asarray(batch.y[i]), np.asarray(alone.y), rtol=0, atol=1e-13)


# ROS34PW2, the W-method whose tangents hold the step's W fixed, against Rodas4: a
# nonlinear, non-autonomous system with closed forms, y1' = -p y1^2 (y1 = 1 / (1 + p t)),
# y2' = -5 y2 + p t, and its sensitivities d y / d p, at fixed steps over [0, 1].
_LAM = 5.0


def _closed_form(p, t):
    y = [1.0 / (1.0 + p * t), p * (t / _LAM - 1 / _LAM**2 + np.exp(-_LAM * t) / _LAM**2)]
    dy_dp = [-t / (1.0 + p * t) ** 2, t / _LAM - 1 / _LAM**2 + np.exp(-_LAM * t) / _LAM**2]
    return np.array(y), np.array(dy_dp)


def _field(p):
    return lambda t, y: jnp.stack([-p * y[0] ** 2, -_LAM * y[1] + p * t])


def _fixed_steps(method, n, p=2.0):
    """y(1) and dy(1)/dp after n equal steps (jax.jvp through the steps)."""

    def run(p):
        step = lambda i, y: rosenbrock._step(_field(p), i / n, y, 1.0 / n, None, method)[0]  # noqa: E731
        return jax.lax.fori_loop(0, n, step, jnp.array([1.0, 0.0]))

    y, dy = jax.jvp(run, (p,), (1.0,))
    exact_y, exact_dy = _closed_form(p, 1.0)
    return np.max(np.abs(np.asarray(y) - exact_y)), np.max(np.abs(np.asarray(dy) - exact_dy))


def _observed_orders(method):
    errors = np.array([_fixed_steps(method, n) for n in (20, 40, 80, 160)])
    return np.log2(errors[:-1] / errors[1:]).T  # (value orders, sensitivity orders)


def test_ros34pw2_sensitivities_keep_order_3_with_the_steps_own_w():
    """A W-method's order holds for any matrix in W, so tangents taken with W and f_t held
    fixed (the forward sensitivity equations by the same method, no second derivatives)
    converge at order 3, like the values. The same freezing on Rodas4, not a W-method,
    drops its sensitivities to order 1 (why Rodas4's tangents differentiate its Jacobian)."""
    values, sensitivities = _observed_orders(rosenbrock.ROS34PW2)
    assert np.all(values > 2.9) and np.all(sensitivities > 2.6), (values, sensitivities)
    values, sensitivities = _observed_orders(rosenbrock.RODAS4)
    assert np.all(values > 3.8) and np.all(sensitivities > 3.8), (values, sensitivities)
    frozen_rodas4 = rosenbrock.RODAS4._replace(frozen=True)
    _, sensitivities = _observed_orders(frozen_rodas4)
    assert np.all(sensitivities < 1.3), sensitivities


def test_ros34pw2_standard_coefficients_meet_the_w_order_conditions():
    """The order-3 conditions of W-methods (Hairer & Wanner IV.7, Table 7.1, any matrix in
    W), on the standard-form coefficients the transformed tableau was built from: read back
    from the transformed tableau, Gamma = diag(1 / gamma) - C inverted, alpha = a Gamma."""
    m = rosenbrock.ROS34PW2
    s = len(m.m)
    lower = lambda rows: np.array([list(r) + [0.0] * (s - len(r)) for r in rows])  # noqa: E731
    big_gamma = np.linalg.inv(np.eye(s) / m.gamma - lower(m.cc))
    alpha = lower(m.a) @ big_gamma
    b = np.asarray(m.m) @ big_gamma
    one, c = np.ones(s), alpha @ np.ones(s)
    np.testing.assert_allclose(c, m.c, atol=1e-14)
    np.testing.assert_allclose(big_gamma @ one, m.d, atol=1e-14)
    conditions = {
        "b 1 = 1": (b @ one, 1.0),
        "b alpha 1 = 1/2": (b @ c, 0.5),
        "b Gamma 1 = 0": (b @ big_gamma @ one, 0.0),
        "b c^2 = 1/3": (b @ c**2, 1 / 3),
        "b alpha c = 1/6": (b @ alpha @ c, 1 / 6),
        "b alpha Gamma 1 = 0": (b @ alpha @ big_gamma @ one, 0.0),
        "b Gamma alpha 1 = 0": (b @ big_gamma @ c, 0.0),
        "b Gamma Gamma 1 = 0": (b @ big_gamma @ big_gamma @ one, 0.0),
    }
    for name, (value, expected) in conditions.items():
        assert value == pytest.approx(expected, abs=1e-12), name


def test_ros34pw2_adaptive_solve_and_its_continuous_extension():
    """Adaptive ROS34PW2 (cubic Hermite extension) reaches the closed form at t = 1 and at
    the save times; an event on it is located like Rodas4's."""
    ts = jnp.array([0.05, 0.3, 0.77, 1.0])
    sol = jax.jit(
        lambda: rosenbrock.solve(_field(2.0), 0.0, 1.0, jnp.array([1.0, 0.0]), ts, rtol=1e-9,
                                 atol=1e-9, max_steps=10_000, method=rosenbrock.ROS34PW2)
    )()  # fmt: skip
    assert bool(sol.ok)
    exact = np.stack([_closed_form(2.0, float(t))[0] for t in ts])
    np.testing.assert_allclose(sol.ys, exact, atol=1e-8)
    oscillator = rosenbrock.solve(
        lambda t, y: jnp.stack([y[1], -y[0]]), 0.0, 5.0, jnp.array([1.0, 0.0]), ts,
        rtol=1e-10, atol=1e-10, max_steps=20_000, event=lambda t, y: y[0],
        method=rosenbrock.ROS34PW2,
    )  # fmt: skip
    assert bool(oscillator.event) and abs(float(oscillator.t) - 0.5 * np.pi) < 1e-8


def test_a_ros34pw2_beat_of_the_model_is_rodas4s(steady):
    """On the model (IMI's steady beat, smooth law), ROS34PW2 and Rodas4 at rtol 1e-9 give
    the same samples to 3e-7 relative to |state| + 1 (measured 1.0e-7: ROS34PW2's error,
    order 3, is ~100x its rtol here; Rodas4's is below it)."""
    from cvsjax.solve.integrate import beat

    sol = steady("imi", "smooth")
    p, y0 = sol.params, jnp.asarray(sol.y_start)
    run = jax.jit(lambda solver: beat(p, y0, solver=solver, n_points=101))
    w = run(cvsjax.Ros34PW2(rtol=1e-9, atol=1e-9))
    r = run(cvsjax.Rodas4(rtol=1e-9, atol=1e-9))
    assert bool(w.ok) and bool(r.ok) and int(w.steps) > int(r.steps)  # order 3 against 4
    scale = np.abs(np.asarray(r.trace)) + 1.0
    assert np.max(np.abs(np.asarray(w.trace - r.trace)) / scale) < 3e-7
