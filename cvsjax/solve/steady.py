"""Periodic steady state (Anderson-accelerated beats, `steady_beat`; or Newton on the beat map,
`periodic_state`), and its derivatives by the implicit function theorem.

The beat map Phi (start-of-beat state -> state one beat later) conserves total volume, so
it has an eigenvalue 1 along it: the fixed point is sought in the reduced coordinates z of
`cvsjax.model.layout.Layout.reduce` (one fewer than the states).
Derivatives (forward and reverse mode) follow the implicit function theorem at the fixed
point, with the beat map's Jacobians taken in forward mode through the smooth law's solve
from the primal values only: the rules are linear in the tangents, so `jax.grad` transposes
them (and costs what `jax.jacfwd` over the perturbed parameters costs). The exact law's
event times carry no sensitivities there, so only the smooth law is differentiated.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Bool, Float, Int

from ..model.equations import vector_field
from ..model.layout import layout_of
from ..model.metrics import beat_metrics
from ..model.parameters import Parameters, initial_state, with_values
from ..model.smoothing import Smoothing
from .integrate import Beat, beat, state_scale
from .results import RESULTS, classify
from .solver import Solver, resolve
from .tangents import contract, live_leaves, with_leaves

ANDERSON_MEMORY = 5
ANDERSON_WARMUP = 4
"""Anderson keeps the last 5 iterates and starts after 4 plain beats."""
STEADY_N_POINTS = 2
"""Samples saved per beat while iterating (only the end state is needed)."""


class SteadyState(eqx.Module):
    """What the steady-state iteration found (states in `layout_of(params).names` order).

    **Fields:**
    - `y_start`: the start-of-beat state whose beat changes it by `change` (< `tol` when
      converged); differentiable (smooth law, forward and reverse mode) by the implicit
      function theorem.
    - `change`: the last beat's `cvsjax.solve.integrate.state_change`; `beats`: beats integrated.
    - `result`: a `cvsjax.RESULTS` item (converged, max_beats or solver_failure; the
      nonphysical check needs the sampled beat: `cvsjax.model.metrics.physical`).
    - `history`: (max_beats,) the change after each beat (inf past `beats`, NaN for a
      failed beat); `best_y`: the start state of the smallest change.
    - `last`: the last beat integrated (`anderson_loop` only; None from `steady_state`).
    """

    y_start: Float[Array, "... n"]
    change: Float[Array, "..."]
    beats: Int[Array, "..."]
    result: RESULTS
    history: Float[Array, "... max_beats"]
    best_y: Float[Array, "... n"]
    last: Beat | None = None

    @property
    def converged(self) -> Bool[Array, "..."]:
        return self.result == RESULTS.converged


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


def _beat_residual_and_trace(z, params, smoothing, solver):
    lay = layout_of(params)
    out = beat(params, lay.full(z, params.V_total), smoothing=smoothing, solver=solver,
               adjoint=diffrax.ForwardMode())  # fmt: skip
    return lay.reduce(out.y_end) - z, out


@jax.jit
def _newton_pieces(params, smoothing, z, solver):
    def fn(zz):
        res, out = _beat_residual_and_trace(zz, params, smoothing, solver)
        return res, (res, out.ok)

    jac, (res, ok) = jax.jacfwd(fn, has_aux=True)(z)
    return res, jac, ok


def periodic_state(
    params: Parameters,
    y0,
    *,
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    tol: float = 1e-11,
    max_iter: int = 12,
):
    """Fixed point of the smooth law's beat map by Newton's method on the beat map from `y0`.

    Stops when the Newton update is below `tol` relative (or stalls at integrator noise).
    Returns `(y_star, iterations, converged)`. Start from a few brute-force beats.
    """
    smoothing = Smoothing.or_default(smoothing)
    solver = resolve(solver, "smooth")
    lay = layout_of(params)
    z = lay.reduce(jnp.asarray(y0))
    scale = jnp.abs(z) + 1.0
    last = np.inf
    for it in range(1, max_iter + 1):
        res, jac, ok = _newton_pieces(params, smoothing, z, solver)
        if not bool(ok):
            return lay.full(z, params.V_total), it, False
        step = jnp.linalg.solve(jac, -res)
        z = z + step
        size = float(jnp.max(jnp.abs(step) / scale))
        if size < tol or (size > 0.5 * last and size < 1e3 * tol):
            return lay.full(z, params.V_total), it, True
        last = size
    return lay.full(z, params.V_total), max_iter, False


def steady_metric_gradient(
    params: Parameters,
    names,
    y_star,
    *,
    metric: str,
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
):
    """d metric / d parameter at the periodic steady state `y_star`, by the implicit
    function theorem: dz*/dtheta = -(dF/dz)^-1 dF/dtheta with F(z) = Phi(z) - z.

    **Arguments:** `names`: flat parameter names; `metric`: a name of
    `cvsjax.model.metrics.waveform_metrics`. **Returns:** `(value, {name: derivative})`.
    """
    smoothing = Smoothing.or_default(smoothing)
    solver = resolve(solver, "smooth")
    names = tuple(names)
    theta = jnp.stack([jnp.asarray(getattr(params, n), dtype=jnp.float64) for n in names])
    z_star = layout_of(params).reduce(jnp.asarray(y_star))
    value, ((f_z, f_theta), (m_z, m_theta)) = _metric_jacobians(
        params, smoothing, z_star, theta, solver, names, metric
    )
    dz_dtheta = -jnp.linalg.solve(f_z, f_theta)
    grad = m_theta + m_z @ dz_dtheta
    return float(value), {n: float(g) for n, g in zip(names, grad)}


def _residual_and_metrics(z, params, smoothing, solver):
    res, out = _beat_residual_and_trace(z, params, smoothing, solver)
    return res, beat_metrics(params, out.ts, out.trace)


@jax.jit
def _steady_metrics(params, smoothing, z, solver):
    return _residual_and_metrics(z, params, smoothing, solver)[1]


def steady_metrics(params, y_star, *, smoothing=None, solver: Solver | None = None):
    """`waveform_metrics` (name -> float) of the smooth-law beat from `y_star`."""
    smoothing = Smoothing.or_default(smoothing)
    solver = resolve(solver, "smooth")
    out = _steady_metrics(params, smoothing, layout_of(params).reduce(jnp.asarray(y_star)), solver)
    return {k: float(v) for k, v in out.items()}


@functools.partial(jax.jit, static_argnames=("names", "metric"))
def _metric_jacobians(params, smoothing, z, theta, solver, names, metric):
    def fn(z, theta):
        p = with_values(params, **dict(zip(names, theta)))
        res, metrics = _residual_and_metrics(z, p, smoothing, solver)
        return (res, metrics[metric]), metrics[metric]

    jacobians, value = jax.jacfwd(fn, argnums=(0, 1), has_aux=True)(z, theta)
    return value, jacobians


def _steady_inputs(params, y0, valve_law, smoothing, solver, tol):
    """The arguments of `steady_state` and `steady_beat` made concrete: the start state
    (default `initial_state`), the smoothing widths, the law's integrator and `tol` as a
    float64 array."""
    y0 = initial_state(params) if y0 is None else jnp.asarray(y0)
    smoothing = Smoothing.or_default(smoothing)
    return y0, smoothing, resolve(solver, valve_law), jnp.asarray(tol, dtype=jnp.float64)


def steady_state(
    params: Parameters,
    y0: Float[Array, " n"] | None = None,
    *,
    valve_law: str = "smooth",
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    tol: float = 1e-6,
    max_beats: int = 60,
    throw: bool = False,
) -> SteadyState:
    """Periodic steady state by Anderson acceleration, traceable: jit it, vmap it, and
    (smooth law) differentiate it in forward or reverse mode (`jax.jacfwd`, `jax.grad`).

    4 plain beats, then type-II Anderson (memory 5) on the volume-constrained beat map;
    after a failed beat it restarts from the best state seen. One `lax.while_loop` with
    fixed shapes and no host round trip (`cvsjax.simulate` runs the same loop). Its
    derivative with respect to `params` is the implicit-function-theorem one at the fixed
    point, dz*/dtheta = (I - dPhi/dz)^-1 dPhi/dtheta, never a derivative of the
    iterations; `y_start` is the only output with a derivative (the smoothing widths,
    `solver`, `tol` and `y0` get none).

    **Arguments:** `y0`: start state (default `cvsjax.initial_state`); `solver`: an integrator
    (default `Rodas4`); `tol`: steady-state tolerance (a traced value: a new
    one reuses the compilation); `max_beats`: beat limit (static); `throw`: raise (an
    `equinox.error_if` runtime error naming the result, as diffrax's `throw=True`) unless
    converged.

    **Returns:** a `SteadyState` (`last` None).
    """
    y0, smoothing, solver, tol = _steady_inputs(params, y0, valve_law, smoothing, solver, tol)
    out = SteadyState(*_steady_state(params, y0, smoothing, solver, tol, valve_law, max_beats))
    if throw:
        out = eqx.tree_at(lambda s: s.y_start, out,
                          out.result.error_if(out.y_start, ~out.converged))  # fmt: skip
    return out


class _Iterate(NamedTuple):
    """The Anderson iteration's carry for one start: `k` beats so far, the next start `y`,
    the scaled iterates `xs` and their images `gs` (`count` of them), the last `change`,
    `stop`, the best start so far `best_y` (its change `best_c`), the `history` of changes,
    the `last` beat integrated, and the `scale` of the reduced coordinates."""

    k: Array
    y: Array
    xs: Array
    gs: Array
    count: Array
    change: Array
    stop: Array
    best_y: Array
    best_c: Array
    history: Array
    last: Beat
    scale: Array


def _first_iterate(run, params, y0, max_beats) -> _Iterate:
    """The carry before the first beat from `y0` (`run(y)`: one beat of `params`)."""
    scale = state_scale(y0, layout_of(params))
    hist = jnp.zeros((ANDERSON_MEMORY + 1, scale.shape[-1]))
    inf = jnp.asarray(jnp.inf)
    last0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(run, y0))
    return _Iterate(jnp.asarray(0), y0, hist, hist, jnp.asarray(0), inf, jnp.asarray(False), y0,
                    inf, jnp.full((max_beats,), jnp.inf), last0, scale)  # fmt: skip


def _next_iterate(run, params, it: _Iterate, tol) -> _Iterate:
    """One beat from `it.y` and the Anderson update (plain beats for the first
    `ANDERSON_WARMUP`): the next start, or the same start once its change is below `tol`."""
    lay = layout_of(params)
    scaled = lambda y: lay.reduce(y) / it.scale  # noqa: E731
    out = run(it.y)
    change = out.change
    ok = out.ok & jnp.isfinite(change) & jnp.all(jnp.isfinite(out.y_end))
    done = ok & (change < tol)
    better = ok & (change < it.best_c)
    best_y = jnp.where(better, it.y, it.best_y)
    best_c = jnp.where(better, change, it.best_c)
    xs, gs = _push(it.xs, scaled(it.y)), _push(it.gs, scaled(out.y_end))
    count = jnp.minimum(it.count + 1, ANDERSON_MEMORY + 1)
    g_next = jnp.where(it.k + 1 > ANDERSON_WARMUP, anderson_step(xs, gs, count), gs[-1])
    y_next = lay.full(g_next * it.scale, params.V_total)
    y_next = jnp.where(ok, y_next, best_y)
    count = jnp.where(ok, count, 0)
    y_next = jnp.where(done, it.y, y_next)
    history = it.history.at[it.k].set(jnp.where(ok, change, jnp.nan))
    stop = done | (~ok & jnp.isinf(best_c))  # the start state itself fails
    return _Iterate(it.k + 1, y_next, xs, gs, count, change, stop, best_y, best_c, history, out,
                    it.scale)  # fmt: skip


def _found(it: _Iterate, tol) -> SteadyState:
    result = classify(it.change < tol, jnp.any(jnp.isfinite(it.history)))
    return SteadyState(it.y, it.change, it.k, result, it.history, it.best_y, it.last)


def _beat_of(params, valve_law, smoothing, solver, n_points):
    """(`run(y)`: one beat of `params` from `y`, the law's smoothing and integrator)."""
    smoothing = Smoothing.or_default(smoothing) if valve_law == "smooth" else smoothing
    solver = resolve(solver, valve_law)
    return functools.partial(beat, params, valve_law=valve_law, smoothing=smoothing,
                             solver=solver, n_points=n_points)  # fmt: skip


def anderson_loop(
    params, y0, *, valve_law="smooth", smoothing=None, solver=None, tol=1e-6, max_beats=60,
    n_points=STEADY_N_POINTS, beat_limit=None,
) -> SteadyState:  # fmt: skip
    """The Anderson iteration of `steady_state`, with the last beat integrated (`last`,
    sampled at `n_points`; its start is `y_start` when converged), not differentiable.

    `beat_limit` (traceable, <= `max_beats`) stops earlier without a new compilation.
    """
    run = _beat_of(params, valve_law, smoothing, solver, n_points)
    limit = max_beats if beat_limit is None else jnp.minimum(beat_limit, max_beats)
    it = jax.lax.while_loop(lambda it: (~it.stop) & (it.k < limit),
                            lambda it: _next_iterate(run, params, it, tol),
                            _first_iterate(run, params, y0, max_beats))  # fmt: skip
    return _found(it, tol)


def _lanes_where(mask, a, b):
    """Per lane (leading axis of every leaf), `a` where `mask` (lanes,), else `b`."""
    return jax.tree.map(
        lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b
    )


def anderson_lanes(
    params_of, start_of, order, count, lanes, *, valve_law="smooth", smoothing=None,
    solver=None, tol=1e-6, max_beats=60, n_points=STEADY_N_POINTS, beat_limit=None,
):  # fmt: skip
    """`anderson_loop` for the members `order[:count]` of a batch, `lanes` at a time in one
    loop with lane refill: each iteration integrates one beat on every lane (vmapped), and
    a lane whose member stops (steady, failed, or at `beat_limit`) takes the next waiting
    member at once, so no lane waits for the slowest of a fixed batch.

    **Arguments:**
    - `params_of(i)`, `start_of(i)`: member i's `Parameters` and start state (traceable i).
    - `order`: (N,) member indices (int), of which the first `count` (traceable) are run;
      `lanes` (static): members in flight, at most N.

    **Returns:** `(found, lane_beats)`: each member's `SteadyState` (with `last`), stacked
    (N, ...) by member index (zeros for members not run), and the lane-beats the loop ran
    (lanes x iterations: the lanes' utilisation is the members' beats over it). A lane left
    without a member keeps its inputs, which the native integrator answers from memory.
    """
    n = order.shape[0]
    lanes = min(lanes, n)
    limit = max_beats if beat_limit is None else jnp.minimum(beat_limit, max_beats)

    def start(i):
        p = params_of(i)
        return _first_iterate(_beat_of(p, valve_law, smoothing, solver, n_points), p,
                              start_of(i), max_beats)  # fmt: skip

    def advance(i, it):
        p = params_of(i)
        return _next_iterate(_beat_of(p, valve_law, smoothing, solver, n_points), p, it, tol)

    slot = jnp.arange(lanes)
    live = slot < count
    member = jnp.where(live, order[slot], order[0])  # idle lanes repeat lane 0's inputs
    state = jax.vmap(start)(member)
    found = jax.tree.map(lambda x: jnp.zeros((n, *x.shape[1:]), x.dtype),
                         jax.vmap(lambda it: _found(it, tol))(state))  # fmt: skip

    def body(carry):
        k, member, live, state, taken, found = carry
        stepped = _lanes_where(live, jax.vmap(advance)(member, state), state)
        ends = live & (stepped.stop | (stepped.k >= limit))
        at = jnp.where(ends, member, n)  # n: dropped
        found = jax.tree.map(lambda o, v: o.at[at].set(v, mode="drop"), found,
                             jax.vmap(lambda it: _found(it, tol))(stepped))  # fmt: skip
        position = taken + jnp.cumsum(ends) - 1
        refill = ends & (position < count)
        member = jnp.where(refill, order[jnp.minimum(position, n - 1)], member)
        fresh = jax.lax.cond(jnp.any(refill), jax.vmap(start), lambda m: state, member)
        # a stopped lane without a new member keeps the inputs of the beat it just ran
        state = _lanes_where(refill, fresh, _lanes_where(ends, state, stepped))
        return k + 1, member, live & (~ends | refill), state, taken + jnp.sum(refill), found

    carry = (jnp.asarray(0), member, live, state, jnp.minimum(lanes, count), found)
    k, *_, found = jax.lax.while_loop(lambda c: jnp.any(c[2]), body, carry)
    return found, lanes * k


@functools.partial(jax.custom_jvp, nondiff_argnums=(5, 6))
def _steady_state(params, y0, smoothing, solver, tol, valve_law, max_beats):
    out = anderson_loop(params, y0, valve_law=valve_law, smoothing=smoothing, solver=solver,
                        tol=tol, max_beats=max_beats)  # fmt: skip
    return out.y_start, out.change, out.beats, out.result, out.history, out.best_y


def _float0_zeros(x):
    return np.zeros(jnp.shape(x), jax.dtypes.float0)


def _per_leaf(jacobian, unravel, k):
    """A Jacobian (*out, k) over the raveled live leaves as a tuple, per leaf, of shape
    (*out, *leaf shape)."""
    out = jacobian.shape[:-1]
    leaves = jax.vmap(unravel)(jacobian.reshape(-1, k))
    return tuple(x.reshape(out + x.shape[1:]) for x in leaves)


def _fixed_point_pass(params, y_star, smoothing, solver, live, valve_law, n_points, ts=None):
    """The derivatives with respect to the parameter leaves numbered `live` of the fixed
    point `y_star` and of its beat sampled at `n_points` (or at the fixed times `ts`), from
    one beat carrying all the tangents (the n - 1 of z and one per element of a live leaf):
    the implicit function theorem in the reduced coordinates,
    dz* = (I - dPhi/dz)^-1 dPhi/dv, then the beat's outputs moved along it,
    d out = d out/dz dz* + d out/dv.

    **Returns:** `(dy*, (d y_end, d ts, d trace))`, each a tuple per live leaf of shape
    (*output shape, *leaf shape)."""
    if valve_law != "smooth":
        raise NotImplementedError(
            "steady_state is differentiable with the smooth law only (the exact law's "
            "event times carry no sensitivities)"
        )
    leaves = jax.tree.leaves(params)
    v_star, unravel = ravel_pytree(tuple(leaves[i] for i in live))
    k, lay = v_star.shape[0], layout_of(params)

    def full(z, v):
        return lay.full(z, with_leaves(params, live, unravel(v)).V_total)

    def sampled(z, v):
        p = with_leaves(params, live, unravel(v))
        b = _sampled_beat(p, full(z, v), smoothing, solver, valve_law, n_points, ts)
        return lay.reduce(b.y_end), (b.y_end, b.ts, b.trace)

    z_star = lay.reduce(y_star)
    (phi_z, phi_v), outputs = jax.jacfwd(sampled, argnums=(0, 1))(z_star, v_star)
    dz = jnp.linalg.solve(jnp.eye(phi_z.shape[0]) - phi_z, phi_v)
    full_z, full_v = jax.jacfwd(full, argnums=(0, 1))(z_star, v_star)
    moved = [jnp.tensordot(out_z, dz, axes=1) + out_v for out_z, out_v in outputs]
    return _per_leaf(full_z @ dz + full_v, unravel, k), tuple(
        _per_leaf(m, unravel, k) for m in moved
    )


@functools.partial(jax.jit, static_argnames=("live", "valve_law"))
def _fixed_point_jacobian(params, y_star, smoothing, solver, live, valve_law):
    """dy*/d(the parameter leaves numbered `live`) at the fixed point `y_star`: a tuple,
    per live leaf, of shape (n, *leaf shape)."""
    return _fixed_point_pass(params, y_star, smoothing, solver, live, valve_law,
                             STEADY_N_POINTS)[0]  # fmt: skip


def _steady_state_jvp(valve_law, max_beats, primals, tangents):
    params, y0, smoothing, solver, tol = primals
    out = _steady_state(params, y0, smoothing, solver, tol, valve_law, max_beats)
    leaves, t_leaves, live = live_leaves(params, tangents[0])
    jac = _fixed_point_jacobian(params, out[0], smoothing, solver, live, valve_law) if live else ()
    (dy,) = contract([jac], leaves, t_leaves, live, [out[0]])
    t_result = jax.tree.map(_float0_zeros, out[3])
    return out, (dy, jnp.zeros_like(out[1]), _float0_zeros(out[2]), t_result,
                 jnp.zeros_like(out[4]), jnp.zeros_like(out[5]))  # fmt: skip


_steady_state.defjvp(_steady_state_jvp, symbolic_zeros=True)


def steady_beat(
    params: Parameters,
    y0: Float[Array, " n"] | None = None,
    *,
    valve_law: str = "smooth",
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    tol: float = 1e-6,
    max_beats: int = 60,
    n_points: int = 1001,
    ts: Float[Array, " m"] | None = None,
) -> tuple[SteadyState, Beat]:
    """The steady state and its beat sampled at `n_points` over [0, T], or at the save times
    `ts` in [0, T] [s] (any order): the traceable path from parameters to signals that
    `cvsjax.simulate` takes under a trace, and a fit's residuals.

    Differentiable (smooth law) in forward and reverse mode (`jax.jacfwd`, `jax.grad`):
    its derivative rule is linear in the tangents, with the Jacobian of the steady state
    (implicit function theorem) and of the sampled beat taken in forward mode with respect
    to the perturbed parameters only. Derivatives flow through `SteadyState.y_start` and
    the beat's `y_start`, `y_end`, `ts` and `trace`; `y0`, the smoothing, `solver` and
    `tol` get none. Given `ts`, a derivative of `ts` (a fitted time shift, a fitted heart
    rate's period) moves each sample along the vector field, d trace = f(ts, trace) dts,
    in the same pass as the parameters' derivatives.
    """
    y0, smoothing, solver, tol = _steady_inputs(params, y0, valve_law, smoothing, solver, tol)
    ts = None if ts is None else jnp.asarray(ts, dtype=jnp.float64)
    steady, out = _steady_beat(params, y0, smoothing, solver, tol, ts, valve_law, max_beats,
                               n_points)  # fmt: skip
    return SteadyState(*steady), out


def _sampled_beat(params, y_star, smoothing, solver, valve_law, n_points, ts=None):
    return beat(params, y_star, valve_law=valve_law, smoothing=smoothing, solver=solver,
                ts=ts, n_points=n_points, adjoint=diffrax.ForwardMode())  # fmt: skip


@functools.partial(jax.jit, static_argnames=("valve_law", "max_beats", "n_points"))
def _steady_beat_value(params, y0, smoothing, solver, tol, ts, valve_law, max_beats, n_points):
    steady = _steady_state(params, y0, smoothing, solver, tol, valve_law, max_beats)
    return steady, _sampled_beat(params, steady[0], smoothing, solver, valve_law, n_points, ts)


@functools.partial(jax.custom_jvp, nondiff_argnums=(6, 7, 8))
def _steady_beat(params, y0, smoothing, solver, tol, ts, valve_law, max_beats, n_points):
    # compiled once per configuration, so that eager jax.grad does not compile it per call
    return _steady_beat_value(params, y0, smoothing, solver, tol, ts, valve_law, max_beats,
                              n_points)  # fmt: skip


@functools.partial(jax.jit, static_argnames=("live", "valve_law", "n_points"))
def _steady_beat_jacobian(params, y_star, smoothing, solver, ts, live, valve_law, n_points):
    """d(y*, y_end, ts, trace) / d(the parameter leaves numbered `live`) at the fixed point
    `y_star`, from the one pass of `_fixed_point_pass` (the sampled beat is the beat map's)."""
    dy_star, outputs = _fixed_point_pass(params, y_star, smoothing, solver, live, valve_law,
                                         n_points, ts)  # fmt: skip
    return (dy_star, *outputs)


def _along_the_flow(params, smoothing, valve_law, b, t_ts):
    """The samples' tangent from their times' tangent `t_ts`: f(ts, trace) dts."""
    field = jax.vmap(lambda t, y: vector_field(t, y, params, valve_law, smoothing))
    return field(b.ts, b.trace) * t_ts[:, None]


def _steady_beat_jvp(valve_law, max_beats, n_points, primals, tangents):
    from jax.custom_derivatives import SymbolicZero

    params, y0, smoothing, solver, tol, ts = primals
    # the primal is the plain one (not the derivative pass's own beat, which takes other
    # steps by round-off): residuals and their Jacobian's residuals agree bit for bit
    out = _steady_beat(params, y0, smoothing, solver, tol, ts, valve_law, max_beats, n_points)
    leaves, t_leaves, live = live_leaves(params, tangents[0])
    steady, b = out
    jac = (_steady_beat_jacobian(params, steady[0], smoothing, solver, ts, live, valve_law,
                                 n_points) if live else ())  # fmt: skip
    dy, dy_end, d_ts, d_trace = contract(jac, leaves, t_leaves, live,
                                          [steady[0], b.y_end, b.ts, b.trace])  # fmt: skip
    t_ts = tangents[5]
    if ts is not None and not isinstance(t_ts, SymbolicZero):
        d_ts = d_ts + t_ts
        d_trace = d_trace + _along_the_flow(params, smoothing, valve_law, b, t_ts)
    zero = _float0_zeros
    t_steady = (dy, jnp.zeros_like(steady[1]), zero(steady[2]), jax.tree.map(zero, steady[3]),
                jnp.zeros_like(steady[4]), jnp.zeros_like(steady[5]))  # fmt: skip
    t_beat = Beat(dy, dy_end, d_ts, d_trace, zero(b.steps), zero(b.ok), zero(b.segments), b.layout)
    return out, (t_steady, t_beat)


_steady_beat.defjvp(_steady_beat_jvp, symbolic_zeros=True)


__all__ = [
    "ANDERSON_MEMORY", "ANDERSON_WARMUP", "STEADY_N_POINTS", "SteadyState", "anderson_step",
    "periodic_state", "steady_metric_gradient", "steady_metrics", "steady_state",
    "anderson_loop", "anderson_lanes", "steady_beat",
]  # fmt: skip
