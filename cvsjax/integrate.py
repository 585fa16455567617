"""One beat of the closed loop: integrator settings, the beat map and its change.

One beat is one `diffrax.diffeqsolve` from tau = 0 to T (the driver restarts every beat):
- smooth law: a single stiff solve (the closed aperture has R/L ~ 2e6 /s): Rodas4
  (`cvsjax.rosenbrock`, default) or diffrax's Kvaerno5 with a full Newton root finder;
- exact law: Kvaerno5, segment by segment between valve events. One event
  condition, the minimum over the valves of a value that is > 0 while a valve keeps its
  mode, so the root finder always returns the *earliest* switch of any valve (diffrax
  reports the first condition in pytree order when several trigger in one step, and
  the earlier event would be lost). Modes switch, resets apply, and the next segment
  starts, inside a `lax.while_loop`.
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from . import rosenbrock
from .layout import Layout, layout_of
from .model import apply_switches, event_conditions, modes_from_state, vector_field
from .smoothing import Smoothing
from .solver import VALVE_LAWS, Kvaerno5, Rodas4, Solver, resolve

MAX_SEGMENTS = 48
"""Most valve-event segments in one beat (a beat has about 8-12)."""
N_POINTS = 1001
"""Default samples of a saved beat, evenly spaced over [0, T] inclusive."""


@functools.cache
def _sparsity(layout: Layout) -> rosenbrock.Sparsity:
    return rosenbrock.Sparsity(layout.jacobian_pattern)


def state_change(y_old, y_new, layout: Layout):
    """Largest relative change between two states: max |dy| / (|y_old| + scale), with
    scale 1 ml, 1 ml/s, 0.01 cm^2 and 0.01 cm^2/s by state (`Layout.scale`)."""
    return jnp.max(jnp.abs(y_new - y_old) / (jnp.abs(y_old) + layout.scale), axis=-1)


class Beat(eqx.Module):
    """One integrated beat (states in `layout.names` order).

    **Fields:** `y_start`, `y_end`: the states at t = 0 and t = T; `ts`: save times [s];
    `trace`: the states there; `steps`: solver steps (accepted and rejected); `ok`: the
    integrator reached T; `segments`: event segments (exact law; 1 for the smooth law);
    `layout`: the configuration's `cvsjax.layout.Layout`.
    """

    y_start: Float[Array, "... n"]
    y_end: Float[Array, "... n"]
    ts: Float[Array, "... k"]
    trace: Float[Array, "... k n"]
    steps: Int[Array, "..."]
    ok: Bool[Array, "..."]
    segments: Int[Array, "..."]
    layout: Layout = eqx.field(static=True)

    @property
    def change(self):
        """`state_change` over the beat."""
        return state_change(self.y_start, self.y_end, self.layout)


def _smooth_beat(params, smoothing, y0, ts, solver: Solver, adjoint):
    period = params.period
    if isinstance(solver, Rodas4):
        y1, ys, steps, ok = rosenbrock.solve(
            lambda t, y: vector_field(t, y, params, "smooth", smoothing), 0.0, period, y0, ts,
            rtol=solver.rtol, atol=solver.atol, max_steps=solver.max_steps, 
            sparsity=_sparsity(layout_of(params)),
        )  # fmt: skip
        return y1, ys, steps, ok, jnp.asarray(1)
    term = diffrax.ODETerm(lambda t, y, _: vector_field(t, y, params, "smooth", smoothing))
    sol = diffrax.diffeqsolve(
        term, solver.diffrax_solver(), 0.0, period, 1e-4 * period, y0,
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=solver.controller(),
        max_steps=solver.max_steps, throw=False, adjoint=adjoint,
    )  # fmt: skip
    ok = sol.result == diffrax.RESULTS.successful
    return sol.ys[-1], sol.ys, sol.stats["num_steps"], ok, jnp.asarray(1)


def _exact_beat(params, y0, ts, solver: Kvaerno5, adjoint):
    period = params.period
    term = diffrax.ODETerm(lambda t, y, modes: vector_field(t, y, params, "exact", None, modes))
    event = diffrax.Event(
        lambda t, y, args, **_: jnp.min(event_conditions(t, y, params, args)),
        root_finder=optx.Bisection(rtol=1e-12, atol=1e-9, flip=True),  # decreasing;
        # an explicit flip skips the bracket check that batched dead lanes (vmap) would fail
        direction=False,
    )
    integrator, controller = solver.diffrax_solver(), solver.controller()

    def body(carry):
        tau, y, modes, trace, steps, segments, ok = carry
        sol = diffrax.diffeqsolve(
            term, integrator, tau, period, 1e-6 * period, y, args=modes,
            saveat=diffrax.SaveAt(
                subs=[diffrax.SubSaveAt(ts=jnp.clip(ts, tau, period)), diffrax.SubSaveAt(t1=True)]
            ),
            stepsize_controller=controller, event=event, max_steps=solver.max_steps,
            throw=False, adjoint=adjoint,
        )  # fmt: skip
        t_end, y_end = sol.ts[1][0], sol.ys[1][0]
        inside = (ts >= tau) & (ts <= t_end)
        trace = jnp.where(inside[:, None], sol.ys[0], trace)
        hit = sol.result == diffrax.RESULTS.event_occurred
        ok = ok & (hit | (sol.result == diffrax.RESULTS.successful))
        c = event_conditions(t_end, y_end, params, modes)
        switch = hit & ((c < 0) | (jnp.arange(c.shape[0]) == jnp.argmin(c)))
        y_new, modes_new = apply_switches(y_end, modes, switch, params)
        tau_new = jnp.where(hit, t_end, period)
        return tau_new, y_new, modes_new, trace, steps + sol.stats["num_steps"], segments + 1, ok

    def cond(carry):
        tau, *_, segments, ok = carry
        return (tau < period) & (segments < MAX_SEGMENTS) & ok

    modes0 = modes_from_state(0.0, y0, params)
    trace0 = jnp.zeros((ts.shape[0], y0.shape[-1]), y0.dtype)
    carry = (jnp.zeros_like(period), y0, modes0, trace0, jnp.asarray(0), jnp.asarray(0), True)
    tau, y1, _, trace, steps, segments, ok = lax.while_loop(cond, body, carry)
    ok = ok & (tau >= period)
    return y1, trace, steps, ok, segments


def beat(
    params,
    y0: Float[Array, " n"],
    *,
    valve_law: str = "smooth",
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    adjoint=None,
    ts: Float[Array, " n"] | None = None,
    n_points: int = N_POINTS,
) -> Beat:
    """Integrate one beat from the start-of-beat state `y0`.

    **Arguments:** `valve_law`: "smooth" or "exact"; `smoothing`: the smooth law's widths;
    `solver`: `Rodas4` or `Kvaerno5` (default: the law's, `cvsjax.solver.default_solver`);
    `ts`: save times in [0, T] [s] (any order; smooth law with Rodas4), else `n_points`
    evenly spaced over [0, T] inclusive.

    **Returns:** a `Beat`. Traceable: use inside jit/vmap/jacfwd (forward mode; `adjoint`
    applies to the diffrax integrators only).
    """
    solver = resolve(solver, valve_law)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if ts is None:
        ts = jnp.linspace(0.0, params.period, n_points)
    elif valve_law != "smooth" or not isinstance(solver, Rodas4):
        raise ValueError("beat(ts=...) needs the smooth law with the Rodas4 integrator")
    if valve_law == "smooth":
        smoothing = Smoothing() if smoothing is None else smoothing
        y1, trace, steps, ok, seg = _smooth_beat(params, smoothing, y0, ts, solver, adjoint)
    else:
        y1, trace, steps, ok, seg = _exact_beat(params, y0, ts, solver, adjoint)
    return Beat(y0, y1, ts, trace, steps, ok, seg, layout_of(params))


@functools.partial(jax.jit, static_argnames=("valve_law", "n_points"))
def compiled_beat(params, smoothing, y0, solver, valve_law, n_points):
    """`beat`, jitted: one compilation per (model configuration, solver type, valve law,
    n_points); new parameter values and tolerances reuse it."""
    return beat(params, y0, valve_law=valve_law, smoothing=smoothing, solver=solver,
                n_points=n_points)  # fmt: skip


def state_scale(y0, layout: Layout):
    """Scale of the reduced coordinates for acceleration: |z0| + 1 ml, ml/s, 0.01 cm^2(/s)."""
    return jnp.abs(layout.reduce(y0)) + layout.reduce(jnp.asarray(layout.scale))


__all__ = ["Beat", "beat", "compiled_beat", "state_change", "state_scale", "VALVE_LAWS", "N_POINTS"]
