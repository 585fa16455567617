"""One beat of the closed loop: integrator settings, the beat map and its change.

One beat is one solve from tau = 0 to T (the driver restarts every beat):
- smooth law: a single stiff solve (the closed aperture has R/L ~ 2e6 /s): Rodas4
  (`cvsjax.rosenbrock`, default) or diffrax's Kvaerno5 with a full Newton root finder;
- exact law: segment by segment between valve events, by Rodas4 (default; each event
  located by bisection on the event step's continuous extension) or Kvaerno5 (diffrax's
  events). One event condition, the minimum over the valves of a value that is > 0 while
  a valve keeps its mode, so the root finder always returns the *earliest* switch of any
  valve (diffrax reports the first condition in pytree order when several trigger in one
  step, and the earlier event would be lost). Modes switch, resets apply, and the next
  segment starts (from the last accepted step size), inside a `lax.while_loop`.
"""

from __future__ import annotations

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from . import rosenbrock
from .layout import Layout, layout_of
from .model import apply_switches, event_conditions, modes_from_state, vector_field
from .smoothing import Smoothing
from .solver import VALVE_LAWS, Kvaerno5, NativeRodas4, Rodas4, Ros34PW2, Solver, resolve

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


@jax.custom_jvp
def _native_beat(params, smoothing, y0, ts, solver: NativeRodas4):
    """`NativeRodas4`'s beat (`cvsjax.native`, imported here: numba only when asked for)."""
    try:
        from . import native
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            f"solver = NativeRodas4 needs numba ({err}): pip install -c constraints.txt -e "
            "'.[native]'"
        ) from None

    return native.solve_beat(params, smoothing, y0, ts, solver.rtol, solver.atol,
                             solver.max_steps)  # fmt: skip


@_native_beat.defjvp
def _native_beat_jvp(primals, tangents):
    """The native primal; tangents of the XLA Rodas4 at the same tolerances (the JAX model
    is the one differentiated: the two beats agree to the integrator's tolerance)."""
    params, smoothing, y0, ts, solver = primals
    out = _native_beat(*primals)

    def jax_beat(params, smoothing, y0, ts, solver):
        return _smooth_beat(params, smoothing, y0, ts, solver.jax_solver(), None)[:2]

    _, (dy1, dys) = jax.jvp(jax_beat, primals, tangents)
    no_tangent = [np.zeros(jnp.shape(x), jax.dtypes.float0) for x in out[2:]]
    return out, (dy1, dys, *no_tangent)


def _method(solver: Rodas4 | Ros34PW2) -> rosenbrock.Tableau:
    return rosenbrock.ROS34PW2 if isinstance(solver, Ros34PW2) else rosenbrock.RODAS4


def _smooth_beat(params, smoothing, y0, ts, solver: Solver, adjoint):
    period = params.period
    if isinstance(solver, NativeRodas4):
        y1, ys, steps, ok = _native_beat(params, smoothing, y0, ts, solver)
        return y1, ys, steps, ok, jnp.asarray(1)
    if isinstance(solver, Rodas4 | Ros34PW2):
        sol = rosenbrock.solve(
            lambda t, y: vector_field(t, y, params, "smooth", smoothing), 0.0, period, y0, ts,
            rtol=solver.rtol, atol=solver.atol, max_steps=solver.max_steps,
            sparsity=_sparsity(layout_of(params)), method=_method(solver),
        )  # fmt: skip
        return sol.y, sol.ys, sol.steps, sol.ok, jnp.asarray(1)
    term = diffrax.ODETerm(lambda t, y, _: vector_field(t, y, params, "smooth", smoothing))
    sol = diffrax.diffeqsolve(
        term, solver.diffrax_solver(), 0.0, period, 1e-4 * period, y0,
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=solver.controller(),
        max_steps=solver.max_steps, throw=False, adjoint=adjoint,
    )  # fmt: skip
    ok = sol.result == diffrax.RESULTS.successful
    return sol.ys[-1], sol.ys, sol.stats["num_steps"], ok, jnp.asarray(1)


SEGMENT_H0 = 1e-6
"""First step of a beat's first exact-law segment, as a fraction of T (Kvaerno5: of every
segment; Rodas4 goes on from the last accepted step)."""


def _kvaerno5_segment(params, ts, solver: Kvaerno5, adjoint):
    """One exact-law segment by diffrax: Kvaerno5 from tau to the first valve event or T."""
    period = params.period
    term = diffrax.ODETerm(lambda t, y, modes: vector_field(t, y, params, "exact", None, modes))
    event = diffrax.Event(
        lambda t, y, args, **_: jnp.min(event_conditions(t, y, params, args)),
        root_finder=optx.Bisection(rtol=1e-12, atol=1e-9, flip=True),  # decreasing;
        # an explicit flip skips the bracket check that batched dead lanes (vmap) would fail
        direction=False,
    )
    integrator, controller = solver.diffrax_solver(), solver.controller()

    def segment(tau, y, modes, h):
        sol = diffrax.diffeqsolve(
            term, integrator, tau, period, SEGMENT_H0 * period, y, args=modes,
            saveat=diffrax.SaveAt(
                subs=[diffrax.SubSaveAt(ts=jnp.clip(ts, tau, period)), diffrax.SubSaveAt(t1=True)]
            ),
            stepsize_controller=controller, event=event, max_steps=solver.max_steps,
            throw=False, adjoint=adjoint,
        )  # fmt: skip
        hit = sol.result == diffrax.RESULTS.event_occurred
        ok = hit | (sol.result == diffrax.RESULTS.successful)
        return sol.ts[1][0], sol.ys[1][0], sol.ys[0], sol.stats["num_steps"], ok, hit, h

    return segment


def _rosenbrock_segment(params, ts, solver: Rodas4 | Ros34PW2):
    """One exact-law segment by `cvsjax.rosenbrock` (Rodas4 or ROS34PW2): from tau to the
    first valve event (located on the event step's continuous extension) or T."""
    period = params.period
    sparsity = _sparsity(layout_of(params))

    def segment(tau, y, modes, h):
        sol = rosenbrock.solve(
            lambda t, y: vector_field(t, y, params, "exact", None, modes), tau, period, y, ts,
            rtol=solver.rtol, atol=solver.atol, max_steps=solver.max_steps, h0=h,
            sparsity=sparsity, event=lambda t, y: jnp.min(event_conditions(t, y, params, modes)),
            method=_method(solver),
        )  # fmt: skip
        h_next = jnp.where(sol.h > 0, sol.h, h)
        return sol.t, sol.y, sol.ys, sol.steps, sol.ok, sol.event, h_next

    return segment


def _exact_beat(params, y0, ts, solver: Solver, adjoint):
    """The exact law: segments between valve events. At an event every valve whose
    condition is < 0, and the one whose condition is least, switches (modes flip, resets
    apply), and the next segment starts there."""
    period = params.period
    if isinstance(solver, Rodas4 | Ros34PW2):
        segment = _rosenbrock_segment(params, ts, solver)
    else:
        segment = _kvaerno5_segment(params, ts, solver, adjoint)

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
    `cvsjax.solver.default_solver`); `ts`: save times in [0, T] [s] (any order; not
    Kvaerno5), else `n_points`
    evenly spaced over [0, T] inclusive.

    **Returns:** a `Beat`. Traceable: use inside jit/vmap/jacfwd (forward mode; `adjoint`
    applies to the diffrax integrators only).
    """
    solver = resolve(solver, valve_law)
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if ts is None:
        ts = jnp.linspace(0.0, params.period, n_points)
    elif isinstance(solver, Kvaerno5):
        raise ValueError(
            "beat(ts=...) needs a Rosenbrock integrator: Rodas4, Ros34PW2 or NativeRodas4"
        )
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
