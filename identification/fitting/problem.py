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

from cvsjax.io.data import Dataset
from cvsjax.model.chambers import chambers_of, group_providing
from cvsjax.model.equations import signals_on_grid
from cvsjax.model.layout import ELIMINATED, layout_of
from cvsjax.model.metrics import WAVEFORM_METRICS, beat_metrics, waveform_metric_names
from cvsjax.model.parameters import (
    UNITS,
    VALVE_OPTIONS,
    Parameters,
    check_names,
    initial_state,
    with_values,
)
from cvsjax.solve.chain import beat_params, chain
from cvsjax.solve.integrate import beat
from cvsjax.solve.jitcache import cached_jit
from cvsjax.solve.solver import Rodas4, Solver, resolve
from cvsjax.solve.steady import SteadyState, steady_beat, steady_state

DEFAULT_BOUNDS = {
    "dc": (0.0, 1.0), "dc_av": (0.0, 1.0), "dc_tc": (0.0, 1.0), "dc_pv": (0.0, 1.0),
    "E_act_la": (0.0, 2.0), "E_act_ra": (0.0, 2.0), "AV_delay": (-0.2, 0.6),
}  # fmt: skip
"""Bounds of fitted parameters [their units]; every other fitted parameter is positive and
fitted in log space. A closure defect dc may be 0 (a competent valve), an atrial active
elastance 0 (atrial fibrillation) and the AV delay any sign, so they get bounded
transforms."""
SHIFT = "shift"
"""Name of the fitted time shift [s] between the data's time axis and the model's beat."""
RUN_IN = "run_in"
"""Name of a chained recording's fitted run-in: its RR interval less the median of the first
beats' [s] (`cvsjax.solve.chain.run_in_rr`). The rhythm before a record is unknown, and the model
relaxes slowly, so the first beats carry it; a run-in at another rate moves the start state
along the slowest direction, the blood's distribution between the compliant chambers."""
START = "start_"
"""Prefix of a chained recording's fitted start volumes: `START` + a volume's name is its
departure [ml] from the run-in's steady state at the first beat's start."""
START_SD = 50.0
"""The prior std [ml] of each start volume's departure (zero mean), one residual each after
the scalars: the record's data fix what they can see of the rhythm before it (its slow
relaxation), the prior the rest (exchanges among the venous and pulmonary volumes that a
short record hardly sees, which would otherwise drift to thousands of ml)."""


def unit_of(label: str) -> str:
    """The unit of an unknown: a parameter's (`cvsjax.UNITS`), ml for a start volume, s
    for a time shift or the run-in."""
    if label in UNITS:
        return UNITS[label]
    return "ml" if label.startswith(START) else "s"


SCALAR_GRID = 1001
"""Samples of the beat from which scalar observations (EDV, ESV, ...) are computed."""
SCALAR_FITTABLE = (
    "EDV", "ESV", "SV", "EF", "SV_forward", "regurgitant_volume", "regurgitant_fraction",
    "P_ao_sys", "P_ao_dia", "P_lv_max", "Q_mt_peak",
)  # fmt: skip
"""Scalar observations with derivatives (`cvsjax.model.metrics.waveform_metrics`); valve timings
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

    The samples are in groups, each simulated at its own heart rate (one group for a record
    or an ensemble beat, one per beat for a fit of several beats), and each signal's times
    are one of a few rows (one row per source: signals of one device share its clock).
    Units: each signal's model unit (`cvsjax.model.equations.SIGNAL_UNITS`), each scalar's
    (`cvsjax.METRIC_UNITS`). A sample of infinite sigma (missing, or padding) has a residual
    (and Jacobian row) of exactly 0, which pads datasets to a common length (`padded`).
    """

    t: jax.Array
    """(groups, rows, samples) sample times [s]: on the data's axis (a record) or from
    each beat's onset on its source's clock (beats)."""
    values: jax.Array
    """(groups, signals, samples) measured signals, on the times of their row."""
    sigmas: jax.Array
    """(groups, signals, samples) noise std per sample (inf: no sample)."""
    heart_rates: jax.Array
    """(groups,) the heart rate each group is simulated at [beats/min]."""
    baseline: jax.Array
    """(signals, groups, samples, columns) orthonormal basis (in the sigma-weighted space) of
    each signal's fitted additive baseline (constant, or constant and slope); the
    residuals are projected off it (variable projection). 0 columns: no baseline."""
    scalar_values: jax.Array
    """(scalars,) observed scalars."""
    scalar_sigmas: jax.Array
    """(scalars,) their sigma."""

    @property
    def samples(self) -> int:
        return self.values.shape[-1]

    def padded(self, n: int, columns: int | None = None) -> Observations:
        """The same observations over `n` samples: past its own, t repeats its last time,
        values are 0, sigmas inf and the baseline basis 0; with `columns`, the baseline basis
        has that many columns (the added ones 0: they remove nothing)."""
        t, values, sigmas = (np.asarray(x) for x in (self.t, self.values, self.sigmas))
        pad = n - t.shape[-1]
        last = t[..., -1:] if t.shape[-1] else np.zeros(t.shape[:-1] + (1,))
        widths = ((0, 0), (0, 0), (0, pad))
        basis = np.asarray(self.baseline)
        more = 0 if columns is None else columns - basis.shape[-1]
        return Observations(
            t=jnp.asarray(np.concatenate([t, np.repeat(last, pad, axis=-1)], axis=-1)),
            values=jnp.asarray(np.pad(values, widths)),
            sigmas=jnp.asarray(np.pad(sigmas, widths, constant_values=np.inf)),
            heart_rates=self.heart_rates,
            baseline=jnp.asarray(np.pad(basis, ((0, 0), (0, 0), (0, pad), (0, more)))),
            scalar_values=self.scalar_values,
            scalar_sigmas=self.scalar_sigmas,
        )


def sigmas_of(data: Dataset) -> np.ndarray:
    """Per signal [its unit]: the noise std from the sidecar, else the signal's range
    (max - min of its samples), divided by sqrt(weight) when a weight is given."""
    out = []
    for s in data.names:
        sigma = data.noise.get(s)
        if sigma is None:
            x = data.signals[s]
            span = float(np.ptp(x[np.isfinite(x)])) if np.isfinite(x).any() else 0.0
            sigma = span if span > 0 else 1.0
        out.append(sigma / math.sqrt(data.weights.get(s, 1.0)))
    return np.array(out)


def observations_of(
    data: Dataset, scalars: Sequence[str], scalar_sigma=None, heart_rate: float | None = None
) -> Observations:
    """`data` as one record on one time axis (one group at `heart_rate` [beats/min], default
    the sidecar's HR, one row of times): its signals (sigmas `sigmas_of`; a missing sample,
    NaN, gets sigma inf) and its `scalars`, of sigma `scalar_sigma[name]` or
    `SCALAR_REL_SIGMA` x the value."""
    values = np.array([data.signals[s] for s in data.names]).reshape(len(data.names), data.n)
    missing = ~np.isfinite(values)
    sigmas = np.where(missing, np.inf, sigmas_of(data)[:, None] * np.ones_like(values))
    hr = data.scalars.get("HR", math.nan) if heart_rate is None else heart_rate
    return Observations(
        t=jnp.asarray(data.t)[None, None],
        values=jnp.asarray(np.where(missing, 0.0, values))[None],
        sigmas=jnp.asarray(sigmas)[None],
        heart_rates=jnp.asarray([float(hr)]),
        baseline=jnp.zeros((len(data.names), 1, data.n, 0)),
        **scalar_observations(data.scalars, scalars, scalar_sigma),
    )


def scalar_observations(observed: Mapping, scalars: Sequence[str], scalar_sigma=None) -> dict:
    """The `scalar_values` and `scalar_sigmas` fields of `Observations`: `scalars` of
    `observed` (name -> value), sigma `scalar_sigma[name]` or `SCALAR_REL_SIGMA` x value."""
    sigma_of = {**{n: SCALAR_REL_SIGMA * abs(v) for n, v in observed.items()},
                **(scalar_sigma or {})}  # fmt: skip
    return dict(
        scalar_values=jnp.asarray([float(observed[n]) for n in scalars]),
        scalar_sigmas=jnp.asarray([float(sigma_of[n]) for n in scalars]),
    )


PAD_RR = 1e-3
"""The length [s] of a padded beat after a record's last (`ChainPlan.padded`): a few
integrator steps."""


class ChainPlan(eqx.Module):
    """How a recording's samples meet its chained beats (`cvsjax.solve.chain`): beat k starts at
    `starts[k]` on the reference clock [s] and lasts `rr[k]` [s]. `index[k, row]`: the
    samples of that row (indices into the samples axis of `Observations`) that beat k may
    hold, those within `margin` [s] of it, so that a fitted time shift of less than
    `margin` moves a sample into its neighbour beat; `valid[k, row]` False for padding. A
    sample is compared with the beat that holds it after its row's shift."""

    starts: jax.Array
    """(beats,) [s]."""
    rr: jax.Array
    """(beats,) [s]."""
    index: jax.Array
    """(beats, rows, slots) int."""
    valid: jax.Array
    """(beats, rows, slots) bool."""
    margin: jax.Array = eqx.field(converter=lambda x: jnp.asarray(x, jnp.float64))
    """[s] (a leaf: the records of a cohort have their own)."""
    fit_run_in: bool = eqx.field(static=True, default=False)
    """The run-in's RR interval is an unknown (`RUN_IN`), else the median of the first beats'
    (the manifest's `fit_run_in`)."""
    fit_start: bool = eqx.field(static=True, default=False)
    """The first beat's volumes are unknowns (`START` + a volume's name [ml]: its departure
    from the run-in's steady state; the eliminated volume takes up their sum), else the
    run-in's steady state (the manifest's `fit_start`)."""

    def padded(self, beats: int, slots: int) -> ChainPlan:
        """The same plan over `beats` beats of `slots` save slots: each added beat lasts
        `PAD_RR` after the last and holds no sample, added slots hold none."""
        starts, rr = np.asarray(self.starts), np.asarray(self.rr)
        index, valid = np.asarray(self.index), np.asarray(self.valid)
        more, wider = beats - rr.size, slots - index.shape[-1]
        if more < 0 or wider < 0:
            raise ValueError(f"ChainPlan.padded: {beats} beats, {slots} slots: the plan has "
                             f"{rr.size}, {index.shape[-1]}")  # fmt: skip
        widths = ((0, more), (0, 0), (0, wider))
        return dataclasses.replace(
            self,
            starts=jnp.asarray(np.concatenate([starts, starts[-1] + rr[-1]
                                               + PAD_RR * np.arange(more)])),
            rr=jnp.asarray(np.concatenate([rr, np.full(more, PAD_RR)])),
            index=jnp.asarray(np.pad(index, widths)),
            valid=jnp.asarray(np.pad(valid, widths)),
        )  # fmt: skip


class Problem(eqx.Module):
    """The model side of a fit: base parameters, what is fitted and which signals and
    scalars are compared, and how the steady state is found: `solver` (the integrator),
    `tol` (traced, like the solver's tolerances) and `max_beats`. The observations and the
    warm start are arguments.

    `rows[i]`: the row of `Observations.t` that signal i is sampled on (default: all on row
    0). With `fit_shift`, each row of times has a fitted time shift [s] (the unknowns after
    the parameters, named `shift_names`), but the rows in `fixed_rows`, which stay at 0.
    """

    base: Parameters
    names: tuple[str, ...] = eqx.field(static=True)
    signals: tuple[str, ...] = eqx.field(static=True)
    transform: Transform = eqx.field(static=True)
    fit_shift: bool = eqx.field(static=True)
    scalars: tuple[str, ...] = eqx.field(static=True, default=())
    tol: jax.Array = eqx.field(converter=lambda x: jnp.asarray(x, jnp.float64), default=1e-6)
    max_beats: int = eqx.field(static=True, default=40)
    solver: Solver = eqx.field(default_factory=Rodas4)
    rows: tuple[int, ...] = eqx.field(static=True, default=())
    shift_names: tuple[str, ...] = eqx.field(static=True, default=(SHIFT,))
    fixed_rows: tuple[int, ...] = eqx.field(static=True, default=())
    chain: ChainPlan | None = None
    """A recording's beats chained (`ChainPlan`): one group, its heart rate the run-in's;
    None: each group a periodic steady state."""

    @property
    def n_rows(self) -> int:
        """Rows of sample times (sources)."""
        return 1 + max(self.rows, default=0)

    @property
    def row_of_signal(self) -> tuple[int, ...]:
        return self.rows or (0,) * len(self.signals)

    @property
    def start_volumes(self) -> tuple[str, ...]:
        """The volumes whose start is fitted (a chained recording's `fit_start`)."""
        if self.chain is None or not self.chain.fit_start:
            return ()
        layout = layout_of(self.base)
        return tuple(v for v in layout.volumes if v != ELIMINATED)

    @property
    def labels(self) -> tuple[str, ...]:
        """The unknowns: the fitted parameters, the fitted shifts, then (a chained
        recording) `RUN_IN` and the start volumes (`START` + name)."""
        run_in = (RUN_IN,) if self.chain is not None and self.chain.fit_run_in else ()
        starts = tuple(START + v for v in self.start_volumes)
        return self.names + (self.shift_names if self.fit_shift else ()) + run_in + starts

    def _at(self, u):
        """The parameters (traced) and the time shift of each row [s] at `u`."""
        k = len(self.names)
        theta = self.transform.to_theta(u[:k])
        shifts = jnp.zeros(self.n_rows, u.dtype)
        fitted = [r for r in range(self.n_rows) if r not in self.fixed_rows]
        if self.fit_shift and fitted:
            shifts = shifts.at[jnp.asarray(fitted)].set(u[k : k + len(fitted)])
        return with_values(self.base, **dict(zip(self.names, theta))), shifts

    def _groups(self, u, y_guess, observations: Observations, smoothing, steady: bool = True):
        """Per group: the model's signals at the observed times (groups, signals, samples),
        its scalar metrics (groups, scalars), the steady states (groups x states,) and ok.
        `steady=False`: `y_guess` is the steady state already (no iteration)."""
        if self.chain is not None:
            return self._chained(u, y_guess, observations, smoothing, steady)
        q, shifts = self._at(u)
        n_groups = observations.heart_rates.shape[0]
        fitted_hr = "HR" in self.names

        def one(hr, y0, t_rows):
            p = q if fitted_hr else with_values(q, HR=hr)
            tau = jnp.mod(t_rows - shifts[:, None], p.period)
            grid = jnp.linspace(0.0, p.period, SCALAR_GRID) if self.scalars else tau[0, :0]
            n = tau.size
            times = jnp.concatenate([tau.reshape(-1), grid])
            if steady:  # the steady state and its samples: one derivative pass (steady_beat)
                st, b = steady_beat(p, y0, smoothing=smoothing, solver=self.solver,
                                    tol=self.tol, max_beats=self.max_beats, ts=times)  # fmt: skip
                y_star, ok, trace = st.y_start, st.converged, b.trace
            else:
                y_star, ok = y0, jnp.asarray(True)
                trace = beat(p, y_star, smoothing=smoothing, solver=self.solver, ts=times).trace
            sig = signals_on_grid(p, times[:n], trace[:n])
            model = jnp.stack(
                [sig[s].reshape(tau.shape)[r] for s, r in zip(self.signals, self.row_of_signal)]
            ) if self.signals else jnp.zeros((0, tau.shape[-1]))  # fmt: skip
            if self.scalars:
                m = beat_metrics(p, grid, trace[n:])
                scal = jnp.stack([m[s] for s in self.scalars])
            else:
                scal = jnp.zeros(0)
            return model, scal, y_star, ok

        ys = y_guess.reshape(n_groups, -1)
        if n_groups == 1:  # one steady state: no batch (bit for bit as a single record)
            out = one(observations.heart_rates[0], ys[0], observations.t[0])
            model, scal, y_star, ok = (x[None] for x in out)
        else:
            model, scal, y_star, ok = jax.vmap(one)(observations.heart_rates, ys, observations.t)
        return model, scal, y_star.reshape(-1), jnp.all(ok)

    def _chained(self, u, y_guess, observations: Observations, smoothing, steady: bool):
        """`_groups` of a chained recording (one group): the run-in's steady state at the
        group's heart rate, then the beats of `chain` one after another from it; the
        model's signals at every sample a beat holds (NaN at a sample none holds), the
        scalars from the run-in's beat."""
        q, shifts = self._at(u)
        plan = self.chain
        volumes = self.start_volumes
        at = len(self.labels) - len(volumes)  # the start volumes are the last unknowns
        rr_in = 60.0 / observations.heart_rates[0] + (u[at - 1] if plan.fit_run_in else 0.0)
        p_in = beat_params(q, rr_in)
        grid = jnp.linspace(0.0, p_in.period, SCALAR_GRID)
        options = dict(smoothing=smoothing, solver=self.solver)
        if steady and self.scalars:
            st, b = steady_beat(p_in, y_guess, tol=self.tol, max_beats=self.max_beats, ts=grid,
                                **options)  # fmt: skip
            y_star, ok, grid_trace = st.y_start, st.converged, b.trace
        elif steady:
            st = steady_state(p_in, y_guess, tol=self.tol, max_beats=self.max_beats, **options)
            y_star, ok, grid_trace = st.y_start, st.converged, None
        else:
            y_star, ok = y_guess, jnp.asarray(True)
            grid_trace = beat(p_in, y_star, ts=grid, **options).trace if self.scalars else None
        n_beats, n_rows, slots = plan.index.shape
        times = observations.t[0] - shifts[:, None]  # (rows, samples) on the model's clock
        tau = times[jnp.arange(n_rows)[None, :, None], plan.index] - plan.starts[:, None, None]
        rr = plan.rr[:, None, None]
        holds = plan.valid & (tau >= 0.0) & (tau < rr)
        ts = jnp.clip(tau, 0.0, rr).reshape(n_beats, -1)
        y_first = y_star
        if volumes:
            layout = layout_of(q)
            moved = jnp.asarray([layout.idx[v] for v in volumes])
            d = u[at:]
            y_first = y_first.at[moved].add(d).at[layout.idx[ELIMINATED]].add(-jnp.sum(d))
        beats = chain(q, y_first, plan.rr, ts, **options)
        sig = beats.signals(q)
        n = observations.samples
        held = [jnp.zeros(n).at[plan.index[:, row]].add(holds[:, row]) > 0  # per row
                for row in range(n_rows)]  # fmt: skip
        rows_out = []
        for s, row in zip(self.signals, self.row_of_signal):
            v = jnp.where(holds[:, row], sig[s].reshape(n_beats, n_rows, slots)[:, row], 0.0)
            total = jnp.zeros(n, v.dtype).at[plan.index[:, row]].add(v)
            rows_out.append(jnp.where(held[row], total, jnp.nan))
        model = jnp.stack(rows_out) if self.signals else jnp.zeros((0, n))
        if self.scalars:
            m = beat_metrics(p_in, grid, grid_trace)
            scal = jnp.stack([m[s] for s in self.scalars])
        else:
            scal = jnp.zeros(0)
        return model[None], scal[None], y_star, ok & jnp.all(beats.ok)

    def steady_state(self, u, y_guess, smoothing) -> SteadyState:
        """The steady state at `u` (warm start `y_guess`) of a single-group fit, as every
        fit call finds it; its `result` is classified as `cvsjax.simulate` classifies
        (without the range check of the sampled beat)."""
        q, _ = self._at(u)
        return steady_state(q, y_guess, smoothing=smoothing, solver=self.solver, tol=self.tol,
                            max_beats=self.max_beats)  # fmt: skip

    def residuals(self, u, y_guess, observations: Observations, smoothing):
        """Weighted residuals (groups x signals x samples, then scalars, then the start
        volumes' prior, `START_SD`) and (steady states, ok): `u` (unknowns,), `y_guess`
        (groups x states,) the steady states' warm start,
        `smoothing` the valve law's widths. Each signal's residuals are projected off its
        baseline basis. NaN everywhere where a steady state failed."""
        obs = observations
        model, scal, y_star, ok = self._groups(u, y_guess, obs, smoothing)
        parts = []
        if self.signals:
            # a sample of infinite sigma (missing, padding) is 0, even where no chained
            # beat holds it (NaN model); a fitted sample no beat holds is NaN: not ok
            r = jnp.where(jnp.isinf(obs.sigmas), 0.0, (model - obs.values) / obs.sigmas)
            if obs.baseline.shape[-1]:
                r = project_off(r, obs.baseline)
            parts.append(r.reshape(-1))
        if self.scalars:
            model_scalars = jnp.mean(scal, axis=0)  # several beats: their mean
            parts.append((model_scalars - obs.scalar_values) / obs.scalar_sigmas)
        if self.start_volumes:
            parts.append(u[len(u) - len(self.start_volumes) :] / START_SD)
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


def project_off(r, basis):
    """`r` (groups, signals, samples) minus, per signal, its projection on the orthonormal
    columns of `basis` (signals, groups, samples, columns)."""
    g, s, n = r.shape
    rs = jnp.swapaxes(r, 0, 1).reshape(s, g * n)
    q = basis.reshape(s, g * n, -1)
    rs = rs - jnp.einsum("snk,sk->sn", q, jnp.einsum("snk,sn->sk", q, rs))
    return jnp.swapaxes(rs.reshape(s, g, n), 0, 1)


@cached_jit(name="curves", filter=True, packages=("identification",))
def curves(problem: Problem, u, y_start, smoothing, observations: Observations):
    """The model's signals (groups, signals, samples) at the times of `observations` (its
    values are not used): one beat per group from its steady state `y_start` (groups x
    states,) at the parameters and shifts of `u`."""
    model, _, _, _ = problem._groups(u, y_start, observations, smoothing, steady=False)
    return model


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
    tag = "".join("n" if a is None else str(a) for a in axes)  # STARTS: n00nn

    def compiled(fn, name):
        return cached_jit(eqx.filter_vmap(fn, in_axes=tuple(axes)), name=f"{name}-{tag}",
                          filter=True, packages=("identification",))  # fmt: skip

    return Batched(
        residuals=compiled(_residuals, "residuals"),
        jacobian=compiled(_residuals_and_jacobian, "residuals_and_jacobian"),
    )


def check_fitted_names(names: Sequence[str]) -> None:
    """ValueError for an unknown parameter name or one named twice."""
    check_names(dict.fromkeys(names))
    if len(set(names)) != len(names):
        raise ValueError(f"fit: a parameter is named twice in {', '.join(names)}")


MIN_RATE = {"mmHg": 40.0, "ml/s": 40.0, "cm/s": 40.0, "ml": 40.0, "cm^2": 20.0}
"""Slowest sampling [Hz] a fitted signal may have, by unit. The fastest valve events of the
model last ~50 ms (isovolumic contraction, mitral closure to aortic opening, at 60-80
beats/min) and need two samples inside: 40 Hz for pressures, flows, velocities and volumes;
the aperture opens over ~130 ms (t_mv_open to t_A_max): 20 Hz for an area (3-D echo gives
20-50 frames/s)."""


def check_sampling(path: str, name: str, t: np.ndarray, x: np.ndarray, heart_rate=None) -> None:
    """ValueError when signal `name` (times `t` [s], values `x`, NaN missing) is sampled
    more slowly than `MIN_RATE` of its unit: too coarse to resolve the valve events."""
    from cvsjax.model.equations import SIGNAL_UNITS

    need = MIN_RATE.get(SIGNAL_UNITS[name])
    tt = np.asarray(t)[np.isfinite(x)]
    if need is None or tt.size < 2:
        return
    rate = 1.0 / float(np.median(np.diff(tt)))
    if rate < need * (1 - 1e-6):
        per_beat = f" ({60.0 * rate / heart_rate:.0f} samples per beat at {heart_rate:g} " \
                   "beats/min)" if heart_rate else ""  # fmt: skip
        raise ValueError(
            f"fit: {path}: '{name}' is sampled at {rate:.3g} Hz{per_beat}, too coarse to "
            f"resolve the valve events (~50 ms); expected at least {need:g} Hz for a "
            f"{SIGNAL_UNITS[name]} signal"
        )


def check_model_signals(path: str, names: Sequence[str], params: Parameters) -> None:
    """ValueError for a data signal that the model's configuration does not have (P_la
    without active atria, A_av without an aperture aortic valve), naming the option."""
    from cvsjax.model.equations import signal_names

    have = signal_names(params)
    for name in names:
        if name in have:
            continue
        group = group_providing(name)
        if group is not None:
            need = group.choose
        else:
            valve = name.split("_")[-1]
            need = f"the aperture law on that valve (--set {VALVE_OPTIONS[valve]}=aperture)"
        raise ValueError(f"fit: {path}: signal '{name}' needs {need}; this model has "
                         f"{', '.join(have)}")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Setup:
    """One dataset made ready to fit."""

    problem: Problem
    """Its base: the parameters given, with the sidecar's HR unless HR is fitted."""
    observations: Observations
    start: dict[str, float]
    """Start values [each parameter's unit]."""
    u0: np.ndarray
    """The start in u, the shifts (0) last where fitted."""
    y0: np.ndarray
    """The cold start of the steady states [state units] (`initial_state` of the base, per
    group)."""
    stated_noise: dict[str, float] = dataclasses.field(default_factory=dict)
    """Signal -> the noise std the data stated [model unit] (sidecar or manifest), for the
    misfit check."""
    recording: object = None
    """What was found in a recording (`identification.fitting.recording.Arrangement`), or None."""


def unknowns_at_start(problem: Problem, start: Mapping) -> np.ndarray:
    """The start in u of `problem`'s unknowns: the fitted parameters' `start` values
    through its transform, then 0 for the rest of `problem.labels` (shifts, a chain's
    run-in and start volumes)."""
    theta = [start[n] for n in problem.names]
    return np.concatenate(
        [problem.transform.to_u(theta), np.zeros(len(problem.labels) - len(theta))]
    )


def check_start(names, params: Parameters, start, bounds, caller: str, context: str = ""):
    """Checked `names`, start values (name -> value) and their `Transform`."""
    names = tuple(names)
    check_fitted_names(names)
    for n in start or {}:
        if n not in names:
            raise ValueError(f"{caller}: start value for {n!r}{context}, which is not fitted "
                             f"({', '.join(names)})")  # fmt: skip
    start = {**{n: float(getattr(params, n)) for n in names}, **(start or {})}
    return names, start, Transform.for_names(names, bounds)


def fittable_scalars(params: Parameters) -> tuple[str, ...]:
    """The scalar observations a fit of `params`' configuration can use: `SCALAR_FITTABLE`,
    and the differentiable metrics the configuration adds (the atria's LA volumes and
    pressures, the regurgitant volumes of aperture valves; `waveform_metric_names`)."""
    extra = tuple(n for n in waveform_metric_names(params) if n not in WAVEFORM_METRICS)
    return SCALAR_FITTABLE + extra


def fitted_scalars(observed: Mapping, path: str, caller: str, params: Parameters):
    """The scalar observations of `observed` that are fitted (all but HR); ValueError for
    one the configuration has not, or one without a derivative."""
    fittable = fittable_scalars(params)
    scalars = tuple(n for n in observed if n != "HR")
    for n in scalars:
        if n in fittable:
            continue
        group = group_providing(n)
        if group is not None and group is not chambers_of(params):
            raise ValueError(
                f"{caller}: scalar observation {n!r} of {path} needs the model with "
                f"{group.choose} (docs/model.md section 11)"
            )
        raise ValueError(
            f"{caller}: scalar observation {n!r} of {path} cannot be fitted (no "
            f"derivative); fittable: {', '.join(fittable)}"
        )
    return scalars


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
    """Check a fit of `names` to `data` (a record on one time axis, simulated at its
    sidecar's HR) and build its `Setup` (arguments as in `fit`). Errors start with
    `caller`; `context` (e.g. " (a.csv)") follows the name of a start value that is not
    fitted."""
    names, start, transform = check_start(names, params, start, bounds, caller, context)
    if "HR" not in names and "HR" in data.scalars:
        params = with_values(params, HR=float(data.scalars["HR"]))
    scalars = fitted_scalars(data.scalars, data.path, caller, params)
    if not data.names and not scalars:
        raise ValueError(f"{caller}: {data.path} has neither signals nor scalar observations")
    check_model_signals(data.path, data.names, params)
    for s in data.names:
        check_sampling(data.path, s, data.t, data.signals[s], float(params.HR))
    fit_shift = fit_shift and bool(data.names)
    problem = Problem(params, names, data.names, transform, fit_shift, scalars, tol,
                      solver=resolve(solver, "smooth"))  # fmt: skip
    u0 = unknowns_at_start(problem, start)
    observations = observations_of(data, scalars, scalar_sigma, float(params.HR))
    return Setup(
        problem=problem, observations=observations, start=start, u0=u0,
        y0=np.asarray(initial_state(params)), stated_noise=dict(data.noise),
    )  # fmt: skip


__all__ = [
    "DEFAULT_BOUNDS", "SHIFT", "RUN_IN", "SCALAR_GRID", "SCALAR_FITTABLE", "SCALAR_REL_SIGMA",
    "Transform",
    "Observations", "sigmas_of", "observations_of", "scalar_observations", "Problem",
    "ChainPlan", "project_off", "curves", "BatchAxes", "STARTS", "PATIENTS", "Batched", "batched",
    "check_fitted_names", "MIN_RATE", "check_sampling", "Setup", "check_start",
    "unknowns_at_start", "fitted_scalars", "fittable_scalars", "prepare",
]  # fmt: skip
