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
from cvsjax import rosenbrock
from cvsjax.integrate import _sparsity
from cvsjax.layout import layout_of
from cvsjax.model import modes_from_state, vector_field
from cvsjax.smoothing import Smoothing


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
    """Per preset: (params, save times, states) of its smooth-law steady beat (the
    session's), every fifth of the 1001 samples."""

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
        assert float(jnp.max(res / (res_lapack + 1e-16))) < 1e3, h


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
