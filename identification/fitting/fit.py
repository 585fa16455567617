"""Fit valve and ventricle parameters to measured curves, through the periodic steady state.

`fit` runs an optimizer (`OPTIMIZERS`; Levenberg-Marquardt by default,
`identification.fitting.levenberg_marquardt`) on the residuals of
`identification.fitting.problem`, from one or several starts at once, and reports the best
start's estimates with Gauss-Newton uncertainty (`identification.fitting.uncertainty`) as a
`FitResult`.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import sys
import time
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from cvsjax.files import atomic_write_text, finite_or_none
from cvsjax.io.data import Dataset
from cvsjax.io.patient import Patient
from cvsjax.model.parameters import Parameters
from cvsjax.model.smoothing import Smoothing
from cvsjax.solve.solver import Solver

from ._optimizers import OPTIMIZERS, run_optimizer
from .levenberg_marquardt import fingerprint, load_checkpoint, save_checkpoint
from .problem import (
    DEFAULT_BOUNDS,
    SCALAR_FITTABLE,
    SHIFT,
    STARTS,
    Problem,
    batched,
    curves,
    observations_of,
    prepare,
    unit_of,
)
from .recording import (
    BASELINES,
    baseline_estimates,
    beats_report,
    clock_offsets,
    prepare_recording,
)
from .results import STRUCTURE_LIMIT, classify, misfit
from .uncertainty import gauss_newton, residual_structure, signal_ranges


@dataclasses.dataclass
class FitResult:
    """Estimates with Gauss-Newton uncertainty. Units: each parameter's (`cvsjax.UNITS`),
    shift in s, rms per signal in the signal's model unit. `result`: how the fit ended, a
    name of `identification.fitting.results.FIT_OUTCOMES` ("converged", "max_iter", "failed" or
    "misfit"); `detail`: why ("" when converged)."""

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
    data: Dataset | Patient | None = dataclasses.field(repr=False, default=None)
    y_start: np.ndarray | None = dataclasses.field(repr=False, default=None)
    recording: dict | None = None
    """A patient's recording: the beats found and used ("beats"), the clock offsets of its
    sources ("clock_offsets", s) and the fitted baselines ("baselines"); None for a record
    on one time axis."""
    problem: Problem | None = dataclasses.field(repr=False, default=None)
    u: np.ndarray | None = dataclasses.field(repr=False, default=None)
    """The unknowns at the estimates (parameters in u space, then the shifts)."""
    arrangement: object = dataclasses.field(repr=False, default=None)
    structure: dict | None = None
    """Is what the fit left noise? (`identification.fitting.uncertainty.residual_structure`): per
    signal the lag-1 autocorrelation of its weighted residuals within beats, per beat their
    RMS."""
    smoothing: Smoothing | None = dataclasses.field(repr=False, default=None)
    """The valve law's widths the fit used (its curves are drawn with them)."""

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
        out["units"] = {n: unit_of(n) for n in self.estimates}
        if self.recording is not None:
            out["recording"] = self.recording
        if self.structure is not None:
            beat_rms = {str(k): v for k, v in self.structure["beat_rms"].items()}
            out["residual_structure"] = {"signals": self.structure["signals"],
                                         "beat_rms": beat_rms}  # fmt: skip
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
        if self.structure is not None and self.structure["signals"]:
            lag = ", ".join(f"{k} {v['lag1']:.2f}" for k, v in self.structure["signals"].items())
            per_beat = " ".join(f"{v:.2g}" for v in self.structure["beat_rms"].values())
            lines.append(f"residual lag-1 autocorrelation within beats: {lag} (noise: ~0, "
                         f"misfit above {STRUCTURE_LIMIT:g})")  # fmt: skip
            lines.append(f"weighted residual RMS per beat (noise: ~1): {per_beat}")
        if self.detail:
            lines.append(f"{self.result}: {self.detail}")
        if self.recording is not None:
            lines.extend(recording_summary(self.recording))
        return "\n".join(lines)


def fit(
    data: Dataset | Patient,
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
    beats: str | None = None,
    rate_from: str = "",
) -> FitResult:
    """Fit `names` (flat parameter names) to the curves of `data` (a `Dataset`: one record
    on one time axis at its sidecar's heart rate; or a `cvsjax.io.patient.Patient`: one or
    more sources, its beats found and fitted as `beats` says, `identification.fitting.recording`);
    everything else stays at `params`.

    **Arguments:**
    - `start`: start values (name -> value); default the values in `params`.
    - `optimizer`: "lm" (Levenberg-Marquardt, `identification.fitting.levenberg_marquardt`,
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
    - `beats`: how a `Patient`'s beats are fitted: "auto" (default, or the manifest's),
      "chain", "record", "ensemble" or "each" (`identification.fitting.recording.MODES`);
      `rate_from`: how `params.HR` was given, reported when a record of fewer than two
      beats takes its heart rate from it.
    - `checkpoint`: a file (.npz) where the LM loop's state is saved (atomically) after
      every iteration (optimizer "lm"); removed when the fit ends. `resume=True` goes on from
      it (it must come from a fit of the same data, settings and starts) with the same
      result as a run never stopped; without `resume` an existing checkpoint is replaced.

    **Returns:** a `FitResult` of the best start; its `result` says how that start's fit
    ended ("converged", "max_iter" or "failed", `identification.fitting.results.classify`; "misfit"
    when it converged to residuals beyond the noise, `identification.fitting.results.misfit`).
    """
    if optimizer not in OPTIMIZERS:
        raise ValueError(f"fit: optimizer = {optimizer!r}: expected one of "
                         f"{', '.join(OPTIMIZERS)}")  # fmt: skip
    options = dict(start=start, bounds=bounds, fit_shift=fit_shift, scalar_sigma=scalar_sigma,
                   tol=tol, solver=solver)  # fmt: skip
    if isinstance(data, Patient):
        setup = prepare_recording(data, params, names, beats=beats, rate_from=rate_from,
                                  **options)  # fmt: skip
    else:
        if beats not in (None, "auto", "record"):
            raise ValueError(f"fit: beats = {beats!r} needs a Patient (cvsjax.io.patient."
                             "load_patient); a Dataset is fitted as one record")  # fmt: skip
        setup = prepare(data, params, names, **options)
    problem, observations, u0 = setup.problem, setup.observations, setup.u0
    smoothing = Smoothing.or_default(smoothing)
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
    estimates, y_star, r = _estimates_at(problem, us[best], ys[best], observations, smoothing)
    structure = residual_structure(problem, r, observations)
    outcome = misfit(outcome, estimates.rms, setup.stated_noise,
                     signal_ranges(problem, observations), structure)  # fmt: skip
    recording = None
    if setup.recording is not None:
        recording = recording_report(setup.recording, problem, us[best], y_star, r,
                                     estimates, smoothing)  # fmt: skip
    seconds = time.perf_counter() - t0
    if checkpoint is not None and os.path.exists(checkpoint):
        os.remove(checkpoint)
    return FitResult(
        names=problem.names, **vars(estimates), result=outcome.result, detail=outcome.detail,
        iterations=iterations, seconds=seconds, loss_history=history, optimizer=optimizer,
        start=setup.start, starts=starts, best_start=best, params=problem.params_at(us[best]),
        data=data, y_start=np.asarray(y_star), recording=recording, problem=problem,
        u=np.asarray(us[best]), arrangement=setup.recording, structure=structure,
        smoothing=smoothing,
    )  # fmt: skip


def _estimates_at(problem, u, y, observations, smoothing):
    """Gauss-Newton `Estimates` at `u` (warm start `y`), the steady state there and the
    residuals."""
    calls, args = batched(STARTS), (jnp.asarray(u)[None], jnp.asarray(y)[None])
    _, jac, (y_star, ok) = calls.jacobian(problem, *args, observations, smoothing)
    r, _ = calls.residuals(problem, *args, observations, smoothing)  # the loop's residuals
    r, jac = np.asarray(r[0]), np.asarray(jac[0])
    return gauss_newton(problem, u, r, jac, observations), y_star[0], r


def recording_report(arrangement, problem, u, y_star, r, estimates, smoothing,
                     observations=None) -> dict:  # fmt: skip
    """What the fit found in a recording: beats, clock offsets, baselines (JSON-able).
    `observations`: those `r` was computed on (default the arrangement's; a cohort's are
    padded to the cohort's samples)."""
    own = arrangement.observations
    obs = own if observations is None else observations
    model = np.asarray(curves(problem, jnp.asarray(u), jnp.asarray(y_star), smoothing, obs))
    used = int(np.isfinite(np.asarray(obs.sigmas)).sum()) + (len(r) - obs.sigmas.size)
    n_base = sum(BASELINES[k] for k in arrangement.baselines.values())
    s2 = float(r @ r) / max(used - len(u) - n_base, 1)
    return {
        "beats": beats_report(arrangement),
        "clock_offsets": clock_offsets(
            arrangement, estimates.estimates, estimates.stderr, estimates.correlation
        ),  # fmt: skip
        "baselines": baseline_estimates(arrangement, model[..., : own.samples], s2),
    }


def recording_summary(recording: dict) -> list[str]:
    """Lines for a terminal: the beats used and rejected, clock offsets, baselines."""
    beats = recording["beats"]
    hr = beats["heart_rates"]
    hr_text = f"{hr[0]:.1f}" if len(hr) == 1 else f"{min(hr):.1f}-{max(hr):.1f}"
    if beats["mode"] == "record" and len(beats["sources"]) == 1:
        how = beats.get("heart_rate_from")
        return [f"beats: the record's own time axis at HR {hr_text} beats/min (mode record"
                + (f"; HR from {how})" if how else ")")]  # fmt: skip
    lines = [f"beats: mode {beats['mode']}, reference {beats['reference']}, "
             f"{len(beats['used'])} used, HR {hr_text} beats/min"]  # fmt: skip
    for name, src in beats["sources"].items():
        b = src.get("beats")
        if b is None:
            lines.append(f"  {name}: beats of the reference ({src['how']})")
            continue
        rejected = [f"{b['onsets'][i]:.2f} s ({why})" for i, why in enumerate(b["reasons"]) if why]
        lines.append(f"  {name}: {sum(b['accepted'])} of {len(b['accepted'])} beats accepted "
                     f"({b['method']}, {src['how']})"
                     + (f"; rejected: {'; '.join(rejected)}" if rejected else ""))  # fmt: skip
    for name, c in recording["clock_offsets"].items():
        lines.append(f"  clock offset of {name}: {c['clock_offset']:.4f} s +- "
                     f"{c['stderr']:.2g} (reference time = its time + offset)")  # fmt: skip
    for s, b in recording["baselines"].items():
        text = (f"  baseline of {s}: offset {b['offset']:.3g} +- {b['offset_stderr']:.2g} "
                f"{b['unit']}")  # fmt: skip
        if "slope" in b:
            text += f", drift {b['slope']:.3g} +- {b['slope_stderr']:.2g} {b['slope_unit']}"
        lines.append(text)
    return lines


def fitted_curves(result: FitResult, ts=None, smoothing: Smoothing | None = None):
    """The fitted model's signals at times `ts` [s] (default: 2 ms over the data), with the
    fit's widths (`smoothing`, default the fit's own)."""
    data = result.data
    if ts is None:
        ts = np.arange(data.t[0], data.t[-1], 2e-3)
    if result.arrangement is not None:
        raise ValueError("fitted_curves: a patient's fit; see identification.fitting.recording")
    ts = np.asarray(ts, float)
    grid = Dataset("grid", ts, {s: np.zeros_like(ts) for s in data.names}, {})
    obs = observations_of(grid, (), heart_rate=float(result.params.HR))
    smoothing = Smoothing.or_default(result.smoothing if smoothing is None else smoothing)
    problem, u = result.problem, result.u
    out = curves(problem, jnp.asarray(u), jnp.asarray(result.y_start), smoothing, obs)[0]
    return ts, {s: np.asarray(out[i]) for i, s in enumerate(problem.signals)}


def plot_fit(result: FitResult, path) -> None:
    """PNG of each measured signal (dots) against the fitted model (line); the matplotlib
    backend is left alone and the figure is not kept open. A patient's recording: each
    signal over its record on the reference's clock, the model with its fitted baseline,
    the samples of rejected or unused beats in light grey."""
    from cvsjax.analysis.plotting import new_figure, save_figure
    from cvsjax.model.equations import SIGNAL_UNITS

    data = result.data
    panels = _panels(result)
    n = len(panels)
    one_clock = result.arrangement is None or len(result.arrangement.sources) == 1
    fig, axes = new_figure(n, 1, figsize=(7 if one_clock else 10, 1.9 * n + 0.6),
                           sharex=one_clock, squeeze=False)  # fmt: skip
    for ax, (s, source, all_t, all_x, t, x, tm, xm) in zip(axes[:, 0], panels):
        if all_t is not None and np.isfinite(all_x).sum() > len(x):  # some samples not fitted
            ax.plot(all_t, all_x, ".", ms=1.5, color="0.85", label="not fitted")
        ax.plot(t, x, ".", ms=2, color="0.45", label="data")
        ax.plot(tm, xm, "-", lw=1.1, color="C3", label="fitted model")
        ax.set_ylabel(f"{s} [{SIGNAL_UNITS[s]}]")
        where = "" if one_clock else f"{source}: "
        ax.text(0.99, 0.95, f"{where}RMS {result.rms[s]:.3g}", transform=ax.transAxes,
                ha="right", va="top", fontsize=8)  # fmt: skip
        if not one_clock:
            ax.set_xlabel("t on the reference clock [s]")
    axes[-1, 0].set_xlabel("t [s]" if one_clock else "t on the reference clock [s]")
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fitted = ", ".join(n for n in result.names)
    fig.suptitle(f"{os.path.basename(data.path)}: fit of {fitted}", fontsize=10)
    save_figure(fig, path)


def _panels(result: FitResult):
    """Per signal: (name, source, all times, all values, fitted times, values, model times,
    model values), times on the reference clock [s]; the model broken between beats."""
    if result.arrangement is None:
        data = result.data
        ts, model = fitted_curves(result)
        return [(s, "", None, None, data.t, data.signals[s], ts, model[s]) for s in data.names]
    arr, patient = result.arrangement, result.data
    obs = arr.observations
    sigmas = np.asarray(obs.sigmas)
    model = np.asarray(curves(result.problem, jnp.asarray(result.u), jnp.asarray(result.y_start),
                              Smoothing.or_default(result.smoothing), obs))  # fmt: skip
    offsets = {c: v["clock_offset"] for c, v in result.recording["clock_offsets"].items()}
    panels = []
    for i, (s, r) in enumerate(zip(arr.signals, arr.rows)):
        src = patient.sources[r]
        off = offsets.get(src.name, 0.0)
        t_all, x_all = src.data.t + off, src.data.signals[s]
        ts, xs, ms = [], [], []
        base = result.recording["baselines"].get(s)
        for g in range(len(arr.index)):
            ix = arr.index[g][r]
            fitted = np.isfinite(sigmas[g, i, : ix.size])
            line = model[g, i, : ix.size]
            drawn = np.isfinite(line)  # chained beats: the model also over unfitted beats
            t_own = src.data.t[ix]
            ts.append(t_own[drawn] + off)
            xs.append(np.where(fitted, src.data.signals[s][ix], np.nan)[drawn])
            if base is not None:  # the model as measured: with the fitted baseline
                line = line + base["offset"] + base.get("slope", 0.0) * (t_own - base["centre_s"])
            ms.append(line[drawn])
        t, x, m = (np.concatenate(v) for v in (ts, xs, ms))
        order = np.argsort(t)
        t, x, m = t[order], x[order], m[order]
        gap = np.flatnonzero(np.diff(t) > 3 * np.median(np.diff(t))) + 1 if t.size > 2 else []
        tm, xm = np.insert(t, gap, np.nan), np.insert(m, gap, np.nan)
        panels.append((s, src.name, t_all, x_all, t[np.isfinite(x)], x[np.isfinite(x)], tm, xm))
    return panels


__all__ = [
    "FitResult", "fit", "fitted_curves", "plot_fit", "recording_report",
    "OPTIMIZERS",
    "DEFAULT_BOUNDS", "SCALAR_FITTABLE", "SHIFT",
]  # fmt: skip
