"""Beat-by-beat integration, periodic steady state and the Solution.

One beat is one `diffrax.diffeqsolve` from tau = 0 to T (the driver restarts every beat):
- smooth law: a single implicit solve (Kvaerno5 with a full Newton root finder; the
  closed aperture has R/L ~ 2e6 /s and is stiff);
- exact law: the same solver, segment by segment between valve events. One event
  condition, the minimum over the valves of a value that is > 0 while a valve keeps its
  mode, so the root finder always returns the *earliest* switch of any valve (diffrax
  reports the first condition in pytree order when several trigger in one step, and
  the earlier event would be lost). Modes switch, resets apply, and the next segment
  starts, inside a `lax.while_loop`.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Callable

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax import lax

from .model import (
    SIGNAL_NAMES,
    STATE_NAMES,
    VOLUME_IDX,
    apply_switches,
    event_conditions,
    full_state,
    modes_from_state,
    reduce_state,
    signals_on_grid,
    vector_field,
)
from .parameters import Parameters, initial_state
from .smoothing import Smoothing

VALVE_LAWS = ("smooth", "exact")
RESULTS = ("converged", "max_beats", "solver_failure")
MAX_SEGMENTS = 48
"""Most valve-event segments in one beat (a beat has about 8-12)."""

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
    """

    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = 20_000
    n_points: int = 1001

    def solver(self):
        newton = optx.Newton(rtol=self.rtol, atol=self.atol)  # tighter never converges at 1e-9
        return diffrax.Kvaerno5(root_finder=newton)

    def controller(self):
        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)


def _smooth_beat(params, smoothing, y0, ts, cfg: SolverConfig, adjoint):
    period = params.period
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


def beat(params, y0, *, law="smooth", smoothing=None, config=SolverConfig(), adjoint=None):
    """Integrate one beat from the start-of-beat state `y0` (12,).

    Returns `(y_end, ts, trace, steps, ok, segments)`: the state at t = T, the save times
    [s], the states there (n_points, 12), the solver steps, a success flag and the number
    of event segments (1 for the smooth law). Traceable: use inside jit/vmap/jacfwd.
    """
    adjoint = diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint
    ts = jnp.linspace(0.0, params.period, config.n_points)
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


_signals_on_grid = jax.jit(signals_on_grid)


@dataclasses.dataclass(frozen=True)
class Solution:
    """The last beat of a simulation and how it was reached.

    **Fields:**
    - `params`, `valve_law`, `smoothing`: what was simulated.
    - `t`: time within the beat [s] (n_points, from 0 to T inclusive).
    - `traces`: signal name -> values on `t` (every signal of MODEL.md section 1).
    - `y_start`, `y_final`: state at the start and end of the last beat (`STATE_NAMES`).
    - `beats`: beats integrated (beat-equivalents); `change`: the last beat's
      `state_change`.
    - `result`: "converged", "max_beats" or "solver_failure"; `method`: "brute",
      "anderson" or "anderson+brute" (the acceleration stalled, brute force finished).
    - `steps_per_beat`: solver steps (accepted and rejected) of the last beat.
    - `segments_per_beat`: event segments of the last beat (exact law; 1 if smooth).
    - `change_history`: the change after each beat; `seconds`: wall time.
    """

    params: Parameters
    valve_law: str
    smoothing: Smoothing | None
    t: np.ndarray
    traces: dict[str, np.ndarray]
    y_start: np.ndarray
    y_final: np.ndarray
    beats: int
    change: float
    result: str
    method: str
    steps_per_beat: int
    segments_per_beat: int
    change_history: np.ndarray
    seconds: float

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "t":
            return self.t
        if name not in self.traces:
            raise KeyError(f"unknown signal {name!r}; signals: t, {', '.join(SIGNAL_NAMES)}")
        return self.traces[name]

    @property
    def converged(self) -> bool:
        return self.result == "converged"

    @property
    def total_volume(self) -> float:
        """Sum of the six chamber volumes at the end of the last beat [ml]."""
        return float(np.sum(self.y_final[list(VOLUME_IDX)]))


def _progress_printer(progress) -> Callable[[int, float], None] | None:
    if progress is True:
        tty = sys.stderr.isatty()

        def show(beat_no, change):
            if tty:
                sys.stderr.write(f"\r  beat {beat_no:4d}  change {change:.2e}")
            elif beat_no % 10 == 1:
                sys.stderr.write(f"  beat {beat_no:4d}  change {change:.2e}\n")
            sys.stderr.flush()

        return show
    return progress or None


METHODS = ("anderson", "brute")


class _BeatMap:
    """Evaluates the beat map with the compiled beat, counting beats and keeping the last."""

    def __init__(self, params, smoothing, law, config, show, max_beats):
        self.args = (params, smoothing)
        self.law, self.config, self.show, self.max_beats = law, config, show, max_beats
        self.history: list[float] = []
        self.last = None

    @property
    def count(self) -> int:
        return len(self.history)

    def __call__(self, y):
        """One beat from `y`: returns (y_end, change, ok) and keeps everything in `last`."""
        out = _beat_jit(*self.args, y, self.law, self.config)
        change = float(out[-1])
        ok = bool(out[4]) and np.isfinite(change)
        self.history.append(change)
        self.last = (y, out)
        if self.show:
            self.show(self.count, change)
        return out[0], change, ok


def _brute_force(beats: _BeatMap, y, tol, min_beats) -> str:
    while beats.count < beats.max_beats:
        y1, change, ok = beats(y)
        if not ok:
            return "solver_failure"
        if change < tol and beats.count >= min_beats:
            return "converged"
        y = y1
    return "max_beats"


ANDERSON_MEMORY = 5
ANDERSON_WARMUP = 4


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


def _scaled(y, scale):
    return reduce_state(y) / scale


def state_scale(y0):
    """Scale of the reduced coordinates for acceleration: |z0| + 1 ml, ml/s, 0.01 cm^2(/s)."""
    return jnp.abs(reduce_state(y0)) + reduce_state(jnp.asarray(_STATE_SCALE))


def _anderson(beats: _BeatMap, y, tol, v_total, max_evals=40):
    """Anderson acceleration of the volume-constrained beat map after a few plain beats.
    Returns (result, best start state seen)."""
    best = (np.inf, y)
    scale = state_scale(y)
    n = scale.shape[-1]
    xs = gs = jnp.zeros((ANDERSON_MEMORY + 1, n))
    count = 0
    limit = min(beats.max_beats, beats.count + max_evals)
    while beats.count < limit:
        y1, change, ok = beats(y)
        if not ok:
            if count == 0:
                return "solver_failure", best[1]
            count, y = 0, best[1]  # restart from the best state
            continue
        if change < tol:
            return "converged", y
        if change < best[0]:
            best = (change, y)
        xs, gs = _push(xs, _scaled(y, scale)), _push(gs, _scaled(y1, scale))
        count = min(count + 1, ANDERSON_MEMORY + 1)
        if beats.count <= ANDERSON_WARMUP:
            y = y1
            continue
        y = full_state(anderson_step(xs, gs, count) * scale, v_total)
    return "max_beats", best[1]


def simulate(
    params: Parameters,
    *,
    valve_law: str = "smooth",
    smoothing: Smoothing | None = None,
    method: str = "anderson",
    tol: float = 1e-6,
    max_beats: int = 300,
    min_beats: int = 2,
    rtol: float = 1e-6,
    atol: float = 1e-6,
    n_points: int = 1001,
    y0=None,
    progress: bool | Callable[[int, float], None] = False,
    throw: bool = False,
) -> Solution:
    """Simulate to the periodic steady state.

    The steady state is a start-of-beat state whose beat changes it by less than `tol`
    (`state_change`). `method="brute"` runs beat by beat (MODEL.md section 10: 75-100
    beats for 1e-6); `method="anderson"` (default) accelerates the volume-constrained beat
    map after 4 plain beats (about 15-25 beats) and falls back to brute force from the
    best state found if it has not converged within 40 beats (`Solution.method` says so).

    **Arguments:**
    - `params`: a `Parameters` tree (e.g. `cvsjax.preset("imi")`).
    - `valve_law`: "smooth" (differentiable surrogates, widths `smoothing`) or "exact".
    - `tol`: steady-state tolerance; `max_beats`, `min_beats`: beat limits (all methods).
    - `rtol`, `atol`: integrator tolerances; `n_points`: samples of the saved beat.
    - `y0`: start state (12,) in `STATE_NAMES` order; default Smith's (`initial_state`).
    - `progress`: True prints the beat and change to stderr; or a callable(beat, change).
    - `throw`: raise `RuntimeError` unless the result is "converged".

    **Returns:** a `Solution`. Compiled once per (mitral model, R/L form, valve law,
    tolerances, n_points): new parameter values reuse the compiled beat.
    """
    if valve_law not in VALVE_LAWS:
        raise ValueError(f"valve_law = {valve_law!r}: expected one of {VALVE_LAWS}")
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: expected one of {METHODS}")
    if smoothing is None and valve_law == "smooth":
        smoothing = Smoothing()
    config = SolverConfig(rtol=rtol, atol=atol, n_points=n_points)
    y = initial_state(params) if y0 is None else jnp.asarray(y0, dtype=jnp.float64)
    show = _progress_printer(progress)
    start = time.perf_counter()
    beats = _BeatMap(params, smoothing, valve_law, config, show, max_beats)
    used = method
    if method == "anderson":
        result, y_best = _anderson(beats, y, tol, params.V_total)
        if result == "max_beats" and beats.count < max_beats:
            used = "anderson+brute"
            result = _brute_force(beats, y_best, tol, min_beats)
    else:
        result = _brute_force(beats, y, tol, min_beats)
    if show and progress is True and sys.stderr.isatty():
        sys.stderr.write("\n")
    y_start, (y1, ts, trace, steps, ok, seg, change) = beats.last
    sig = _signals_on_grid(params, ts, trace)
    sol = Solution(
        params=params, valve_law=valve_law, smoothing=smoothing, t=np.asarray(ts),
        traces={n: np.asarray(sig[n]) for n in SIGNAL_NAMES},
        y_start=np.asarray(y_start), y_final=np.asarray(y1), beats=beats.count,
        change=float(change), result=result, method=used, steps_per_beat=int(steps),
        segments_per_beat=int(seg), change_history=np.asarray(beats.history),
        seconds=time.perf_counter() - start,
    )  # fmt: skip
    if throw and result != "converged":
        raise RuntimeError(
            f"simulate: {result} after {sol.beats} beats (last change {sol.change:.2e}, "
            f"tol {tol:.0e})"
        )
    return sol


__all__ = ["simulate", "Solution", "SolverConfig", "beat", "state_change"]
