"""One beat of the closed loop: integrator settings, the beat map and its change.

One beat is one solve from tau = 0 to T (the driver restarts every beat):
- smooth law: a single stiff solve (the closed aperture has R/L ~ 2e6 /s): Rodas4
  (`cvsjax.solve.rosenbrock`, default) or diffrax's Kvaerno5 with a full Newton root finder;
- exact law: segment by segment between valve events, by Rodas4 (default; each event
  located by bisection on the event step's continuous extension) or Kvaerno5 (diffrax's
  events). One event condition, the minimum over the valves of a value that is > 0 while
  a valve keeps its mode, so the root finder always returns the *earliest* switch of any
  valve (diffrax reports the first condition in pytree order when several trigger in one
  step, and the earlier event would be lost). Modes switch, resets apply, and the next
  segment starts (from the last accepted step size), inside a `lax.while_loop`.

The integrator's own part (a smooth beat, an exact-law segment) is its `Integrator`
method (`cvsjax.solve.solver`); this module runs them.
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from ..model.equations import apply_switches, event_conditions, modes_from_state
from ..model.layout import Layout, layout_of
from ..model.smoothing import Smoothing
from .solver import SEGMENT_H0, VALVE_LAWS, Solver, resolve

MAX_SEGMENTS = 48
"""Most valve-event segments in one beat (a beat has about 8-12)."""
N_POINTS = 1001
"""Default samples of a saved beat, evenly spaced over [0, T] inclusive."""


def state_change(y_old, y_new, layout: Layout):
    """Largest relative change between two states: max |dy| / (|y_old| + scale), with
    scale 1 ml, 1 ml/s, 0.01 cm^2 and 0.01 cm^2/s by state (`Layout.scale`)."""
    return jnp.max(jnp.abs(y_new - y_old) / (jnp.abs(y_old) + layout.scale), axis=-1)


class Beat(eqx.Module):
    """One integrated beat (states in `layout.names` order).

    **Fields:** `y_start`, `y_end`: the states at t = 0 and t = T; `ts`: save times [s];
    `trace`: the states there; `steps`: solver steps (accepted and rejected); `ok`: the
    integrator reached T; `segments`: event segments (exact law; 1 for the smooth law);
    `layout`: the configuration's `cvsjax.model.layout.Layout`.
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


def _exact_beat(params, y0, ts, solver: Solver, adjoint):
    """The exact law: segments between valve events. At an event every valve whose
    condition is < 0, and the one whose condition is least, switches (modes flip, resets
    apply), and the next segment starts there."""
    period = params.period
    segment = solver.exact_segment(params, ts, adjoint)

    def body(carry):
        tau, y, modes, trace, steps, segments, ok, h = carry
        t_end, y_end, ys, n_steps, seg_ok, hit, h = segment(tau, y, modes, h)
        inside = (ts >= tau) & (ts <= t_end)
        trace = jnp.where(inside[:, None], ys, trace)
        c = event_conditions(t_end, y_end, params, modes)
        switch = hit & ((c < 0) | (jnp.arange(c.shape[0]) == jnp.argmin(c)))
        y_new, modes_new = apply_switches(y_end, modes, switch, params)
        tau_new = jnp.where(hit, t_end, period)
        return tau_new, y_new, modes_new, trace, steps + n_steps, segments + 1, ok & seg_ok, h

    def cond(carry):
        tau, *_, segments, ok, _ = carry
        return (tau < period) & (segments < MAX_SEGMENTS) & ok

    modes0 = modes_from_state(0.0, y0, params)
    trace0 = jnp.zeros((ts.shape[0], y0.shape[-1]), y0.dtype)
    zero = jnp.zeros_like(period)
    h0 = SEGMENT_H0 * period
    carry = (zero, y0, modes0, trace0, jnp.asarray(0), jnp.asarray(0), True, zero + h0)
    tau, y1, _, trace, steps, segments, ok, _ = lax.while_loop(cond, body, carry)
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
    `solver`: `Rodas4`, `Ros34PW2`, `NativeRodas4` (smooth law) or `Kvaerno5` (default:
    `cvsjax.solve.solver.default_solver`); `ts`: save times in [0, T] [s] (any order; not
    Kvaerno5), else `n_points`
    evenly spaced over [0, T] inclusive.

    **Returns:** a `Beat`. Traceable: use inside jit/vmap/jacfwd (forward mode; `adjoint`
    applies to the diffrax integrators only).
    """
    solver = resolve(solver, valve_law)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if ts is None:
        ts = jnp.linspace(0.0, params.period, n_points)
    elif not solver.any_save_times:
        raise ValueError(
            f"beat(ts=...) with solver = {type(solver).__name__}: it saves on its own grid "
            "only; use a Rosenbrock integrator: Rodas4, Ros34PW2 or NativeRodas4"
        )
    if valve_law == "smooth":
        smoothing = Smoothing.or_default(smoothing)
        y1, trace, steps, ok = solver.smooth_beat(params, smoothing, y0, ts, adjoint)
        seg = jnp.asarray(1)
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
