"""The model side of a fit: parameter transforms, observations, residuals and their batched
Jacobians, and the one preparation of a dataset that `fit` and `fit_cohort` share.

The residual for a parameter vector is, per measured signal, (model - data) / sigma at the
data's times, where the model is the smooth-law steady-state beat (Anderson, warm started
from `y_guess`) repeated with the period 60 / HR and shifted by a fitted time shift; then,
per scalar observation, (model - observed) / sigma. Fitted parameters live in an
unconstrained space u: log for positive ones, a scaled logistic where bounds exist
(`DEFAULT_BOUNDS`). Every call of the model's beat and steady state is in this module
(`Problem.residuals`, `curves`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from cvsjax.data import Dataset
from cvsjax.integrate import beat
from cvsjax.metrics import beat_metrics
from cvsjax.model import signals_on_grid
from cvsjax.parameters import Parameters, check_names, initial_state, with_values
from cvsjax.solver import Rodas4, Solver, resolve
from cvsjax.steady import SteadyState, steady_state

DEFAULT_BOUNDS = {"dc": (0.0, 1.0)}
"""Bounds of fitted parameters [their units]; every other fitted parameter is positive and
fitted in log space. dc may be 0 (a competent valve), so it gets a bounded transform."""
SHIFT = "shift"
"""Name of the fitted time shift [s] between the data's time axis and the model's beat."""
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


class Observations(eqx.Module):
    """What a dataset gives a fit (a batch of patients: each field with a leading axis).

    Units: each signal's model unit (`cvsjax.model.SIGNAL_UNITS`), each scalar's
    (`cvsjax.METRIC_UNITS`). A sample of infinite sigma has a residual (and Jacobian row)
    of exactly 0, which pads datasets to a common length (`padded`).
    """

    t: jax.Array
    """(samples,) sample times [s] on the data's time axis."""
    values: jax.Array
    """(signals, samples) measured signals."""
    sigmas: jax.Array
    """(signals,) noise std per signal, or (signals, samples) per sample."""
    scalar_values: jax.Array
    """(scalars,) observed scalars."""
    scalar_sigmas: jax.Array
    """(scalars,) their sigma."""

    def padded(self, n: int) -> Observations:
        """The same observations over `n` samples: past its own, t repeats its last time,
        values are 0 and sigmas (per sample) inf."""
        t, values = np.asarray(self.t), np.asarray(self.values)
        own = t.shape[0]
        sigmas = np.asarray(self.sigmas)
        if sigmas.ndim == 1:
            sigmas = np.repeat(sigmas[:, None], own, axis=1)
        pad = n - own
        return Observations(
            t=jnp.asarray(np.concatenate([t, np.full(pad, t[-1] if own else 0.0)])),
            values=jnp.asarray(np.pad(values, ((0, 0), (0, pad)))),
            sigmas=jnp.asarray(np.pad(sigmas, ((0, 0), (0, pad)), constant_values=np.inf)),
            scalar_values=self.scalar_values,
            scalar_sigmas=self.scalar_sigmas,
        )


def sigmas_of(data: Dataset) -> np.ndarray:
    """Per signal [its unit]: the noise std from the sidecar, else the signal's range
    (max - min), divided by sqrt(weight) when a weight is given."""
    out = []
    for s in data.names:
        sigma = data.noise.get(s)
        if sigma is None:
            span = float(np.ptp(data.signals[s]))
            sigma = span if span > 0 else 1.0
        out.append(sigma / math.sqrt(data.weights.get(s, 1.0)))
    return np.array(out)


def observations_of(data: Dataset, scalars: Sequence[str], scalar_sigma=None) -> Observations:
    """`data`'s signals (sigmas `sigmas_of`) and its `scalars`, of sigma `scalar_sigma[name]`
    or `SCALAR_REL_SIGMA` x the value."""
    sigma_of = {**{n: SCALAR_REL_SIGMA * abs(v) for n, v in data.scalars.items()},
                **(scalar_sigma or {})}  # fmt: skip
    return Observations(
        t=jnp.asarray(data.t),
        values=jnp.asarray(
            np.array([data.signals[s] for s in data.names]).reshape(len(data.names), data.n)
        ),
        sigmas=jnp.asarray(sigmas_of(data)),
        scalar_values=jnp.asarray([float(data.scalars[n]) for n in scalars]),
        scalar_sigmas=jnp.asarray([float(sigma_of[n]) for n in scalars]),
    )


class Problem(eqx.Module):
    """The model side of a fit: base parameters, what is fitted and which signals and
    scalars are compared, and how the steady state is found: `solver` (the integrator),
    `tol` (traced, like the solver's tolerances) and `max_beats`. The observations and the
    warm start are arguments."""

    base: Parameters
    names: tuple[str, ...] = eqx.field(static=True)
    signals: tuple[str, ...] = eqx.field(static=True)
    transform: Transform = eqx.field(static=True)
    fit_shift: bool = eqx.field(static=True)
    scalars: tuple[str, ...] = eqx.field(static=True, default=())
    tol: jax.Array = eqx.field(converter=lambda x: jnp.asarray(x, jnp.float64), default=1e-6)
    max_beats: int = eqx.field(static=True, default=40)
    solver: Solver = eqx.field(default_factory=Rodas4)

    def _at(self, u):
        """The parameters (traced) and the time shift [s] at `u`."""
        k = len(self.names)
        theta = self.transform.to_theta(u[:k])
        shift = u[k] if self.fit_shift else 0.0
        return with_values(self.base, **dict(zip(self.names, theta))), shift

    def steady_state(self, u, y_guess, smoothing) -> SteadyState:
        """The steady state at `u` (warm start `y_guess`), as every fit call finds it; its
        `result` is classified as `cvsjax.simulate` classifies (without the range check
        of the sampled beat)."""
        q, _ = self._at(u)
        return steady_state(q, y_guess, smoothing=smoothing, solver=self.solver, tol=self.tol,
                            max_beats=self.max_beats)  # fmt: skip

    def residuals(self, u, y_guess, observations: Observations, smoothing):
        """Weighted residuals (signals x samples, then scalars) and (steady state, ok):
        `u` (unknowns,), `y_guess` (states,) the steady state's warm start, `smoothing`
        the valve law's widths. NaN everywhere where the steady state failed."""
        obs = observations
        q, shift = self._at(u)
        steady = self.steady_state(u, y_guess, smoothing)
        y_star, ok = steady.y_start, steady.converged
        tau = jnp.mod(obs.t - shift, q.period)
        grid = jnp.linspace(0.0, q.period, SCALAR_GRID) if self.scalars else tau[:0]
        times = jnp.concatenate([tau, grid])
        trace = beat(q, y_star, smoothing=smoothing, solver=self.solver, ts=times).trace
        n = tau.shape[0]
        parts = []
        if self.signals:
            sig = signals_on_grid(q, tau, trace[:n])
            model = jnp.stack([sig[s] for s in self.signals])
            per = obs.sigmas if obs.sigmas.ndim == 2 else obs.sigmas[:, None]
            parts.append(((model - obs.values) / per).reshape(-1))
        if self.scalars:
            m = beat_metrics(q, grid, trace[n:])
            model = jnp.stack([m[s] for s in self.scalars])
            parts.append((model - obs.scalar_values) / obs.scalar_sigmas)
        r = jnp.concatenate(parts)
        r = jnp.where(ok & jnp.all(jnp.isfinite(r)), r, jnp.nan)
        return r, (y_star, ok)

    def residuals_and_jacobian(self, u, y_guess, observations: Observations, smoothing):
        """`residuals` and their Jacobian dr/du (forward mode, all columns in one pass):
        (r, jac, (steady state, ok))."""

        def fn(v):
            r, aux = self.residuals(v, y_guess, observations, smoothing)
            return r, (r, aux)

        jac, (r, aux) = jax.jacfwd(fn, has_aux=True)(u)
        return r, jac, aux

    def params_at(self, u) -> Parameters:
        """The parameters (host floats) at `u`."""
        theta = np.asarray(self.transform.to_theta(jnp.asarray(u[: len(self.names)])))
        return with_values(self.base, **dict(zip(self.names, map(float, theta))))


@eqx.filter_jit
def curves(problem: Problem, u, y_start, smoothing, ts) -> dict:
    """The model's signals at times `ts` [s] on the data's axis: one beat from `y_start`
    (a steady state) at the parameters and shift of `u`."""
    q, shift = problem._at(u)
    tau = jnp.mod(ts - shift, q.period)
    trace = beat(q, y_start, smoothing=smoothing, solver=problem.solver, ts=tau).trace
    return signals_on_grid(q, tau, trace)


class BatchAxes(NamedTuple):
    """vmap axes of a batched call `fn(problem, u, y_guess, observations, smoothing)`:
    0 where each row has its own, None where the rows share one (pytree prefixes)."""

    problem: int | None = None
    u: int = 0
    y_guess: int = 0
    observations: int | None = None
    smoothing: None = None


STARTS = BatchAxes(problem=None, observations=None)
"""Rows are starts that share one problem and dataset."""
PATIENTS = BatchAxes(problem=0, observations=0)
"""Rows are patients, each with its own base parameters (its HR) and observations."""


class Batched(NamedTuple):
    """`Problem.residuals` and `Problem.residuals_and_jacobian`, vmapped and compiled:
    each called as `fn(problem, us, y_guess, observations, smoothing)`."""

    residuals: Callable
    jacobian: Callable


def _residuals(problem, u, y_guess, observations, smoothing):
    return problem.residuals(u, y_guess, observations, smoothing)


def _residuals_and_jacobian(problem, u, y_guess, observations, smoothing):
    return problem.residuals_and_jacobian(u, y_guess, observations, smoothing)


@functools.cache
def batched(axes: BatchAxes = STARTS) -> Batched:
    """The batched residual calls over `axes`, compiled once per `axes`."""
    return Batched(
        residuals=eqx.filter_jit(eqx.filter_vmap(_residuals, in_axes=tuple(axes))),
        jacobian=eqx.filter_jit(eqx.filter_vmap(_residuals_and_jacobian, in_axes=tuple(axes))),
    )


def check_fitted_names(names: Sequence[str]) -> None:
    """ValueError for an unknown parameter name or one named twice."""
    check_names(dict.fromkeys(names))
    if len(set(names)) != len(names):
        raise ValueError(f"fit: a parameter is named twice in {', '.join(names)}")


@dataclasses.dataclass(frozen=True)
class Setup:
    """One dataset made ready to fit."""

    problem: Problem
    """Its base: the parameters given, with the sidecar's HR unless HR is fitted."""
    observations: Observations
    start: dict[str, float]
    """Start values [each parameter's unit]."""
    u0: np.ndarray
    """The start in u, the shift (0) last where fitted."""
    y0: np.ndarray
    """The cold start of the steady state [state units] (`initial_state` of the base)."""


def prepare(
    data: Dataset,
    params: Parameters,
    names: Sequence[str],
    *,
    start: Mapping | None = None,
    bounds: dict | None = None,
    fit_shift: bool = True,
    scalar_sigma: dict | None = None,
    tol: float = 1e-6,
    solver: Solver | None = None,
    caller: str = "fit",
    context: str = "",
) -> Setup:
    """Check a fit of `names` to `data` and build its `Setup` (arguments as in `fit`).
    Errors start with `caller`; `context` (e.g. " (a.csv)") follows the name of a start
    value that is not fitted."""
    names = tuple(names)
    check_fitted_names(names)
    for n in start or {}:
        if n not in names:
            raise ValueError(f"{caller}: start value for {n!r}{context}, which is not fitted "
                             f"({', '.join(names)})")  # fmt: skip
    start = {**{n: float(getattr(params, n)) for n in names}, **(start or {})}
    if "HR" not in names and "HR" in data.scalars:
        params = with_values(params, HR=float(data.scalars["HR"]))
    transform = Transform.for_names(names, bounds)
    scalars = tuple(n for n in data.scalars if n != "HR")
    for n in scalars:
        if n not in SCALAR_FITTABLE:
            raise ValueError(
                f"{caller}: scalar observation {n!r} of {data.path} cannot be fitted (no "
                f"derivative); fittable: {', '.join(SCALAR_FITTABLE)}"
            )
    if not data.names and not scalars:
        raise ValueError(f"{caller}: {data.path} has neither signals nor scalar observations")
    fit_shift = fit_shift and bool(data.names)
    problem = Problem(params, names, data.names, transform, fit_shift, scalars, tol,
                      solver=resolve(solver, "smooth"))  # fmt: skip
    u0 = np.concatenate([transform.to_u([start[n] for n in names]), [0.0] if fit_shift else []])
    return Setup(
        problem=problem, observations=observations_of(data, scalars, scalar_sigma), start=start,
        u0=u0, y0=np.asarray(initial_state(params)),
    )  # fmt: skip


__all__ = [
    "DEFAULT_BOUNDS", "SHIFT", "SCALAR_GRID", "SCALAR_FITTABLE", "SCALAR_REL_SIGMA", "Transform",
    "Observations", "sigmas_of", "observations_of", "Problem", "curves", "BatchAxes", "STARTS",
    "PATIENTS", "Batched", "batched", "check_fitted_names", "Setup", "prepare",
]  # fmt: skip
