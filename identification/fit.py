"""Fit valve and ventricle parameters to measured curves, through the periodic steady state.

`fit` runs an optimizer (`identification.runners`; Levenberg-Marquardt by default,
`identification.levenberg_marquardt`) on the residuals of `identification.problem`, from
one or several starts at once, and reports the best start's estimates with Gauss-Newton
uncertainty (`identification.uncertainty`) as a `FitResult`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

import cvsjax
from cvsjax.data import Dataset
from cvsjax.files import atomic_write_text
from cvsjax.parameters import Parameters
from cvsjax.smoothing import Smoothing
from cvsjax.solver import Solver

from .levenberg_marquardt import fingerprint, load_checkpoint, save_checkpoint
from .problem import (
    DEFAULT_BOUNDS,
    SCALAR_FITTABLE,
    SHIFT,
    STARTS,
    Problem,
    Transform,
    batched,
    curves,
    prepare,
)
from .results import classify
from .runners import OPTIMIZERS, run_optimizer
from .uncertainty import Estimates, gauss_newton


@dataclasses.dataclass
class FitResult:
    """Estimates with Gauss-Newton uncertainty. Units: each parameter's (`cvsjax.UNITS`),
    shift in s, rms per signal in the signal's model unit. `result`: how the fit ended, a
    name of `identification.results.FIT_RESULTS` ("converged", "max_iter" or "failed");
    `detail`: why ("" when converged)."""

    names: tuple[str, ...]
    estimates: dict[str, float]
    stderr: dict[str, float]
    ci95: dict[str, list[float]]
    correlation: dict[str, dict[str, float]]
    rms: dict[str, float]
    result: str
    detail: str
    iterations: int
    seconds: float
    loss_history: list[float]
    optimizer: str
    start: dict[str, float]
    starts: int
    best_start: int
    params: Parameters = dataclasses.field(repr=False)
    data: Dataset | None = dataclasses.field(repr=False, default=None)
    y_start: np.ndarray | None = dataclasses.field(repr=False, default=None)

    @property
    def converged(self) -> bool:
        """The fit passed its convergence test (`result == "converged"`)."""
        return self.result == "converged"

    def to_dict(self) -> dict:
        keys = ("estimates", "stderr", "ci95", "correlation", "rms", "converged", "result",
                "detail", "iterations", "seconds", "loss_history", "optimizer", "start", "starts",
                "best_start")  # fmt: skip
        out = {k: getattr(self, k) for k in keys}
        out["names"] = list(self.names)
        out["units"] = {n: cvsjax.UNITS.get(n, "s") for n in self.estimates}
        return finite_or_none(out)

    def save_json(self, path) -> None:
        atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    def summary(self) -> str:
        lines = [f"{'parameter':>10} {'estimate':>12} {'stderr':>10}   95 % interval"]
        for n in self.estimates:
            lo, hi = self.ci95[n]
            lines.append(
                f"{n:>10} {self.estimates[n]:12.5g} {self.stderr[n]:10.3g}   [{lo:.5g}, {hi:.5g}]"
            )
        rms = ", ".join(f"{k} {v:.3g}" for k, v in self.rms.items())
        lines.append(f"converged: {self.converged} after {self.iterations} iterations, "
                     f"{self.seconds:.1f} s; residual RMS: {rms}")  # fmt: skip
        if self.detail:
            lines.append(f"{self.result}: {self.detail}")
        return "\n".join(lines)


def finite_or_none(obj):
    """`obj` (dicts, lists, numbers) for JSON: non-finite floats as None, numpy scalars as
    Python's."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def fit(
    data: Dataset,
    params: Parameters,
    names: Sequence[str],
    *,
    start: dict | None = None,
    optimizer: str = "lm",
    starts: int = 1,
    spread: float = 0.3,
    seed: int = 0,
    max_iter: int = 60,
    rtol: float = 1e-7,
    bounds: dict | None = None,
    fit_shift: bool = True,
    smoothing: Smoothing | None = None,
    continuation: Sequence[float] = (),
    learning_rate: float = 0.02,
    scalar_sigma: dict | None = None,
    progress: bool = True,
    tol: float = 1e-6,
    solver: Solver | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
) -> FitResult:
    """Fit `names` (flat parameter names) to the curves of `data`; everything else stays
    at `params`.

    **Arguments:**
    - `start`: start values (name -> value); default the values in `params`.
    - `optimizer`: "lm" (Levenberg-Marquardt, `identification.levenberg_marquardt`,
      default), "optimistix" (its LevenbergMarquardt), "adam" or "lbfgs" (optax).
    - `starts`: number of starting points, fitted at once (vmapped): the first is `start`,
      the others drawn log-uniformly within +-`spread` of it (seed `seed`).
    - `max_iter`: optimizer steps; `rtol`: LM's relative tolerance on the parameters.
    - `bounds`: name -> (low, high) for bounded transforms (added to `DEFAULT_BOUNDS`).
    - `fit_shift`: fit a time shift [s] between data and model (else 0).
    - `smoothing`: widths of the smooth valve law; `continuation`: factors (e.g. (8, 2))
      by which the widths are multiplied in preliminary fits, wide to narrow, each
      starting where the last ended, before the final fit at `smoothing`.
    - `scalar_sigma`: name -> sigma of scalar observations (`data.scalars`, except HR,
      which sets the heart rate); default 2 % of each value. Fittable: `SCALAR_FITTABLE`.
      A dataset of scalars alone (no signals) is fitted the same way.
    - `progress`: print a line per iteration to stderr.
    - `tol`: tolerance of the periodic steady state (its change over a beat,
      `cvsjax.steady_state`); it sets the noise floor of the fit (clean data, two
      parameters: estimates within ~1e-5 of the truth at 1e-6, ~1e-7 at 1e-8; a cold start
      did not reach 1e-9 within the 40 beats allowed). `solver`: the integrator (default
      `cvsjax.Rodas4()`, rtol = atol = 1e-6).
    - `checkpoint`: a file (.npz) where the LM loop's state is saved (atomically) after
      every iteration (optimizer "lm"); removed when the fit ends. `resume=True` goes on from
      it (it must come from a fit of the same data, settings and starts) with the same
      result as a run never stopped; without `resume` an existing checkpoint is replaced.

    **Returns:** a `FitResult` of the best start; its `result` says how that start's fit
    ended ("converged", "max_iter" or "failed", `identification.results.classify`).
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"fit: optimizer = {optimizer!r}: expected one of "
                         f"{', '.join(OPTIMIZERS)}")  # fmt: skip
    setup = prepare(
        data, params, names, start=start, bounds=bounds, fit_shift=fit_shift,
        scalar_sigma=scalar_sigma, tol=tol, solver=solver,
    )  # fmt: skip
    problem, observations, u0 = setup.problem, setup.observations, setup.u0
    smoothing = Smoothing() if smoothing is None else smoothing
    rng = np.random.default_rng(seed)
    us = np.tile(u0, (starts, 1))
    k = len(problem.names)
    if starts > 1:
        us[1:, :k] += rng.uniform(np.log(1 - spread), np.log(1 + spread), (starts - 1, k))
    t0 = time.perf_counter()
    history: list[float] = []
    iterations = 0
    ys = jnp.tile(jnp.asarray(setup.y0), (starts, 1))
    stages = (*continuation, None)
    saved, key = None, None
    if checkpoint is not None:
        if optimizer != "lm":
            raise ValueError(f"fit: checkpoint needs optimizer 'lm', not {optimizer!r}")
        key = fingerprint(problem, u0, us, observations, stages, optimizer, max_iter, rtol,
                          smoothing)  # fmt: skip
        saved = load_checkpoint(checkpoint, key) if resume else None
        if saved is not None and progress:
            sys.stderr.write(f"resuming from {checkpoint} (iteration {int(saved['it'])})\n")
    for stage, factor in enumerate(stages):
        sm = smoothing if factor is None else smoothing.scaled(factor)
        extra = {}
        if checkpoint is not None:
            if saved is not None and stage < int(saved["stage"]):
                continue  # finished before the stop: the saved stage holds its result
            if saved is not None and stage == int(saved["stage"]):
                extra["resume"] = saved
                history[:] = [float(h) for h in saved["history"]]
            extra["save"] = functools.partial(save_checkpoint, checkpoint, key, stage)
        run = run_optimizer(
            optimizer, problem, us, ys, observations, sm, max_iter=max_iter, rtol=rtol,
            learning_rate=learning_rate, progress=progress, history=history, it0=iterations,
            **extra,
        )  # fmt: skip
        us, ys, iterations = run.us, run.ys, run.iterations
    losses = run.losses
    best = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.inf)))
    if run.info is not None:  # Levenberg-Marquardt: why the best start stopped
        outcome = run.info.outcome(best, max_iter)
    else:
        done = bool(run.converged[best])
        outcome = classify(converged=done, done=done, finite=bool(np.isfinite(losses[best])),
                           max_iter=max_iter)  # fmt: skip
    estimates, y_star = _estimates_at(problem, us[best], ys[best], observations, smoothing, data)
    seconds = time.perf_counter() - t0
    if checkpoint is not None and os.path.exists(checkpoint):
        os.remove(checkpoint)
    return FitResult(
        names=problem.names, **vars(estimates), result=outcome.result, detail=outcome.detail,
        iterations=iterations, seconds=seconds, loss_history=history, optimizer=optimizer,
        start=setup.start, starts=starts, best_start=best, params=problem.params_at(us[best]),
        data=data, y_start=np.asarray(y_star),
    )  # fmt: skip


def _estimates_at(problem, u, y, observations, smoothing, data) -> tuple[Estimates, object]:
    """Gauss-Newton `Estimates` at `u` (warm start `y`) and the steady state there."""
    r, jac, (y_star, ok) = batched(STARTS).jacobian(  # the compiled function of the fit loop
        problem, jnp.asarray(u)[None], jnp.asarray(y)[None], observations, smoothing
    )
    r, jac = np.asarray(r[0]), np.asarray(jac[0])
    return gauss_newton(problem, u, r, jac, observations.scalar_sigmas, data), y_star[0]


def fitted_curves(result: FitResult, ts=None, smoothing: Smoothing | None = None):
    """The fitted model's signals at times `ts` [s] (default: 2 ms over the data)."""
    data = result.data
    if ts is None:
        ts = np.arange(data.t[0], data.t[-1], 2e-3)
    problem = Problem(result.params, (), data.names, Transform((), (), ()), True)
    u = np.array([result.estimates.get(SHIFT, 0.0)])
    smoothing = Smoothing() if smoothing is None else smoothing
    out = curves(problem, jnp.asarray(u), jnp.asarray(result.y_start), smoothing, jnp.asarray(ts))
    return np.asarray(ts), {s: np.asarray(out[s]) for s in data.names}


def plot_fit(result: FitResult, path) -> None:
    """PNG of each measured signal (dots) against the fitted model (line); the matplotlib
    backend is left alone and the figure is not kept open."""
    from cvsjax.model import SIGNAL_UNITS
    from cvsjax.plotting import new_figure, save_figure

    data = result.data
    ts, model = fitted_curves(result)
    n = len(data.names)
    fig, axes = new_figure(n, 1, figsize=(7, 1.9 * n + 0.6), sharex=True, squeeze=False)
    for ax, s in zip(axes[:, 0], data.names):
        ax.plot(data.t, data.signals[s], ".", ms=2, color="0.5", label="data")
        ax.plot(ts, model[s], "-", lw=1.2, color="C3", label="fitted model")
        ax.set_ylabel(f"{s} [{SIGNAL_UNITS[s]}]")
        ax.text(0.99, 0.95, f"RMS {result.rms[s]:.3g}", transform=ax.transAxes, ha="right",
                va="top", fontsize=8)  # fmt: skip
    axes[0, 0].legend(loc="upper left", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fitted = ", ".join(n for n in result.names)
    fig.suptitle(f"{data.path.split('/')[-1]}: fit of {fitted}", fontsize=10)
    save_figure(fig, path)


__all__ = [
    "FitResult", "finite_or_none", "fit", "fitted_curves", "plot_fit", "OPTIMIZERS",
    "DEFAULT_BOUNDS", "SCALAR_FITTABLE", "SHIFT",
]  # fmt: skip
