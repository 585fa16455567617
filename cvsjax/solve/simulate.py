"""Simulation to the periodic steady state, and its Solution.

`simulate` runs the Anderson iteration of `cvsjax.solve.steady.anderson_loop` as one compiled
loop (default) or brute force beat by beat, then keeps the last beat on a fine grid.
Under a trace (`jax.jit`, `jax.vmap`, `jax.grad`, `jax.jacfwd` of a function that calls
it) it takes the traceable path instead, `cvsjax.solve.steady.steady_beat`.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..model.equations import signal_names, signals_on_grid
from ..model.layout import layout_of
from ..model.metrics import extremes, nonphysical_detail, physical
from ..model.parameters import Parameters, initial_state
from ..model.smoothing import Smoothing
from .integrate import N_POINTS, Beat, compiled_beat
from .jitcache import cached_jit
from .results import RESULTS, STEADY_RESULT_NAMES, names_of, with_physical_check
from .solver import Solver, resolve
from .steady import anderson_loop, steady_beat

RESULT_NAMES = tuple(n for n in STEADY_RESULT_NAMES if n != "invalid_parameters")
"""The results a `Solution` can have: converged, max_beats, solver_failure, nonphysical."""
ANDERSON_MAX_BEATS = 40
"""Beats the compiled Anderson loop may use before brute force takes over."""
METHODS = ("anderson", "brute")

_signals_on_grid = cached_jit(signals_on_grid, name="signals_on_grid")


class Solution(eqx.Module):
    """The last beat of a simulation and how it was reached (a pytree).

    **Fields:**
    - `params`, `valve_law`, `smoothing`: what was simulated.
    - `t`: time within the beat [s] (n_points, from 0 to T inclusive).
    - `traces`: signal name -> values on `t` (every signal of docs/model.md section 1).
    - `y_start`, `y_final`: state at the start and end of the last beat (`layout_of(params).names`).
    - `beats`: beats integrated (beat-equivalents); `change`: the last beat's
      `state_change`.
    - `status`: the `cvsjax.RESULTS` item; `result` (a property) its name: "converged",
      "max_beats", "solver_failure" or "nonphysical" (a steady state with a chamber volume
      <= 0 or a valve aperture outside [0, its Amax]; `detail` says which and when).
    - `method`: "brute", "anderson" or "anderson+brute" (the acceleration stalled, brute
      force finished).
    - `steps_per_beat`: solver steps (accepted and rejected) of the last beat.
    - `segments_per_beat`: event segments of the last beat (exact law; 1 if smooth).
    - `change_history`: the change after each beat; `seconds`: wall time.

    Under a trace every array field is traced, `detail` is "" and `seconds` NaN.
    """

    params: Parameters
    valve_law: str = eqx.field(static=True)
    smoothing: Smoothing | None
    t: np.ndarray
    traces: dict[str, np.ndarray]
    y_start: np.ndarray
    y_final: np.ndarray
    beats: int
    change: float
    status: RESULTS
    method: str = eqx.field(static=True)
    steps_per_beat: int
    segments_per_beat: int
    change_history: np.ndarray
    seconds: float = eqx.field(static=True)
    detail: str = eqx.field(static=True, default="")

    def __getitem__(self, name: str) -> np.ndarray:
        if name == "t":
            return self.t
        if name not in self.traces:
            raise KeyError(f"unknown signal {name!r}; signals: t, {', '.join(self.traces)}")
        return self.traces[name]

    @property
    def is_traced(self) -> bool:
        """Whether this Solution was made under a trace (its arrays are tracers)."""
        return isinstance(self.y_start, jax.core.Tracer)

    @property
    def result(self):
        """The name of `status` (str); under a trace, the traced `RESULTS` item."""
        return self.status if self.is_traced else names_of(self.status)

    @property
    def converged(self):
        return self.status == RESULTS.converged if self.is_traced else self.result == "converged"

    @property
    def total_volume(self) -> float:
        """Sum of the chamber volumes (six, eight with atria) at the end of the last beat [ml]."""
        return float(np.sum(self.y_final[list(layout_of(self.params).volume_idx)]))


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


class _BeatMap:
    """Evaluates the beat map with the compiled beat, counting beats and keeping the last."""

    def __init__(self, params, smoothing, valve_law, solver, n_points, show, max_beats):
        self.args = (params, smoothing)
        self.valve_law, self.solver, self.n_points = valve_law, solver, n_points
        self.show, self.max_beats = show, max_beats
        self.history: list[float] = []
        self.last: Beat | None = None

    @property
    def count(self) -> int:
        return len(self.history)

    def __call__(self, y):
        """One beat from `y`: returns (y_end, change, ok) and keeps the Beat in `last`."""
        out = compiled_beat(*self.args, y, self.solver, self.valve_law, self.n_points)
        change = float(out.change)
        ok = bool(out.ok) and np.isfinite(change)
        self.history.append(change)
        self.last = out
        if self.show:
            self.show(self.count, change)
        return out.y_end, change, ok

    def replay(self, changes, last: Beat):
        """Record beats run elsewhere (the compiled Anderson loop) and its last beat."""
        for change in changes:
            self.history.append(float(change))
            if self.show:
                self.show(self.count, float(change))
        self.last = last


_anderson_jit = cached_jit(anderson_loop, name="anderson_loop",
                           static_argnames=("valve_law", "max_beats", "n_points"))  # fmt: skip


def _brute_force(beats: _BeatMap, y, tol, min_beats) -> str:
    while beats.count < beats.max_beats:
        y1, change, ok = beats(y)
        if not ok:
            return "solver_failure"
        if change < tol and beats.count >= min_beats:
            return "converged"
        y = y1
    return "max_beats"


def _is_traced(*trees) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))


def simulate(
    params: Parameters,
    *,
    valve_law: str = "smooth",
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    method: str = "anderson",
    tol: float = 1e-6,
    max_beats: int = 300,
    min_beats: int = 2,
    n_points: int = N_POINTS,
    y0=None,
    progress: bool | Callable[[int, float], None] = False,
    throw: bool = False,
) -> Solution:
    """Simulate to the periodic steady state.

    The steady state is a start-of-beat state whose beat changes it by less than `tol`
    (`state_change`). `method="brute"` runs beat by beat (docs/model.md section 10: 75-100
    beats for 1e-6); `method="anderson"` (default) accelerates the volume-constrained beat
    map after 4 plain beats (8-16 beats, one compiled loop: `cvsjax.solve.steady.anderson_loop`)
    and falls back to brute force from the best state found if it has not converged
    within 40 beats (`Solution.method` says so).

    **Arguments:**
    - `params`: a `Parameters` tree (e.g. `cvsjax.preset("imi")`).
    - `valve_law`: "smooth" (differentiable surrogates, widths `smoothing`) or "exact".
    - `solver`: the integrator and its tolerances: `cvsjax.Rodas4(rtol, atol)` (the default
      for both laws), `cvsjax.Ros34PW2`, `cvsjax.Kvaerno5` or, smooth law only,
      `cvsjax.NativeRodas4`; new tolerances reuse the compilation.
    - `tol`: steady-state tolerance; `max_beats`, `min_beats`: beat limits (all methods).
    - `n_points`: samples of the saved beat.
    - `y0`: start state in `cvsjax.model.layout.layout_of(params).names` order; default Smith's
      (`initial_state`).
    - `progress`: True prints the beat and change to stderr; or a callable(beat, change).
    - `throw`: raise `RuntimeError` unless the result is "converged" (under a trace: an
      `equinox.error_if` runtime error).

    **Returns:** a `Solution`. Compiled once per (mitral model, R/L form, valve law,
    integrator, n_points): new parameter values and tolerances reuse the compiled beat.

    Under a trace (a function of `params` under `jax.jit`, `jax.vmap`, `jax.grad` or
    `jax.jacfwd`) it runs `cvsjax.solve.steady.steady_beat` (Anderson, no brute-force fallback;
    `method`, `min_beats` and `progress` do not apply), differentiable with the smooth law.
    """
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: expected one of {METHODS}")
    solver = resolve(solver, valve_law)
    if valve_law == "smooth":
        smoothing = Smoothing.or_default(smoothing)
    y = initial_state(params) if y0 is None else jnp.asarray(y0, dtype=jnp.float64)
    if _is_traced(params, y, smoothing, solver):
        return _traced_simulate(params, y, valve_law, smoothing, solver, tol, max_beats,
                                n_points, throw)  # fmt: skip
    show = _progress_printer(progress)
    start = time.perf_counter()
    beats = _BeatMap(params, smoothing, valve_law, solver, n_points, show, max_beats)
    used = method
    if method == "anderson":
        limit = min(max_beats, ANDERSON_MAX_BEATS)
        found = _anderson_jit(
            params, y, valve_law=valve_law, smoothing=smoothing, solver=solver, tol=tol,
            max_beats=limit, n_points=n_points,
        )  # fmt: skip
        changes = np.asarray(found.history[: int(found.beats)])
        beats.replay(changes, found.last)
        result = names_of(found.result)
        if result == "max_beats" and beats.count < max_beats:
            used = "anderson+brute"
            result = _brute_force(beats, found.best_y, tol, min_beats)
    else:
        result = _brute_force(beats, y, tol, min_beats)
    if show and progress is True and sys.stderr.isatty():
        sys.stderr.write("\n")
    last = beats.last
    sig = _signals_on_grid(params, last.ts, last.trace)
    traces = {n: np.asarray(sig[n]) for n in signal_names(params)}
    t = np.asarray(last.ts)
    detail = ""
    if result == "converged":
        detail = nonphysical_detail(extremes(t, traces, params), params)
        result = "nonphysical" if detail else result
    sol = Solution(
        params=params, valve_law=valve_law, smoothing=smoothing, t=t, traces=traces,
        y_start=np.asarray(last.y_start), y_final=np.asarray(last.y_end), beats=beats.count,
        change=float(last.change), status=getattr(RESULTS, result), method=used,
        steps_per_beat=int(last.steps), segments_per_beat=int(last.segments),
        change_history=np.asarray(beats.history), seconds=time.perf_counter() - start,
        detail=detail,
    )  # fmt: skip
    if throw and result != "converged":
        raise RuntimeError(
            f"simulate: {result} after {sol.beats} beats (last change {sol.change:.2e}, "
            f"tol {tol:.0e})" + (f": {sol.detail}" if sol.detail else "")
        )
    return sol


def _traced_simulate(params, y0, valve_law, smoothing, solver, tol, max_beats, n_points, throw):
    steady, last = steady_beat(
        params, y0, valve_law=valve_law, smoothing=smoothing, solver=solver, tol=tol,
        max_beats=max_beats, n_points=n_points,
    )  # fmt: skip
    sig = signals_on_grid(params, last.ts, last.trace)
    ranges = extremes(last.ts, sig, params, xp=jnp)
    status = with_physical_check(steady.result, physical(ranges, params))
    if throw:
        sig = status.error_if(sig, status != RESULTS.converged)
    return Solution(
        params=params, valve_law=valve_law, smoothing=smoothing, t=last.ts, traces=sig,
        y_start=last.y_start, y_final=last.y_end, beats=steady.beats, change=last.change,
        status=status, method="anderson", steps_per_beat=last.steps,
        segments_per_beat=last.segments, change_history=steady.history, seconds=float("nan"),
    )  # fmt: skip


def nonphysical(sol: Solution) -> str:
    """`nonphysical_detail` of a `Solution`'s last beat."""
    return nonphysical_detail(extremes(sol.t, sol.traces, sol.params), sol.params)


__all__ = ["simulate", "Solution", "nonphysical", "RESULT_NAMES"]
