"""The Rodas4 integrator's pieces: the Jacobian by coloured tangents and the inverse of
W = I / (gamma h) - J without pivoting, against dense forward mode and LAPACK."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cvsjax
from cvsjax import rosenbrock
from cvsjax.integrate import _sparsity, beat
from cvsjax.layout import layout_of
from cvsjax.model import vector_field
from cvsjax.smoothing import Smoothing


def _field(name):
    p = cvsjax.preset(name)
    return p, jax.jit(lambda t, y: vector_field(t, y, p, "smooth", Smoothing()))


@pytest.fixture(scope="module")
def beats():
    """Per preset: (field, save times, states) of a beat from Smith's start."""
    out = {}
    for name in cvsjax.PRESETS:
        p, f = _field(name)
        b = beat(p, cvsjax.initial_state(p), n_points=201)
        out[name] = (f, b.ts, b.trace)
    return out


@pytest.mark.parametrize("name", cvsjax.PRESETS)
def test_colouring_is_valid(name):
    lay = layout_of(cvsjax.preset(name))
    pattern, colour = lay.jacobian_pattern, _sparsity(lay).colour
    assert colour.max() + 1 < pattern.shape[1]  # fewer tangents than columns
    for c in range(colour.max() + 1):
        rows = pattern[:, colour == c]
        assert (rows.sum(axis=1) <= 1).all()  # structurally orthogonal columns


@pytest.mark.parametrize("name", cvsjax.PRESETS)
def test_coloured_jacobian_equals_the_dense_one(name, beats):
    f, ts, trace = beats[name]
    sparsity = _sparsity(layout_of(cvsjax.preset(name)))
    rng = np.random.default_rng(1)
    # the beat's states, and wild ones around them (every gate state, any sign)
    wild = 1 + 0.5 * rng.standard_normal((21, trace.shape[-1]))
    ys = np.concatenate([np.asarray(trace), np.asarray(trace[::10]) * wild])
    tt = np.concatenate([np.asarray(ts), np.asarray(ts[::10])])  # fmt: skip
    dense = jax.vmap(lambda t, y: rosenbrock._value_and_jacobian(f, t, y))(tt, ys)
    coloured = jax.vmap(lambda t, y: rosenbrock._value_and_jacobian(f, t, y, sparsity))(tt, ys)
    for a, b in zip(jax.tree.leaves(dense), jax.tree.leaves(coloured)):
        np.testing.assert_allclose(b, a, rtol=1e-13, atol=1e-300)
    outside = ~sparsity.pattern[None, :, 1:]
    assert np.all(np.asarray(dense[1][1])[np.broadcast_to(outside, dense[1][1].shape)] == 0)


@pytest.mark.parametrize("name", cvsjax.PRESETS)
def test_inverse_without_pivoting_is_as_good_as_lapack(name, beats):
    f, ts, trace = beats[name]
    jac = jax.vmap(lambda t, y: rosenbrock._value_and_jacobian(f, t, y)[1][1])(ts, trace)
    eye = jnp.eye(trace.shape[-1])
    for h in 10.0 ** np.arange(-8.0, 0.6, 0.5):
        w = eye / (rosenbrock.GAMMA * h) - jac
        ours = jax.vmap(rosenbrock.inverse_without_pivoting)(w)
        lapack = jax.vmap(jnp.linalg.inv)(w)
        res = jnp.max(jnp.abs(w @ ours - eye), axis=(1, 2))
        res_lapack = jnp.max(jnp.abs(w @ lapack - eye), axis=(1, 2))
        assert jnp.all(jnp.isfinite(ours)), h
        assert float(jnp.max(res)) < 1e-9, h
        assert float(jnp.max(res / (res_lapack + 1e-16))) < 1e3, h
