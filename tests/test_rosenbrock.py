"""The Rodas4 integrator's pieces: the Jacobian by coloured tangents and the inverse of
W = I / (gamma h) - J without pivoting, against dense forward mode and LAPACK."""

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
from cvsjax.model import vector_field
from cvsjax.smoothing import Smoothing


@functools.cache
def _jacobians(layout, coloured):
    """f(t, y) and [df/dt, df/dy] over a batch of states, dense or by coloured tangents:
    compiled once per configuration (the presets' values are arguments)."""
    sparsity = _sparsity(layout) if coloured else None

    def at(p, t, y):
        f = lambda t, y: vector_field(t, y, p, "smooth", Smoothing())  # noqa: E731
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


@pytest.mark.parametrize("name", slow_beyond(ONE_PER_CONFIGURATION))
def test_coloured_jacobian_equals_the_dense_one(name, beats):
    p, ts, trace = beats(name)
    lay = layout_of(p)
    rng = np.random.default_rng(1)
    # the beat's states, and wild ones around them (every gate state, any sign)
    wild = 1 + 0.5 * rng.standard_normal((21, trace.shape[-1]))
    ys = np.concatenate([np.asarray(trace), np.asarray(trace[::10]) * wild])
    tt = np.concatenate([np.asarray(ts), np.asarray(ts[::10])])  # fmt: skip
    dense = _jacobians(lay, False)(p, tt, ys)
    coloured = _jacobians(lay, True)(p, tt, ys)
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
