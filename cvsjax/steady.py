"""Periodic steady state by Newton shooting, and its derivatives by the implicit function theorem.

The beat map Phi (start-of-beat state -> state one beat later) conserves total volume, so
it has an eigenvalue 1 along it: the fixed point is sought in the 11 reduced coordinates
z of `model.reduce_state`.
Derivatives use forward mode through the smooth law's solve; the exact law's event
times carry no sensitivities there, so only the smooth law is differentiated.
"""

from __future__ import annotations

import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np

from .integrate import SolverConfig, beat, state_change, state_scale
from .metrics import beat_metrics
from .model import full_state, reduce_state
from .parameters import Parameters, initial_state, with_values
from .smoothing import Smoothing

ANDERSON_MEMORY = 5
ANDERSON_WARMUP = 4
"""Anderson keeps the last 5 iterates and starts after 4 plain beats."""


def anderson_step(xs, gs, count):
    """Next iterate of type-II Anderson acceleration.

    `xs`, `gs`: (memory + 1, n) past iterates and their images under the map, newest
    last, of which the newest `count` are valid (fixed shapes: traceable). Minimises the
    combined residual g - x over the valid differences (least squares, SVD).
    """
    f = gs - xs
    d_f, d_g = f[1:] - f[:-1], gs[1:] - gs[:-1]
    valid = jnp.arange(d_f.shape[0]) >= d_f.shape[0] - (count - 1)
    d_f = jnp.where(valid[:, None], d_f, 0.0)
    gamma = jnp.linalg.lstsq(d_f.T, f[-1])[0]
    return gs[-1] - jnp.where(valid, gamma, 0.0) @ d_g


def _push(history, row):
    return jnp.concatenate([history[1:], row[None]], axis=0)


def _beat_residual_and_trace(z, params, smoothing, config):
    y0 = full_state(z, params.V_total)
    y1, ts, trace, steps, ok, _ = beat(
        params, y0, law="smooth", smoothing=smoothing, config=config,
        adjoint=diffrax.ForwardMode(),
    )  # fmt: skip
    return reduce_state(y1) - z, (ts, trace, ok)


@functools.partial(jax.jit, static_argnames=("config",))
def _newton_pieces(params, smoothing, z, config):
    def fn(zz):
        res, (_, _, ok) = _beat_residual_and_trace(zz, params, smoothing, config)
        return res, (res, ok)

    jac, (res, ok) = jax.jacfwd(fn, has_aux=True)(z)
    return res, jac, ok


def periodic_state(
    params: Parameters,
    y0,
    *,
    smoothing: Smoothing | None = None,
    config: SolverConfig = SolverConfig(),
    tol: float = 1e-11,
    max_iter: int = 12,
):
    """Fixed point of the smooth law's beat map by Newton shooting from `y0` (12,).

    Stops when the Newton update is below `tol` relative (or stalls at integrator noise).
    Returns `(y_star, iterations, converged)`. Start from a few brute-force beats.
    """
    smoothing = Smoothing() if smoothing is None else smoothing
    z = reduce_state(jnp.asarray(y0))
    scale = jnp.abs(z) + 1.0
    last = np.inf
    for it in range(1, max_iter + 1):
        res, jac, ok = _newton_pieces(params, smoothing, z, config)
        if not bool(ok):
            return full_state(z, params.V_total), it, False
        step = jnp.linalg.solve(jac, -res)
        z = z + step
        size = float(jnp.max(jnp.abs(step) / scale))
        if size < tol or (size > 0.5 * last and size < 1e3 * tol):
            return full_state(z, params.V_total), it, True
        last = size
    return full_state(z, params.V_total), max_iter, False


def steady_metric_gradient(
    params: Parameters,
    names,
    y_star,
    *,
    metric: str,
    smoothing: Smoothing | None = None,
    config: SolverConfig = SolverConfig(),
):
    """d metric / d parameter at the periodic steady state `y_star`, by the implicit
    function theorem: dz*/dtheta = -(dF/dz)^-1 dF/dtheta with F(z) = Phi(z) - z.

    **Arguments:** `names`: flat parameter names; `metric`: a name of
    `cvsjax.metrics.waveform_metrics`. **Returns:** `(value, {name: derivative})`.
    """
    smoothing = Smoothing() if smoothing is None else smoothing
    names = tuple(names)
    theta = jnp.stack([jnp.asarray(getattr(params, n), dtype=jnp.float64) for n in names])
    z_star = reduce_state(jnp.asarray(y_star))
    value, ((f_z, f_theta), (m_z, m_theta)) = _metric_jacobians(
        params, smoothing, z_star, theta, names, metric, config
    )
    dz_dtheta = -jnp.linalg.solve(f_z, f_theta)
    grad = m_theta + m_z @ dz_dtheta
    return float(value), {n: float(g) for n, g in zip(names, grad)}


def _residual_and_metrics(z, params, smoothing, config):
    res, (ts, trace, _) = _beat_residual_and_trace(z, params, smoothing, config)
    return res, beat_metrics(params, ts, trace)


@functools.partial(jax.jit, static_argnames=("config",))
def _steady_metrics(params, smoothing, z, config):
    return _residual_and_metrics(z, params, smoothing, config)[1]


def steady_metrics(params, y_star, *, smoothing=None, config: SolverConfig = SolverConfig()):
    """`waveform_metrics` (name -> float) of the smooth-law beat from `y_star`."""
    smoothing = Smoothing() if smoothing is None else smoothing
    out = _steady_metrics(params, smoothing, reduce_state(jnp.asarray(y_star)), config)
    return {k: float(v) for k, v in out.items()}


@functools.partial(jax.jit, static_argnames=("names", "metric", "config"))
def _metric_jacobians(params, smoothing, z, theta, names, metric, config):
    def fn(z, theta):
        p = with_values(params, **dict(zip(names, theta)))
        res, metrics = _residual_and_metrics(z, p, smoothing, config)
        return (res, metrics[metric]), metrics[metric]

    jacobians, value = jax.jacfwd(fn, argnums=(0, 1), has_aux=True)(z, theta)
    return value, jacobians


def steady_state(
    params: Parameters,
    y0=None,
    *,
    law: str = "smooth",
    smoothing: Smoothing | None = None,
    config: SolverConfig = SolverConfig(n_points=2),
    tol: float = 1e-6,
    max_beats: int = 60,
):
    """Periodic steady state by Anderson acceleration, traceable: jit it, vmap it, and
    (smooth law) differentiate it in forward mode (`jax.jvp`, `jax.jacfwd`).

    4 plain beats, then type-II Anderson (memory 5) on the volume-constrained beat map;
    after a failed beat it restarts from the best state seen. One `lax.while_loop` with
    fixed shapes and no host round trip (`cvsjax.simulate` runs the same loop). Its
    derivative with respect to `params` is the implicit-function-theorem one at the fixed
    point, dz*/dtheta = (I - dPhi/dz)^-1 dPhi/dtheta, never a derivative of the
    iterations; the smoothing widths and `y0` get no derivative.

    **Returns:** `(y_start, change, beats, converged)`: the start-of-beat state whose
    beat changes it by `change` (< `tol` when `converged`) and the beats used.
    """
    y0 = initial_state(params) if y0 is None else jnp.asarray(y0)
    smoothing = Smoothing() if smoothing is None else smoothing
    return _steady_state(params, y0, smoothing, law, config, tol, max_beats)[:4]


def anderson_loop(params, y0, smoothing, law, config, tol, max_beats, beat_limit=None):
    """The Anderson iteration of `steady_state`, with everything `cvsjax.simulate` reports.

    `beat_limit` (traceable, <= `max_beats`) stops earlier without a new compilation.

    **Returns:** `(y, change, beats, converged, history, best_y, last)`: `history`
    (max_beats,) the change after each beat (inf past `beats`), `best_y` the start state
    of the smallest change, and `last` = `(y_start, y_end, trace, steps, ok, segments)` of
    the last beat integrated (its start is `y` when converged).
    """
    scale = state_scale(y0)
    hist = jnp.zeros((ANDERSON_MEMORY + 1, scale.shape[-1]))
    inf = jnp.asarray(jnp.inf)
    scaled = lambda y: reduce_state(y) / scale  # noqa: E731
    shapes = jax.eval_shape(lambda y: beat(params, y, law=law, smoothing=smoothing,
                                           config=config), y0)  # fmt: skip
    zeros = [jnp.zeros(a.shape, a.dtype) for a in shapes]
    last0 = (y0, zeros[0], zeros[2], zeros[3], zeros[4], zeros[5])
    history0 = jnp.full((max_beats,), jnp.inf)

    def body(carry):
        k, y, xs, gs, count, _, _, best_y, best_c, history, _ = carry
        y1, _, trace, steps, ok_solve, seg = beat(
            params, y, law=law, smoothing=smoothing, config=config
        )
        change = state_change(y, y1)
        ok = ok_solve & jnp.isfinite(change) & jnp.all(jnp.isfinite(y1))
        done = ok & (change < tol)
        better = ok & (change < best_c)
        best_y = jnp.where(better, y, best_y)
        best_c = jnp.where(better, change, best_c)
        xs, gs = _push(xs, scaled(y)), _push(gs, scaled(y1))
        count = jnp.minimum(count + 1, ANDERSON_MEMORY + 1)
        g_next = jnp.where(k + 1 > ANDERSON_WARMUP, anderson_step(xs, gs, count), gs[-1])
        y_next = full_state(g_next * scale, params.V_total)
        y_next = jnp.where(ok, y_next, best_y)
        count = jnp.where(ok, count, 0)
        y_next = jnp.where(done, y, y_next)
        history = history.at[k].set(jnp.where(ok, change, jnp.nan))
        last = (y, y1, trace, steps, ok_solve, seg)
        stop = done | (~ok & jnp.isinf(best_c))  # the start state itself fails
        return k + 1, y_next, xs, gs, count, change, stop, best_y, best_c, history, last

    limit = max_beats if beat_limit is None else jnp.minimum(beat_limit, max_beats)

    def cond(carry):
        k, *_, stop, _, _, _, _ = carry
        return (~stop) & (k < limit)

    carry = (0, y0, hist, hist, 0, inf, False, y0, inf, history0, last0)
    k, y, *_, change, _, best_y, _, history, last = jax.lax.while_loop(cond, body, carry)
    return y, change, k, change < tol, history, best_y, last


@functools.partial(jax.custom_jvp, nondiff_argnums=(3, 4, 5, 6))
def _steady_state(params, y0, smoothing, law, config, tol, max_beats):
    return anderson_loop(params, y0, smoothing, law, config, tol, max_beats)[:4]


@_steady_state.defjvp
def _steady_state_jvp(law, config, tol, max_beats, primals, tangents):
    if law != "smooth":
        raise NotImplementedError(
            "steady_state is differentiable with the smooth law only (the exact law's "
            "event times carry no sensitivities)"
        )
    params, y0, smoothing = primals
    t_params = tangents[0]
    out = _steady_state(params, y0, smoothing, law, config, tol, max_beats)
    y_star, change, beats, done = out
    z_star = reduce_state(y_star)

    def reduced_map(z, p):
        y1 = beat(
            p, full_state(z, p.V_total), law=law, smoothing=smoothing, config=config,
            adjoint=diffrax.ForwardMode(),
        )[0]  # fmt: skip
        return reduce_state(y1)

    jac = jax.jacfwd(reduced_map)(z_star, params)
    _, rhs = jax.jvp(lambda p: reduced_map(z_star, p), (params,), (t_params,))
    dz = jnp.linalg.solve(jnp.eye(jac.shape[0]) - jac, rhs)
    _, dy = jax.jvp(full_state, (z_star, params.V_total), (dz, t_params.V_total))
    float0 = jax.dtypes.float0
    return out, (dy, jnp.zeros_like(change), np.zeros(jnp.shape(beats), float0),
                 np.zeros(jnp.shape(done), float0))  # fmt: skip
