"""Simulation to the periodic steady state, and its Solution.

`simulate` runs the Anderson iteration of `cvsjax.steady.anderson_loop` as one compiled
loop (default) or brute force beat by beat, then keeps the last beat on a fine grid.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .integrate import VALVE_LAWS, SolverConfig, _beat_jit, state_change
from .metrics import extremes, nonphysical_detail
from .model import SIGNAL_NAMES, VOLUME_IDX, signals_on_grid
from .parameters import Parameters, initial_state
from .smoothing import Smoothing
from .steady import anderson_loop

RESULTS = ("converged", "max_beats", "solver_failure", "nonphysical")
ANDERSON_MAX_BEATS = 40
"""Beats the compiled Anderson loop may use before brute force takes over."""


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
    - `result`: "converged", "max_beats", "solver_failure" or "nonphysical" (a steady
      state with a chamber volume <= 0 or the aperture outside [0, Amax]; `detail` says
      which and when); `method`: "brute",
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
    detail: str = ""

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

    def replay(self, changes, last):
        """Record beats run elsewhere (the compiled Anderson loop) and its last beat."""
        for change in changes:
            self.history.append(float(change))
            if self.show:
                self.show(self.count, float(change))
        y, y1, trace, steps, ok, seg = last
        ts = jnp.linspace(0.0, self.args[0].period, self.config.n_points)
        self.last = (y, (y1, ts, trace, steps, ok, seg, state_change(y, y1)))


_anderson_jit = jax.jit(anderson_loop, static_argnames=("law", "config", "max_beats"))


def _brute_force(beats: _BeatMap, y, tol, min_beats) -> str:
    while beats.count < beats.max_beats:
        y1, change, ok = beats(y)
        if not ok:
            return "solver_failure"
        if change < tol and beats.count >= min_beats:
            return "converged"
        y = y1
    return "max_beats"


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
    map after 4 plain beats (8-16 beats, one compiled loop: `cvsjax.steady.anderson_loop`)
    and falls back to brute force from the best state found if it has not converged
    within 40 beats (`Solution.method` says so).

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
        limit = min(max_beats, ANDERSON_MAX_BEATS)
        y, _, k, done, history, best_y, last = _anderson_jit(
            params, y, smoothing, valve_law, config, tol, limit
        )
        changes = np.asarray(history[: int(k)])
        beats.replay(changes, last)
        if bool(done):
            result = "converged"
        elif not np.isfinite(changes).any():
            result = "solver_failure"
        elif beats.count < max_beats:
            used = "anderson+brute"
            result = _brute_force(beats, best_y, tol, min_beats)
        else:
            result = "max_beats"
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
    detail = nonphysical(sol)
    if detail and result == "converged":
        sol = dataclasses.replace(sol, result="nonphysical", detail=detail)
        result = sol.result
    if throw and result != "converged":
        raise RuntimeError(
            f"simulate: {result} after {sol.beats} beats (last change {sol.change:.2e}, "
            f"tol {tol:.0e})" + (f": {sol.detail}" if sol.detail else "")
        )
    return sol


def nonphysical(sol: Solution) -> str:
    """`nonphysical_detail` of a `Solution`'s last beat."""
    return nonphysical_detail(extremes(sol.t, sol.traces), sol.params)


__all__ = ["simulate", "Solution", "nonphysical"]
