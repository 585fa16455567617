"""Beats as a heart beats them: each beat starts from the state the previous one ended in.

A recording's beats have RR intervals of their own, and the model relaxes slowly (the
beat-to-beat change shrinks by ~0.9 per beat), so no beat of a variable rhythm is at the
periodic steady state of its own interval. `chain` integrates beats one after another:
beat k lasts `rr[k]`, its driver (and the atria's activation) restarts at its own onset
(tau = 0), and it starts from beat k-1's end state; beat 0 starts from `y0`, e.g. the
periodic steady state of a run-in (`run_in_rr`).

One compiled program serves any number of beats and any RR sequence: a `lax.scan` over
beats with a fixed number of save times per beat (pad with any time inside the beat).
Traceable and differentiable in forward mode (the tangents ride along the scan from beat
to beat; a `y0` from `cvsjax.steady_state` brings the implicit-function derivative of the
run-in's steady state).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jaxtyping import Array, Bool, Float, Int

from ..model.equations import signals_on_grid
from ..model.layout import Layout, layout_of
from ..model.parameters import Parameters, with_values
from ..model.smoothing import Smoothing
from .integrate import beat
from .solver import Solver, resolve

RUN_IN_BEATS = 5
"""The run-in's period is the median RR of the record's first 5 beats (`run_in_rr`)."""


class Chained(eqx.Module):
    """Beats integrated one after another (states in `layout.names` order).

    **Fields:** `rr`: (beats,) their RR intervals [s]; `y_starts`: (beats, n) each beat's
    start state (`y_starts[0]` is `y0`); `y_end`: (n,) the last beat's end state; `ts`:
    (beats, m) save times from each beat's onset [s]; `trace`: (beats, m, n) the states
    there; `steps`: (beats,) solver steps; `ok`: (beats,) each beat's integrator reached its
    end.
    """

    rr: Float[Array, " beats"]
    y_starts: Float[Array, "beats n"]
    y_end: Float[Array, " n"]
    ts: Float[Array, "beats m"]
    trace: Float[Array, "beats m n"]
    steps: Int[Array, " beats"]
    ok: Bool[Array, " beats"]
    layout: Layout = eqx.field(static=True)

    def signals(self, params: Parameters) -> dict[str, Float[Array, "beats m"]]:
        """Every signal of `params`' configuration at the save times: name -> (beats, m)."""
        return jax.vmap(lambda r, t, y: signals_on_grid(beat_params(params, r), t, y))(
            self.rr, self.ts, self.trace
        )


def beat_params(params: Parameters, rr) -> Parameters:
    """`params` for a beat of RR interval `rr` [s] (HR = 60 / rr; traceable)."""
    return with_values(params, HR=60.0 / rr)


def chain(
    params: Parameters,
    y0: Float[Array, " n"],
    rr: Float[Array, " beats"],
    ts: Float[Array, "beats m"],
    *,
    valve_law: str = "smooth",
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
) -> Chained:
    """Integrate beats one after another: beat k lasts `rr[k]` [s], starts where beat k-1
    ended (beat 0 at `y0`), and is saved at `ts[k]` (m,) [s from its onset, in [0, rr[k]]].

    **Arguments:** as `cvsjax.solve.integrate.beat` (`valve_law`, `smoothing`, `solver`: a
    Rosenbrock integrator, since save times are given). `params.HR` is not used: each
    beat's heart rate is 60 / rr[k].

    **Returns:** a `Chained`. Traceable (jit, vmap, jacfwd).
    """
    solver = resolve(solver, valve_law)
    smoothing = Smoothing.or_default(smoothing)
    rr = jnp.asarray(rr, jnp.float64)
    ts = jnp.asarray(ts, jnp.float64)
    if rr.ndim != 1 or ts.ndim != 2 or ts.shape[0] != rr.shape[0]:
        raise ValueError(f"chain: rr {rr.shape} and ts {ts.shape}: expected (beats,) and "
                         "(beats, m)")  # fmt: skip

    def body(y, xs):
        r, t = xs
        b = beat(beat_params(params, r), y, valve_law=valve_law, smoothing=smoothing,
                 solver=solver, ts=t)  # fmt: skip
        return b.y_end, (y, b.trace, b.steps, b.ok)

    y_end, (starts, trace, steps, ok) = lax.scan(body, jnp.asarray(y0), (rr, ts))
    return Chained(rr, starts, y_end, ts, trace, steps, ok, layout_of(params))


def run_in_rr(rr, beats: int = RUN_IN_BEATS) -> float:
    """The run-in's RR interval [s]: the median of the first `beats` intervals of `rr`."""
    rr = np.asarray(rr, float)
    if rr.size == 0 or not np.all(rr > 0):
        raise ValueError(f"chain: RR intervals {rr}: expected at least one, each > 0")
    return float(np.median(rr[:beats]))


__all__ = ["Chained", "chain", "beat_params", "run_in_rr", "RUN_IN_BEATS"]
