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

import dataclasses
import functools

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax import lax

from . import rosenbrock
from .model import (
    JACOBIAN_PATTERN,
    STATE_NAMES,
    apply_switches,
    event_conditions,
    modes_from_state,
    reduce_state,
    vector_field,
)
from .smoothing import Smoothing

VALVE_LAWS = ("smooth", "exact")
INTEGRATORS = ("rodas4", "kvaerno5")
MAX_SEGMENTS = 48
"""Most valve-event segments in one beat (a beat has about 8-12)."""

_SPARSITY = rosenbrock.Sparsity(JACOBIAN_PATTERN)
_STATE_SCALE = np.array(
    [1.0 if n[0] in "VQ" else 0.01 for n in STATE_NAMES]
)  # ml, ml/s; cm^2, cm^2/s


def state_change(y_old, y_new):
    """Largest relative change between two states: max |dy| / (|y_old| + scale), with
    scale 1 ml, 1 ml/s, 0.01 cm^2 and 0.01 cm^2/s by state."""
    return jnp.max(jnp.abs(y_new - y_old) / (jnp.abs(y_old) + _STATE_SCALE), axis=-1)


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Integrator settings (static: a change compiles a new beat function).

    **Arguments:**
    - `rtol`, `atol`: step-size controller tolerances.
    - `max_steps`: steps allowed per solve (per segment for the exact law).
    - `n_points`: samples of the saved beat, evenly spaced over [0, T] inclusive.
    - `integrator`: of the smooth law, "rodas4" (`cvsjax.rosenbrock`, default: 2-3x
      faster per beat and ~8x in vmapped batches) or "kvaerno5" (diffrax). The exact law
      always uses diffrax's Kvaerno5 with its event handling.
    """

    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = 20_000
    n_points: int = 1001
    integrator: str = "rodas4"

    def __post_init__(self):
        if self.integrator not in INTEGRATORS:
            raise ValueError(
                f"SolverConfig.integrator = {self.integrator!r}: expected one of {INTEGRATORS}"
            )

    def solver(self):
        newton = optx.Newton(rtol=self.rtol, atol=self.atol)  # tighter never converges at 1e-9
        return diffrax.Kvaerno5(root_finder=newton)

    def controller(self):
        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)


def _smooth_beat(params, smoothing, y0, ts, cfg: SolverConfig, adjoint):
    period = params.period
    if cfg.integrator == "rodas4":
        y1, ys, steps, ok = rosenbrock.solve(
            lambda t, y: vector_field(t, y, params, "smooth", smoothing), 0.0, period, y0, ts,
            rtol=cfg.rtol, atol=cfg.atol, max_steps=cfg.max_steps, sparsity=_SPARSITY,
        )  # fmt: skip
        return y1, ys, steps, ok, jnp.asarray(1)
    term = diffrax.ODETerm(lambda t, y, _: vector_field(t, y, params, "smooth", smoothing))
    sol = diffrax.diffeqsolve(
        term, cfg.solver(), 0.0, period, 1e-4 * period, y0,
        saveat=diffrax.SaveAt(ts=ts), stepsize_controller=cfg.controller(),
        max_steps=cfg.max_steps, throw=False, adjoint=adjoint,
    )  # fmt: skip
    ok = sol.result == diffrax.RESULTS.successful
    return sol.ys[-1], sol.ys, sol.stats["num_steps"], ok, jnp.asarray(1)


def _exact_beat(params, y0, ts, cfg: SolverConfig, adjoint):
    period = params.period
    term = diffrax.ODETerm(lambda t, y, modes: vector_field(t, y, params, "exact", None, modes))
    event = diffrax.Event(
        lambda t, y, args, **_: jnp.min(event_conditions(t, y, params, args)),
        root_finder=optx.Bisection(rtol=1e-12, atol=1e-9, flip=True),  # decreasing;
        # an explicit flip skips the bracket check that batched dead lanes (vmap) would fail
        direction=False,
    )
    solver, controller = cfg.solver(), cfg.controller()

    def body(carry):
        tau, y, modes, trace, steps, segments, ok = carry
        sol = diffrax.diffeqsolve(
            term, solver, tau, period, 1e-6 * period, y, args=modes,
            saveat=diffrax.SaveAt(
                subs=[diffrax.SubSaveAt(ts=jnp.clip(ts, tau, period)), diffrax.SubSaveAt(t1=True)]
            ),
            stepsize_controller=controller, event=event, max_steps=cfg.max_steps,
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


def beat(params, y0, *, law="smooth", smoothing=None, config=SolverConfig(), adjoint=None, ts=None):
    """Integrate one beat from the start-of-beat state `y0` (12,).

    Returns `(y_end, ts, trace, steps, ok, segments)`: the state at t = T, the save times
    [s], the states there (n_points, 12), the solver steps, a success flag and the number
    of event segments (1 for the smooth law). Traceable: use inside jit/vmap/jacfwd
    (forward mode; `adjoint` applies to the diffrax integrators only). `ts`: save times
    in [0, T] [s] instead of the `config.n_points` grid (any order; smooth law, Rodas4).
    """
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    if ts is None:
        ts = jnp.linspace(0.0, params.period, config.n_points)
    elif law != "smooth" or config.integrator != "rodas4":
        raise ValueError("beat(ts=...) needs the smooth law with the rodas4 integrator")
    if law == "smooth":
        smoothing = Smoothing() if smoothing is None else smoothing
        y1, trace, steps, ok, seg = _smooth_beat(params, smoothing, y0, ts, config, adjoint)
    elif law == "exact":
        y1, trace, steps, ok, seg = _exact_beat(params, y0, ts, config, adjoint)
    else:
        raise ValueError(f"valve_law = {law!r}: expected one of {VALVE_LAWS}")
    return y1, ts, trace, steps, ok, seg


@functools.partial(jax.jit, static_argnames=("law", "config"))
def _beat_jit(params, smoothing, y0, law, config):
    y1, ts, trace, steps, ok, seg = beat(params, y0, law=law, smoothing=smoothing, config=config)
    return y1, ts, trace, steps, ok, seg, state_change(y0, y1)


def state_scale(y0):
    """Scale of the reduced coordinates for acceleration: |z0| + 1 ml, ml/s, 0.01 cm^2(/s)."""
    return jnp.abs(reduce_state(y0)) + reduce_state(jnp.asarray(_STATE_SCALE))


__all__ = ["SolverConfig", "beat", "state_change", "state_scale", "VALVE_LAWS", "INTEGRATORS"]
