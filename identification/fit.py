"""Fit valve and ventricle parameters to measured curves, through the periodic steady state.

The model's residual for a parameter vector is, per measured signal, (model - data) / sigma
at the data's times, where the model is the smooth-law steady-state beat (Anderson, warm
started from the previous iterate's steady state) repeated with the period 60 / HR and
shifted by a fitted time shift. Fitted parameters live in an unconstrained space: log for
positive ones, a scaled logistic where bounds exist (`DEFAULT_BOUNDS`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

import cvsjax
from cvsjax._io import atomic_write, atomic_write_text
from cvsjax.data import Dataset
from cvsjax.integrate import beat
from cvsjax.metrics import beat_metrics
from cvsjax.model import signals_on_grid
from cvsjax.parameters import Parameters, check_names, initial_state, with_values
from cvsjax.smoothing import Smoothing
from cvsjax.steady import steady_state

SOLVERS = ("lm", "optimistix", "adam", "lbfgs")
DEFAULT_BOUNDS = {"dc": (0.0, 1.0)}
"""Bounds of fitted parameters [their units]; every other fitted parameter is positive and
fitted in log space. dc may be 0 (a competent valve), so it gets a bounded transform."""
SHIFT = "shift"
"""Name of the fitted time shift [s] between the data's time axis and the model's beat."""
Z95 = 1.959963984540054
SCALAR_GRID = 1001
"""Samples of the beat from which scalar observations (EDV, ESV, ...) are computed."""
SCALAR_FITTABLE = (
    "EDV", "ESV", "SV", "EF", "SV_forward", "regurgitant_volume", "regurgitant_fraction",
    "P_ao_sys", "P_ao_dia", "P_lv_max", "Q_mt_peak",
)  # fmt: skip
"""Scalar observations with derivatives (`cvsjax.metrics.waveform_metrics`); valve timings
and EDP are located on the sampled beat and have none, so they cannot be fitted."""
SCALAR_REL_SIGMA = 0.02
"""Default sigma of a scalar observation: 2 % of its value."""


@dataclasses.dataclass(frozen=True)
class Transform:
    """theta <-> u: log for positive parameters, lo + (hi - lo) sigmoid(u) for bounded ones."""

    names: tuple[str, ...]
    lows: tuple[float, ...]  # nan where log
    highs: tuple[float, ...]

    @classmethod
    def for_names(cls, names, bounds=None):
        bounds = {**DEFAULT_BOUNDS, **(bounds or {})}
        lows = tuple(float(bounds.get(n, (np.nan, np.nan))[0]) for n in names)
        highs = tuple(float(bounds.get(n, (np.nan, np.nan))[1]) for n in names)
        for n, lo, hi in zip(names, lows, highs):
            if np.isfinite(lo) and not hi > lo:
                raise ValueError(f"fit: bounds of {n} = ({lo}, {hi}): expected low < high")
        return cls(tuple(names), lows, highs)

    @property
    def bounded(self):
        return np.isfinite(np.array(self.lows))

    def to_theta(self, u):
        lo, hi = np.nan_to_num(self.lows), np.nan_to_num(self.highs)
        return jnp.where(self.bounded, lo + (hi - lo) * jax.nn.sigmoid(u), jnp.exp(u))

    def to_u(self, theta):
        theta = np.asarray(theta, float)
        out = np.empty_like(theta)
        for i, (name, x) in enumerate(zip(self.names, theta)):
            if self.bounded[i]:
                lo, hi = self.lows[i], self.highs[i]
                span = hi - lo
                x = min(max(x, lo + 1e-3 * span), hi - 1e-3 * span)  # keep a start off the bound
                out[i] = math.log((x - lo) / (hi - x))
            else:
                if not x > 0:
                    raise ValueError(f"fit: start value {name} = {x}: expected > 0 (log space)")
                out[i] = math.log(x)
        return out

    def dtheta_du(self, u):
        theta = np.asarray(self.to_theta(jnp.asarray(u)))
        lo, hi = np.nan_to_num(self.lows), np.nan_to_num(self.highs)
        return np.where(
            self.bounded, (theta - lo) * (hi - theta) / np.where(self.bounded, hi - lo, 1), theta
        )


class Problem(eqx.Module):
    """The model side of a fit: base parameters, what is fitted and which signals are
    compared (the data arrays and the warm start travel as `args`)."""

    base: Parameters
    names: tuple[str, ...] = eqx.field(static=True)
    signals: tuple[str, ...] = eqx.field(static=True)
    transform: Transform = eqx.field(static=True)
    fit_shift: bool = eqx.field(static=True)
    scalars: tuple[str, ...] = eqx.field(static=True, default=())
    tol: float = eqx.field(static=True, default=1e-6)
    max_beats: int = eqx.field(static=True, default=40)

    def residuals(self, u, args):
        """Weighted residuals (signals x samples, then scalars) and (steady state, ok).

        `args` = (y_guess, t, values, sigmas, scalar_values, scalar_sigmas, smoothing);
        `sigmas` per signal (signals,) or per sample (signals, samples): a sample of
        infinite sigma has a residual (and Jacobian row) of exactly 0, which pads data
        to a common length (`identification.cohort_fit`).
        """
        y_guess, t, values, sigmas, scalar_values, scalar_sigmas, smoothing = args
        k = len(self.names)
        theta = self.transform.to_theta(u[:k])
        shift = u[k] if self.fit_shift else 0.0
        q = with_values(self.base, **dict(zip(self.names, theta)))
        steady = steady_state(
            q, y_guess, smoothing=smoothing, tol=self.tol, max_beats=self.max_beats
        )
        y_star, ok = steady.y_start, steady.converged
        tau = jnp.mod(t - shift, q.period)
        grid = jnp.linspace(0.0, q.period, SCALAR_GRID) if self.scalars else tau[:0]
        trace = beat(q, y_star, smoothing=smoothing, ts=jnp.concatenate([tau, grid])).trace
        n = tau.shape[0]
        parts = []
        if self.signals:
            sig = signals_on_grid(q, tau, trace[:n])
            model = jnp.stack([sig[s] for s in self.signals])
            per = sigmas if sigmas.ndim == 2 else sigmas[:, None]
            parts.append(((model - values) / per).reshape(-1))
        if self.scalars:
            m = beat_metrics(q, grid, trace[n:])
            model = jnp.stack([m[s] for s in self.scalars])
            parts.append((model - scalar_values) / scalar_sigmas)
        r = jnp.concatenate(parts)
        r = jnp.where(ok & jnp.all(jnp.isfinite(r)), r, jnp.nan)
        return r, (y_star, ok)

    def params_at(self, u) -> Parameters:
        theta = np.asarray(self.transform.to_theta(jnp.asarray(u[: len(self.names)])))
        return with_values(self.base, **dict(zip(self.names, map(float, theta))))


@dataclasses.dataclass
class FitResult:
    """Estimates with Gauss-Newton uncertainty. Units: each parameter's (`cvsjax.UNITS`),
    shift in s, rms per signal in the signal's model unit."""

    names: tuple[str, ...]
    estimates: dict[str, float]
    stderr: dict[str, float]
    ci95: dict[str, list[float]]
    correlation: dict[str, dict[str, float]]
    rms: dict[str, float]
    converged: bool
    iterations: int
    seconds: float
    loss_history: list[float]
    solver: str
    start: dict[str, float]
    starts: int
    best_start: int
    params: Parameters = dataclasses.field(repr=False)
    data: Dataset | None = dataclasses.field(repr=False, default=None)
    y_start: np.ndarray | None = dataclasses.field(repr=False, default=None)

    def to_dict(self) -> dict:
        keys = ("estimates", "stderr", "ci95", "correlation", "rms", "converged", "iterations",
                "seconds", "loss_history", "solver", "start", "starts", "best_start")  # fmt: skip
        out = {k: getattr(self, k) for k in keys}
        out["names"] = list(self.names)
        out["units"] = {n: cvsjax.UNITS.get(n, "s") for n in self.estimates}
        return _finite_or_none(out)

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
        return "\n".join(lines)


def _finite_or_none(obj):
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _check_names(names):
    check_names(dict.fromkeys(names))
    if len(set(names)) != len(names):
        raise ValueError(f"fit: a parameter is named twice in {', '.join(names)}")


def _sigmas(data: Dataset):
    """Per signal: the noise std from the sidecar, else the signal's range (max - min),
    divided by sqrt(weight) when a weight is given."""
    out = []
    for s in data.names:
        sigma = data.noise.get(s)
        if sigma is None:
            span = float(np.ptp(data.signals[s]))
            sigma = span if span > 0 else 1.0
        out.append(sigma / math.sqrt(data.weights.get(s, 1.0)))
    return np.array(out)


def fit(
    data: Dataset,
    params: Parameters,
    names: Sequence[str],
    *,
    start: dict | None = None,
    solver: str = "lm",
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
    steady_tol: float = 1e-6,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
) -> FitResult:
    """Fit `names` (flat parameter names) to the curves of `data`; everything else stays
    at `params`.

    **Arguments:**
    - `start`: start values (name -> value); default the values in `params`.
    - `solver`: "lm" (optimistix Levenberg-Marquardt, default), "adam" or "lbfgs" (optax).
    - `starts`: number of starting points, fitted at once (vmapped): the first is `start`,
      the others drawn log-uniformly within +-`spread` of it (seed `seed`).
    - `max_iter`: solver steps; `rtol`: LM's relative tolerance on the parameters.
    - `bounds`: name -> (low, high) for bounded transforms (added to `DEFAULT_BOUNDS`).
    - `fit_shift`: fit a time shift [s] between data and model (else 0).
    - `smoothing`: widths of the smooth valve law; `continuation`: factors (e.g. (8, 2))
      by which the widths are multiplied in preliminary fits, wide to narrow, each
      starting where the last ended, before the final fit at `smoothing`.
    - `scalar_sigma`: name -> sigma of scalar observations (`data.scalars`, except HR,
      which sets the heart rate); default 2 % of each value. Fittable: `SCALAR_FITTABLE`.
      A dataset of scalars alone (no signals) is fitted the same way.
    - `progress`: print a line per iteration to stderr.
    - `steady_tol`: tolerance of the periodic steady state (its change over a beat,
      `cvsjax.steady.steady_state`); it sets the noise floor of the fit (clean data, two
      parameters: estimates within ~1e-5 of the truth at 1e-6, ~1e-7 at 1e-8; a cold start
      did not reach 1e-9 within the 40 beats allowed).
    - `checkpoint`: a file (.npz) where the LM loop's state is saved (atomically) after
      every iteration (solver "lm"); removed when the fit ends. `resume=True` goes on from
      it (it must come from a fit of the same data, settings and starts) with the same
      result as a run never stopped; without `resume` an existing checkpoint is replaced.
    """
    if solver not in SOLVERS:
        raise ValueError(f"fit: solver = {solver!r}: expected one of {', '.join(SOLVERS)}")
    names = tuple(names)
    _check_names(names)
    start = {**{n: float(getattr(params, n)) for n in names}, **(start or {})}
    for n in start:
        if n not in names:
            raise ValueError(
                f"fit: start value for {n!r}, which is not fitted ({', '.join(names)})"
            )
    if "HR" not in names and "HR" in data.scalars:
        params = with_values(params, HR=float(data.scalars["HR"]))
    smoothing = Smoothing() if smoothing is None else smoothing
    transform = Transform.for_names(names, bounds)
    scalars = tuple(n for n in data.scalars if n != "HR")
    for n in scalars:
        if n not in SCALAR_FITTABLE:
            raise ValueError(
                f"fit: scalar observation {n!r} of {data.path} cannot be fitted (no derivative);"
                f" fittable: {', '.join(SCALAR_FITTABLE)}"
            )
    if not data.names and not scalars:
        raise ValueError(f"fit: {data.path} has neither signals nor scalar observations")
    fit_shift = fit_shift and bool(data.names)
    problem = Problem(params, names, data.names, transform, fit_shift, scalars, steady_tol)
    u0 = np.concatenate([transform.to_u([start[n] for n in names]), [0.0] if fit_shift else []])
    rng = np.random.default_rng(seed)
    us = np.tile(u0, (starts, 1))
    k = len(names)
    if starts > 1:
        us[1:, :k] += rng.uniform(np.log(1 - spread), np.log(1 + spread), (starts - 1, k))
    t0 = time.perf_counter()
    y0 = np.asarray(initial_state(params))
    sigma_of = {**{n: SCALAR_REL_SIGMA * abs(v) for n, v in data.scalars.items()},
                **(scalar_sigma or {})}  # fmt: skip
    arrays = (
        jnp.asarray(data.t),
        jnp.asarray(
            np.array([data.signals[s] for s in data.names]).reshape(len(data.names), data.n)
        ),
        jnp.asarray(_sigmas(data)),
        jnp.asarray([float(data.scalars[n]) for n in scalars]),
        jnp.asarray([float(sigma_of[n]) for n in scalars]),
    )
    history: list[float] = []
    iterations = 0
    ys = jnp.tile(jnp.asarray(y0), (starts, 1))
    stages = (*continuation, None)
    saved, key = None, None
    if checkpoint is not None:
        if solver != "lm":
            raise ValueError(f"fit: checkpoint needs solver 'lm', not {solver!r}")
        key = _fingerprint(problem, u0, us, arrays, stages, solver, max_iter, rtol, smoothing)
        saved = _load_checkpoint(checkpoint, key) if resume else None
        if saved is not None and progress:
            sys.stderr.write(f"resuming from {checkpoint} (iteration {int(saved['it'])})\n")
    for stage, factor in enumerate(stages):
        sm = smoothing if factor is None else smoothing.scaled(factor)
        run = RUNNERS.get(solver, _run_optax)
        extra = {}
        if checkpoint is not None:
            if saved is not None and stage < int(saved["stage"]):
                continue  # finished before the stop: the saved stage holds its result
            if saved is not None and stage == int(saved["stage"]):
                extra["resume"] = saved
                history[:] = [float(h) for h in saved["history"]]
            extra["save"] = functools.partial(_save_checkpoint, checkpoint, key, stage)
        us, ys, losses, its, done = run(
            problem, us, ys, arrays, sm, solver, max_iter, rtol, learning_rate, progress,
            history, iterations, **extra,
        )  # fmt: skip
        iterations = its
    best = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.inf)))
    result = _uncertainty(problem, us[best], ys[best], arrays, smoothing, data)
    seconds = time.perf_counter() - t0
    if checkpoint is not None and os.path.exists(checkpoint):
        os.remove(checkpoint)
    est, err, ci, corr, rms = result[:5]
    return FitResult(
        names=names, estimates=est, stderr=err, ci95=ci, correlation=corr, rms=rms,
        converged=bool(done[best]), iterations=iterations, seconds=seconds,
        loss_history=history, solver=solver, start=start, starts=starts, best_start=best,
        params=problem.params_at(us[best]), data=data, y_start=np.asarray(result[5]),
    )  # fmt: skip


def _fingerprint(*parts) -> str:
    """A digest of what a fit is (data, settings, starts): a checkpoint of another fit is
    refused."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(parts):
        digest.update(np.asarray(leaf).tobytes() if not isinstance(leaf, str) else leaf.encode())
    digest.update(repr(parts[0].names).encode())
    digest.update(f"jax {jax.__version__} cvsjax {cvsjax.__version__}".encode())  # the code too
    return digest.hexdigest()


def _save_checkpoint(path, key, stage, state):
    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, key=key, stage=stage, **state)

    atomic_write(path, write)


def _load_checkpoint(path, key):
    """The saved LM state of this fit, or None if there is no checkpoint yet."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as f:
            state = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError) as err:
        raise ValueError(f"fit: checkpoint {path} cannot be read ({err}); remove it") from None
    if str(state.get("key")) != key:
        raise ValueError(f"fit: checkpoint {path} belongs to another fit (data, parameters or "
                         "settings differ); remove it or choose another file")  # fmt: skip
    return state


def _best(losses) -> float:
    """The best finite loss over the starts (NaN if none)."""
    finite = np.isfinite(losses)
    return float(np.min(losses[finite])) if finite.any() else float("nan")


def _record(history, progress, it, losses, done):
    """Append the best finite loss over the starts to `history`; print a progress line."""
    best = _best(losses)
    history.append(best)
    if progress:
        sys.stderr.write(
            f"  iteration {it:3d}  loss {best:.6e}  converged {int(np.sum(done))}/{len(done)}\n"
        )
        sys.stderr.flush()


_BATCH_AXES = (
    None,
    0,
    (0, None, None, None, None, None, None),
)  # problem, u, (y_guess, data..., smoothing): starts that share one dataset


@eqx.filter_jit
@eqx.filter_vmap(in_axes=_BATCH_AXES)
def _batched_jacobian(problem, u, args):
    return _residuals_and_jacobian(problem, u, args)


@eqx.filter_jit
@eqx.filter_vmap(in_axes=_BATCH_AXES)
def _batched_residuals(problem, u, args):
    return problem.residuals(u, args)


def _residuals(problem, u, args):
    return problem.residuals(u, args)


@functools.cache
def _batched_calls(axes):
    """(residuals, residuals and Jacobian), vmapped over `axes` and compiled once per
    `axes`: `_BATCH_AXES` (starts sharing one dataset) or, e.g., a cohort's, in which
    every row has its own base parameters and data (`identification.cohort_fit`)."""
    if axes == _BATCH_AXES:
        return _batched_residuals, _batched_jacobian
    return (
        eqx.filter_jit(eqx.filter_vmap(_residuals, in_axes=axes)),
        eqx.filter_jit(eqx.filter_vmap(_residuals_and_jacobian, in_axes=axes)),
    )


def _call_rows(fn, axes, problem, us, args, active):
    """`fn(problem, us, args)`, batched over `axes`, with every inactive row a copy of the
    first active one (its outputs are the copy's: discard them). Rows of a vmapped loop
    all wait for the slowest, and a row whose steady state fails would run it to
    `max_beats` in every call; a copy costs what the active row costs."""
    n = us.shape[0]
    if active.all() or not active.any():
        return fn(problem, jnp.asarray(us), args)
    idx = np.where(active, np.arange(n), np.flatnonzero(active)[0])

    def rows(tree, axis):
        return tree if axis is None else jax.tree.map(lambda x: jnp.asarray(x)[idx], tree)

    args = tuple(rows(a, axis) for a, axis in zip(args, axes[2]))
    return fn(rows(problem, axes[0]), jnp.asarray(us)[idx], args)


_LM_COUNTS = ("iterations", "trial_failures", "gradient_failures", "accepted")


def _lm_first_point(residuals_fn, jacobian_fn, axes, problem, us, ys, args):
    """Residuals and Jacobian at the starts: (us, ys, r, jac, losses, ok)."""
    n = us.shape[0]
    every = np.ones(n, bool)
    r0, (y0, ok0) = _call_rows(residuals_fn, axes, problem, us, args(ys), every)
    r0 = np.asarray(r0)
    ok = np.asarray(ok0) & np.isfinite(r0).all(axis=1)
    ys = jnp.where(jnp.asarray(ok)[:, None], y0, ys)
    if ok.any():
        r, jac, (y_star, ok_jac) = _call_rows(jacobian_fn, axes, problem, us, args(ys), ok)
        r, jac = np.asarray(r), np.asarray(jac)
        ok &= np.asarray(ok_jac) & np.isfinite(r).all(axis=1) & np.isfinite(jac).all(axis=(1, 2))
        ys = jnp.where(jnp.asarray(ok)[:, None], y_star, ys)
    else:
        r, jac = r0, np.full((n, r0.shape[1], us.shape[1]), np.nan)
    r = np.where(ok[:, None], r, np.nan)  # a failed (or copied) row carries nothing
    jac = np.where(ok[:, None, None], jac, np.nan)
    losses = np.where(ok, 0.5 * np.sum(np.where(ok[:, None], r, 0.0) ** 2, axis=1), np.inf)
    return us, ys, r, jac, losses, ok


def _run_levenberg_marquardt(
    problem, us, ys, arrays, sm, solver_name, max_iter, rtol, lr, progress, history, it0,
    *, axes=_BATCH_AXES, record=_record, info=None, save=None, resume=None,
):  # fmt: skip
    """Levenberg-Marquardt with Marquardt's diagonal scaling, one problem per row of `us`.

    The rows are starts that share one dataset (`axes` = `_BATCH_AXES`: `problem` and
    `arrays` unbatched) or, with other `axes`, e.g. patients, each with its own base
    parameters and data (`problem` and `arrays` batched along axis 0 where `axes` says).
    Per iteration: residuals at the trial point (a warm-started steady state); the
    Jacobian (jax.jacfwd, all columns in one pass) only where the trial was accepted. The
    first Jacobian starts from the steady state of a first residual call at the same
    point (the same state, so the same result): a row whose steady state fails is known
    before any Jacobian, and the cold start's beats run in the cheaper program (on a busy
    2-core machine the Jacobian's ran them up to ~15x slower). A trial with a non-finite
    residual (the steady state failed) is rejected like one that raises the loss, and so is
    an accepted trial whose Jacobian is not finite; a row
    whose first steady state fails is abandoned, and a finished row is not computed again
    (its lane copies an active row's). Converged when the step is below `rtol` (u is
    log-scaled: relative), the loss stops falling (relative change < 1e-12) or the step's
    predicted reduction is below 1e-10 of the loss.

    `record(history, progress, it, losses, done)` is called after each iteration, then
    `save(state)` (a dict of arrays: the whole loop state); `resume=state` goes on from a
    saved state exactly as the run that saved it would have. `info`,
    a dict, receives per row: `first_ok` (first steady state and Jacobian finite),
    `iterations` (while the row was active: one trial each), `trial_failures` (trials
    with non-finite residuals), `gradient_failures` (trials rejected for a non-finite
    Jacobian), `accepted` (trials), `lam`, `done`, and the residuals `r`
    and Jacobian `jac` at the returned `us` (NaN for a row whose first steady state failed).
    """
    residuals_fn, jacobian_fn = _batched_calls(axes)
    args = lambda ys: (ys, *arrays, sm)  # noqa: E731
    us = np.asarray(us, float)
    n = us.shape[0]
    if resume is not None:  # the saved loop state: the run goes on as if never stopped
        keys = ("us", "r", "jac", "losses", "lam", "done", "ok")
        us, r, jac, losses, lam, done, ok = (np.asarray(resume[k]) for k in keys)
        ys = jnp.asarray(resume["ys"])
        counts = {k: np.asarray(resume[f"count_{k}"]) for k in _LM_COUNTS}
        it, left = int(resume["it"]), 0 if done.all() else int(resume["left"])
    else:
        us, ys, r, jac, losses, ok = _lm_first_point(
            residuals_fn, jacobian_fn, axes, problem, us, ys, args
        )  # fmt: skip
        lam = np.full(n, 1e-3)
        done = ~ok  # a row whose first steady state fails is abandoned
        counts = {k: np.zeros(n, int) for k in _LM_COUNTS}
        it, left = it0, max_iter
    for _ in range(left):
        left -= 1
        active = ~done
        a = np.einsum("bij,bik->bjk", jac, jac)
        g = np.einsum("bij,bi->bj", jac, np.where(np.isfinite(r), r, 0.0))
        diag = np.maximum(np.diagonal(a, axis1=1, axis2=2), 1e-12)
        step = np.zeros_like(us)
        for b in range(n):
            if not done[b]:
                m = a[b] + lam[b] * np.diag(diag[b])
                step[b] = -np.linalg.lstsq(m, g[b], rcond=None)[0]
        # Gauss-Newton's predicted loss reduction of the step: ~0 at a minimum
        predicted = -np.einsum("bj,bj->b", g, step) - 0.5 * np.einsum("bj,bjk,bk->b", step, a, step)
        trial = us + step
        if active.any():
            r_try, (y_try, ok_try) = _call_rows(
                residuals_fn, axes, problem, trial, args(ys), active
            )
            r_try = np.asarray(r_try)
            ok_try = np.asarray(ok_try) & np.isfinite(r_try).all(axis=1)
        else:
            r_try, y_try, ok_try = np.full_like(r, np.nan), ys, np.zeros(n, bool)
        loss_try = np.where(
            ok_try, 0.5 * np.sum(np.where(ok_try[:, None], r_try, 0.0) ** 2, axis=1), np.inf
        )
        accept = ~done & ok_try & (loss_try <= losses)
        gain = np.subtract(losses, loss_try, out=np.zeros(n), where=accept)  # no inf - inf
        bad_gradient = np.zeros(n, bool)
        if accept.any():
            y_new = jnp.where(jnp.asarray(accept)[:, None], y_try, ys)
            u_new = np.where(accept[:, None], trial, us)
            r_new, jac_new, _ = _call_rows(jacobian_fn, axes, problem, u_new, args(y_new), accept)
            r_new, jac_new = np.asarray(r_new), np.asarray(jac_new)
            finite = np.isfinite(r_new).all(axis=1) & np.isfinite(jac_new).all(axis=(1, 2))
            bad_gradient = accept & ~finite
            accept &= finite  # a non-finite Jacobian rejects the step: nothing of it is kept
            ys = jnp.where(jnp.asarray(accept)[:, None], y_new, ys)
            us = np.where(accept[:, None], u_new, us)
            r = np.where(accept[:, None], r_new, r)
            jac = np.where(accept[:, None, None], jac_new, jac)
            losses = np.where(accept, loss_try, losses)
        small = np.max(np.abs(step), axis=1) < rtol
        flat = accept & (gain <= 1e-12 * losses)
        lam = np.where(accept, np.maximum(lam / 3.0, 1e-12), np.minimum(lam * 4.0, 1e12))
        counts["iterations"] += active
        counts["trial_failures"] += active & ~ok_try
        counts["gradient_failures"] += bad_gradient
        counts["accepted"] += accept
        # a tiny step (or predicted reduction) is convergence only if its trial could be
        # evaluated: one that fails only because damping shrank it is not
        stalled = ok_try & ~bad_gradient & (small | (predicted <= 1e-10 * losses))
        done = done | stalled | flat | (lam >= 1e12)
        it += 1
        if save is not None:  # before the progress line: a line seen is an iteration saved
            save(dict(us=us, ys=np.asarray(ys), r=r, jac=jac, losses=losses, lam=lam, done=done,
                      ok=ok, it=it, left=left, history=np.asarray([*history, _best(losses)]),
                      **{f"count_{k}": v for k, v in counts.items()}))  # fmt: skip
        record(history, progress, it, losses, done)
        if done.all():
            break
    converged = np.isfinite(losses) & done & (lam < 1e12)
    if info is not None:
        info.update(counts, first_ok=ok, lam=lam, done=done, r=r, jac=jac)
    return us, ys, losses, it, converged


def _run_optimistix(
    problem, us, ys, arrays, sm, solver_name, max_iter, rtol, lr, progress, history, it0
):
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=1e-10)
    tags = frozenset()
    args = lambda y: (y, *arrays, sm)  # noqa: E731
    fn = problem.residuals
    f_struct, aux_struct = jax.eval_shape(lambda: fn(jnp.asarray(us[0]), args(ys[0])))
    init = eqx.filter_jit(
        eqx.filter_vmap(lambda u, a: solver.init(fn, u, a, {}, f_struct, aux_struct, tags))
    )
    step = eqx.filter_jit(eqx.filter_vmap(lambda u, s, a: solver.step(fn, u, a, {}, s, tags)))
    term = eqx.filter_jit(eqx.filter_vmap(lambda u, s, a: solver.terminate(fn, u, a, {}, s, tags)))
    batch_args = lambda ys: jax.vmap(args)(ys)  # noqa: E731
    us = jnp.asarray(us)
    state = init(us, batch_args(ys))
    done = np.zeros(us.shape[0], bool)
    it = it0
    losses = np.full(us.shape[0], np.inf)
    for _ in range(max_iter):
        new_us, new_state, (y_eval, ok) = step(us, state, batch_args(ys))
        keep = jnp.asarray(done)
        us = jnp.where(keep[:, None], us, new_us)
        state = jax.tree.map(
            lambda a, b: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
            if isinstance(a, jax.Array) and a.ndim >= 1 and a.shape[0] == us.shape[0] else b,
            state, new_state,
        )  # fmt: skip
        ys = jnp.where((jnp.asarray(ok) & ~keep)[:, None], y_eval, ys)  # warm start
        finished, _ = term(us, state, batch_args(ys))
        done = done | np.asarray(finished)
        it += 1
        losses = np.asarray(0.5 * jnp.sum(state.f_info.residual**2, axis=-1))
        _record(history, progress, it, losses, done)
        if done.all():
            break
    return np.asarray(us), ys, losses, it, done


@functools.lru_cache
def _optax_solver(name, learning_rate):
    """One optax transformation per (name, rate), so its compiled steps are reused."""
    if name == "adam":
        return optax.adam(learning_rate)
    # a backtracking line search needs values only (optax's default zoom search
    # differentiates in reverse mode, which the steady state's loops do not allow)
    return optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(max_backtracking_steps=15))


def _loss(problem, u, y, arrays, sm):
    r, (y_star, ok) = problem.residuals(u, (y, *arrays, sm))
    return 0.5 * jnp.sum(r**2), (y_star, ok)


@eqx.filter_jit
@eqx.filter_vmap(in_axes=(None, 0, 0, None, None))
def _optax_value_and_grad(problem, u, y, arrays, sm):
    """Loss, its gradient by forward mode (the steady state has no reverse mode), aux."""
    value, aux = _loss(problem, u, y, arrays, sm)
    grad = jax.jacfwd(lambda v: _loss(problem, v, y, arrays, sm)[0])(u)
    return value, grad, aux


@eqx.filter_jit
@eqx.filter_vmap(in_axes=(None, None, 0, 0, 0, 0, 0, None, None))
def _optax_update(opt, problem, u, y, g, value, state, arrays, sm):
    value_fn = lambda v: _loss(problem, v, y, arrays, sm)[0]  # noqa: E731
    upd, state = opt.update(g, state, u, value=value, grad=g, value_fn=value_fn)
    return optax.apply_updates(u, upd), state


def _run_optax(
    problem, us, ys, arrays, sm, solver_name, max_iter, rtol, lr, progress, history, it0
):
    opt = _optax_solver(solver_name, lr)
    us = jnp.asarray(us)
    state = jax.vmap(opt.init)(us)
    done = np.zeros(us.shape[0], bool)
    it = it0
    last = np.full(us.shape[0], np.inf)
    losses = last
    for _ in range(max_iter):
        losses_j, grads, (y_star, ok) = _optax_value_and_grad(problem, us, ys, arrays, sm)
        losses = np.asarray(losses_j)
        bad = ~np.isfinite(losses) | ~np.all(np.isfinite(np.asarray(grads)), axis=-1)
        grads = jnp.where(jnp.asarray(bad)[:, None], 0.0, grads)
        ys = jnp.where((ok & ~jnp.asarray(bad))[:, None], y_star, ys)
        value = jnp.where(jnp.asarray(bad), 0.0, losses_j)
        new_us, new_state = _optax_update(opt, problem, us, ys, grads, value, state, arrays, sm)
        freeze = jnp.asarray(done | bad)
        us = jnp.where(freeze[:, None], us, new_us)
        state = new_state
        done = done | (np.abs(last - losses) <= rtol * np.abs(losses))
        last = losses
        it += 1
        _record(history, progress, it, losses, done)
        if done.all():
            break
    return np.asarray(us), ys, losses, it, done


RUNNERS = {"lm": _run_levenberg_marquardt, "optimistix": _run_optimistix}


def _residuals_and_jacobian(problem, u, args):
    def fn(v):
        r, aux = problem.residuals(v, args)
        return r, (r, aux)

    jac, (r, aux) = jax.jacfwd(fn, has_aux=True)(u)
    return r, jac, aux


def _uncertainty(problem, u, y, arrays, smoothing, data):
    """Gauss-Newton covariance at `u`, scaled by the residual variance, mapped to theta."""
    r, jac, (y_star, ok) = _batched_jacobian(  # the compiled function of the fit loop
        problem, jnp.asarray(u)[None], (jnp.asarray(y)[None], *arrays, smoothing)
    )
    r, jac, y_star = np.asarray(r[0]), np.asarray(jac[0]), y_star[0]
    return (*_uncertainty_from(problem, u, r, jac, np.asarray(arrays[4]), data), y_star)


def _uncertainty_from(problem, u, r, jac, scalar_sigmas, data):
    """`_uncertainty`'s (estimates, stderr, ci95, correlation, rms) from the residuals `r`
    at `u` and their Jacobian `jac` (rows: `data`'s samples per signal, then scalars)."""
    n, p = jac.shape
    s2 = float(r @ r) / (n - p) if n > p else np.nan  # no residual variance: no intervals
    cov_u = s2 * np.linalg.pinv(jac.T @ jac)
    sd_u = np.sqrt(np.maximum(np.diag(cov_u), 0.0))
    labels = list(problem.names) + ([SHIFT] if problem.fit_shift else [])
    k = len(problem.names)
    theta = np.asarray(problem.transform.to_theta(jnp.asarray(u[:k])))
    d = problem.transform.dtheta_du(u[:k])
    est = {n: float(theta[i]) for i, n in enumerate(problem.names)}
    err = {n: float(abs(d[i]) * sd_u[i]) for i, n in enumerate(problem.names)}
    ci = {}
    for i, n in enumerate(problem.names):
        lo = problem.transform.to_theta(jnp.asarray(u[:k]) - Z95 * sd_u[:k] * (np.arange(k) == i))
        hi = problem.transform.to_theta(jnp.asarray(u[:k]) + Z95 * sd_u[:k] * (np.arange(k) == i))
        ci[n] = [float(lo[i]), float(hi[i])]
    if problem.fit_shift:
        est[SHIFT] = float(u[k])
        err[SHIFT] = float(sd_u[k])
        ci[SHIFT] = [float(u[k] - Z95 * sd_u[k]), float(u[k] + Z95 * sd_u[k])]
    scale = np.where(sd_u > 0, sd_u, np.inf)
    corr_m = cov_u / np.outer(scale, scale)
    np.fill_diagonal(corr_m, 1.0)
    corr = {a: {b: float(corr_m[i, j]) for j, b in enumerate(labels)} for i, a in enumerate(labels)}
    sig = _sigmas(data)
    n_sig = len(problem.signals) * data.n
    per = r[:n_sig].reshape(len(problem.signals), data.n)
    rms = {
        s: float(np.sqrt(np.mean((per[i] * sig[i]) ** 2))) for i, s in enumerate(problem.signals)
    }
    off = r[n_sig:] * np.asarray(scalar_sigmas)  # scalars: |model - observed| in their units
    rms.update({s: float(abs(v)) for s, v in zip(problem.scalars, off)})
    return est, err, ci, corr, rms


@eqx.filter_jit
def _model_curves(problem, u, y, smoothing, ts):
    k = len(problem.names)
    q = with_values(problem.base, **dict(zip(problem.names, problem.transform.to_theta(u[:k]))))
    shift = u[k] if problem.fit_shift else 0.0
    tau = jnp.mod(ts - shift, q.period)
    trace = beat(q, y, smoothing=smoothing, ts=tau).trace
    return signals_on_grid(q, tau, trace)


def fitted_curves(result: FitResult, ts=None, smoothing: Smoothing | None = None):
    """The fitted model's signals at times `ts` [s] (default: 2 ms over the data)."""
    data = result.data
    if ts is None:
        ts = np.arange(data.t[0], data.t[-1], 2e-3)
    problem = Problem(result.params, (), data.names, Transform((), (), ()), True)
    u = np.array([result.estimates.get(SHIFT, 0.0)])
    smoothing = Smoothing() if smoothing is None else smoothing
    out = _model_curves(
        problem, jnp.asarray(u), jnp.asarray(result.y_start), smoothing, jnp.asarray(ts)
    )
    return np.asarray(ts), {s: np.asarray(out[s]) for s in data.names}


def plot_fit(result: FitResult, path) -> None:
    """PNG of each measured signal (dots) against the fitted model (line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cvsjax.model import SIGNAL_UNITS
    from cvsjax.plotting import save_figure

    data = result.data
    ts, curves = fitted_curves(result)
    n = len(data.names)
    fig, axes = plt.subplots(n, 1, figsize=(7, 1.9 * n + 0.6), sharex=True, squeeze=False)
    for ax, s in zip(axes[:, 0], data.names):
        ax.plot(data.t, data.signals[s], ".", ms=2, color="0.5", label="data")
        ax.plot(ts, curves[s], "-", lw=1.2, color="C3", label="fitted model")
        ax.set_ylabel(f"{s} [{SIGNAL_UNITS[s]}]")
        ax.text(0.99, 0.95, f"RMS {result.rms[s]:.3g}", transform=ax.transAxes, ha="right",
                va="top", fontsize=8)  # fmt: skip
    axes[0, 0].legend(loc="upper left", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fitted = ", ".join(n for n in result.names)
    fig.suptitle(f"{data.path.split('/')[-1]}: fit of {fitted}", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)
