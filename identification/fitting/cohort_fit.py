"""Cohort fitting: the same parameters fitted to many patients' datasets at once.

`fit_cohort` runs fit's Levenberg-Marquardt loop (`identification.fitting.levenberg_marquardt`) with
the batch axis over patients instead of starts (`identification.fitting.problem.PATIENTS`): each
patient has its own data arrays and its own base parameters (the heart rate of its
sidecar, `data.scalars["HR"]`), so each iteration is one vmapped call of the residuals
and, for the patients whose trial was accepted, one of their Jacobian. Datasets of
different lengths are padded to the longest with samples of infinite sigma, whose
residuals and Jacobian rows are exactly 0, so one compilation serves the cohort. Each
patient gets a `FitResult` (Gauss-Newton uncertainty of its own samples) and a status
(`STATUSES`: the result of `identification.fitting.results.classify`, as a `fit`'s):

- "converged": the LM convergence test passed;
- "max_iter": still iterating after `max_iter` iterations;
- "failed": the steady state at the start failed, every trial step failed (no periodic
  steady state or non-finite residuals), or every trial step was rejected until the
  damping reached its cap (1e12). `CohortFit.details` says which;
- "misfit": converged, with residuals far above the patient's stated noise
  (`identification.fitting.results.misfit`).

A failing patient never takes the others down: the patients are separate lanes of every
vmapped call and separate rows of the host's LM algebra, and a finished patient is not
computed again (its lane copies an active patient's inputs and its outputs are discarded).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import Counter
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from cvsjax.files import atomic_write
from cvsjax.io.data import Dataset
from cvsjax.io.patient import Patient
from cvsjax.model.parameters import Parameters
from cvsjax.model.smoothing import Smoothing
from cvsjax.solve.solver import Solver

from .fit import FitResult, recording_report
from .levenberg_marquardt import run_levenberg_marquardt
from .problem import PATIENTS, Setup, check_fitted_names, prepare
from .recording import prepare_recording
from .results import FIT_OUTCOMES, misfit
from .uncertainty import Estimates, gauss_newton, residual_structure, signal_ranges

STATUSES = FIT_OUTCOMES
"""A patient's status: "converged", "max_iter" or "failed" (a `FitResult.result`)."""


@dataclasses.dataclass
class CohortFit:
    """Per patient (in the order of the datasets): its `FitResult`, status and detail."""

    names: tuple[str, ...]
    patients: tuple[str, ...]
    results: list[FitResult]
    statuses: list[str]
    details: list[str]
    iterations: int
    seconds: float

    def __len__(self) -> int:
        return len(self.results)

    def table(self) -> pd.DataFrame:
        """One row per patient: `patient` (the dataset's path), `status`, `converged`,
        `iterations`, then per fitted parameter (and `shift` [s]) its estimate (column
        named as the parameter, in its `cvsjax.UNITS` unit), `_stderr`, `_ci95_low`,
        `_ci95_high`, then `rms_SIGNAL` (model units) and `detail`."""
        rows = []
        for patient, res, status, detail in zip(
            self.patients, self.results, self.statuses, self.details
        ):
            row = {"patient": patient, "status": status, "converged": res.converged,
                   "iterations": res.iterations}  # fmt: skip
            for n in res.estimates:
                row[n] = res.estimates[n]
                row[f"{n}_stderr"] = res.stderr[n]
                row[f"{n}_ci95_low"], row[f"{n}_ci95_high"] = res.ci95[n]
            row.update({f"rms_{s}": v for s, v in res.rms.items()})
            row["detail"] = detail
            rows.append(row)
        return pd.DataFrame(rows)

    def save_csv(self, path) -> None:
        """`table()` as CSV, written atomically."""
        table = self.table()
        atomic_write(path, lambda tmp: table.to_csv(tmp, index=False))

    def summary(self) -> str:
        counts = Counter(self.statuses)
        lines = [f"{len(self)} patients, {self.iterations} iterations, {self.seconds:.1f} s: "
                 + ", ".join(f"{s} {counts[s]}" for s in STATUSES)]  # fmt: skip
        for patient, res, status in zip(self.patients, self.results, self.statuses):
            est = ", ".join(f"{n} {v:.5g}" for n, v in res.estimates.items())
            lines.append(f"  {patient}: {status} after {res.iterations} iterations; {est}")
        return "\n".join(lines)


def _per_patient(value, n: int, what: str, kind) -> list:
    """`value` for every patient: one shared value, or a sequence of `n`."""
    if value is None or isinstance(value, kind):
        return [value] * n
    values = list(value)
    if len(values) != n:
        raise ValueError(f"fit_cohort: {len(values)} {what} for {n} datasets")
    return values


def _odd_one(datasets, key, what: str):
    """ValueError naming the first dataset whose `key` differs from the cohort's usual one."""
    keys = [key(d) for d in datasets]
    usual = Counter(keys).most_common(1)[0][0]
    if keys.count(usual) == 1:
        usual = keys[0]  # no majority: the first dataset sets the rule
    for d, k in zip(datasets, keys):
        if k != usual:
            ref = datasets[keys.index(usual)]
            raise ValueError(
                f"fit_cohort: {d.path} has {what} {', '.join(sorted(k)) or 'none'}; the "
                f"cohort's (e.g. {ref.path}) are {', '.join(sorted(usual)) or 'none'}"
            )


def _ordered(data: Dataset, signals) -> Dataset:
    if data.names == tuple(signals):
        return data
    return dataclasses.replace(
        data,
        signals={s: data.signals[s] for s in signals},
        units={s: data.units[s] for s in signals if s in data.units},
    )


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def _record_patients(history, progress, it, losses, done):
    """Append the patients' losses to `history`; print a progress line."""
    history.append(np.array(losses, float))
    if progress:
        finite = np.isfinite(losses)
        sys.stderr.write(
            f"  iteration {it:3d}  loss {float(np.sum(losses[finite])):.6e} (sum over "
            f"{int(finite.sum())} patients)  done {int(np.sum(done))}/{len(done)}\n"
        )
        sys.stderr.flush()


def _record_key(record) -> frozenset:
    """What a cohort's records must share: their signals (a recording's as source:signal)."""
    if isinstance(record, Patient):
        return frozenset(f"{src.name}:{n}" for src in record.sources for n in src.data.names)
    return frozenset(record.names)


def _scalar_key(record) -> frozenset:
    return frozenset(k for k in record.scalars if k != "HR")


def _prepare_all(records, params_list, starts, names, beats, options) -> list[Setup]:
    """Each record's `Setup` (`prepare`, or `prepare_recording` for a `Patient`), padded to
    the cohort's common shapes: samples, baseline columns and, chained, beats and slots."""
    setups = []
    for d, p, s in zip(records, params_list, starts):
        differ = {k: (v, params_list[0].options[k]) for k, v in p.options.items()
                  if v != params_list[0].options[k]}  # fmt: skip
        if differ:
            said = ", ".join(f"{k} = {a!r} (theirs {b!r})" for k, (a, b) in differ.items())
            raise ValueError(
                f"fit_cohort: the parameters of {d.path} have {said} against those of "
                f"{records[0].path}; one compiled model serves the cohort, so every patient's "
                "options must match"
            )
        if isinstance(d, Patient):
            setup = prepare_recording(d, p, names, beats=beats, start=s, **options)
            groups = setup.observations.heart_rates.size
            if setup.problem.chain is None and groups > 1:
                raise ValueError(
                    f"fit_cohort: {d.path} is arranged as beats = "
                    f"'{setup.recording.mode}' ({groups} groups of beats); a cohort of "
                    "recordings is fitted chained (beats = 'chain') or as one record"
                )  # fmt: skip
        else:
            setup = prepare(d, p, names, start=s, caller="fit_cohort", context=f" ({d.path})",
                            **options)  # fmt: skip
        setups.append(setup)
    first = setups[0].problem
    for d, x in zip(records, setups):
        own = x.problem
        if (own.labels, own.rows, own.chain is None) != (first.labels, first.rows,
                                                         first.chain is None):  # fmt: skip
            raise ValueError(
                f"fit_cohort: {d.path} is fitted as {_describe(x)}; {records[0].path} as "
                f"{_describe(setups[0])} (one compiled model serves the cohort)"
            )
    n = max(x.observations.samples for x in setups)
    columns = max(np.asarray(x.observations.baseline).shape[-1] for x in setups)
    plans = [x.problem.chain for x in setups]
    if plans[0] is not None:
        beats_n = max(q.rr.size for q in plans)
        slots = max(q.index.shape[-1] for q in plans)
        plans = [q.padded(beats_n, slots) for q in plans]
    return [
        dataclasses.replace(
            x,
            problem=dataclasses.replace(x.problem, chain=q),
            observations=x.observations.padded(n, columns),
        )  # fmt: skip
        for x, q in zip(setups, plans)
    ]


def _describe(setup: Setup) -> str:
    mode = setup.recording.mode if setup.recording is not None else "one record"
    return f"{mode} with unknowns {', '.join(setup.problem.labels)}"


def fit_cohort(
    records: Sequence[Dataset | Patient],
    params: Parameters | Sequence[Parameters],
    names: Sequence[str],
    *,
    start: Mapping | Sequence[Mapping] | None = None,
    max_iter: int = 60,
    rtol: float = 1e-7,
    bounds: dict | None = None,
    fit_shift: bool = True,
    smoothing: Smoothing | None = None,
    continuation: Sequence[float] = (),
    scalar_sigma: dict | None = None,
    progress: bool = True,
    tol: float = 1e-6,
    solver: Solver | None = None,
    beats: str | None = None,
) -> CohortFit:
    """Fit `names` (flat parameter names) to every patient's record at once, each patient
    alone in its result (as `identification.fitting.fit.fit` with optimizer "lm" and one start
    would fit it), all in one vmapped computation per iteration.

    **Arguments:**
    - `records`: one per patient, all `Dataset`s (one record on one time axis) or all
      `cvsjax.io.patient.Patient`s (recordings, `identification.fitting.recording`), with the same
      signals (a recording's: the same sources and signals) and the same scalar
      observations; of any lengths and, recordings, any number of beats. A Dataset's sidecar
      HR (unless HR is fitted) sets that patient's heart rate.
    - `params`: the base parameters, shared or one per patient (with the same
      `Parameters.options`).
    - `start`: start values (name -> value), shared or one mapping per patient; default
      the values in `params`.
    - `beats`: how the recordings' beats are fitted, as `fit`'s: "auto" (default, or each
      manifest's), "chain" or "record"; every patient must come out the same.
    - `max_iter`, `rtol`, `bounds`, `fit_shift`, `smoothing`, `continuation`,
      `scalar_sigma`, `tol`, `solver`: as in `fit`. With `continuation`, a patient failed in
      one stage is tried again in the next from where it stopped.
    - `progress`: print a line per iteration to stderr.

    **Returns:** a `CohortFit` (`results`, `statuses`, `details`, `table()`, `save_csv`); a
    recording's `FitResult` has its `recording` report and residual `structure`, as `fit`'s.
    Raises ValueError naming the record whose signals, scalars or arrangement differ from
    the others'.
    """
    records = list(records)
    if not records:
        raise ValueError("fit_cohort: no datasets")
    recordings = isinstance(records[0], Patient)
    for d in records:
        if not isinstance(d, Patient if recordings else Dataset):
            raise ValueError(
                f"fit_cohort: expected all Datasets (cvsjax.io.data.load_csv) or all Patients "
                f"(cvsjax.io.patient.load_patient), got {type(records[0]).__name__} and {d!r}"
            )
    if beats is not None and not recordings:
        raise ValueError(f"fit_cohort: beats = {beats!r} needs Patients (a Dataset is one "
                         "record)")  # fmt: skip
    n_patients = len(records)
    names = tuple(names)
    check_fitted_names(names)
    _odd_one(records, _record_key, "signals")
    _odd_one(records, _scalar_key, "scalars")
    if not recordings:
        records = [_ordered(d, records[0].names) for d in records]
    params_list = _per_patient(params, n_patients, "parameter sets", Parameters)
    starts = _per_patient(start, n_patients, "start mappings", Mapping)
    options = dict(bounds=bounds, fit_shift=fit_shift, scalar_sigma=scalar_sigma, tol=tol,
                   solver=solver)  # fmt: skip
    setups = _prepare_all(records, params_list, starts, names, beats, options)
    smoothing = Smoothing.or_default(smoothing)
    problem = _stack([x.problem for x in setups])  # one base (and HR) per patient
    us = np.array([x.u0 for x in setups])
    t0 = time.perf_counter()
    observations = _stack([x.observations for x in setups])
    ys = jnp.stack([jnp.asarray(x.y0) for x in setups])
    history: list[np.ndarray] = []
    per_history = [[] for _ in records]
    iterations = np.zeros(n_patients, int)
    it = 0
    for factor in (*continuation, None):
        sm = smoothing if factor is None else smoothing.scaled(factor)
        first = len(history)
        run = run_levenberg_marquardt(
            problem, us, ys, observations, sm, max_iter=max_iter, rtol=rtol, progress=progress,
            history=history, it0=it, axes=PATIENTS, record=_record_patients,
        )  # fmt: skip
        us, ys, it, info = run.us, run.ys, run.iterations, run.info
        iterations += info.iterations
        for i, h in enumerate(per_history):
            h.extend(float(x[i]) for x in history[first : first + info.iterations[i]])
    found = [info.outcome(i, max_iter) for i in range(n_patients)]
    r, jac, y_final = info.r, info.jac, np.asarray(ys)  # at the estimates, `smoothing`
    seconds = time.perf_counter() - t0
    results = []
    for i, d in enumerate(records):
        own, own_obs = setups[i].problem, setups[i].observations
        r_i, jac_i = r[i], jac[i]  # its padding: rows of 0, outside its degrees of freedom
        structure = recording = None
        if np.isfinite(r_i).all() and np.isfinite(jac_i).all():
            est = gauss_newton(own, us[i], r_i, jac_i, own_obs)
            structure = residual_structure(own, r_i, own_obs)
            found[i] = misfit(found[i], est.rms, setups[i].stated_noise,
                              signal_ranges(own, own_obs), structure)  # fmt: skip
            if setups[i].recording is not None:
                recording = recording_report(setups[i].recording, own, us[i], y_final[i], r_i,
                                             est, smoothing, own_obs)  # fmt: skip
        else:  # the first steady state failed: the start's values; nothing else is known
            est = Estimates.unknown(own, us[i])
        results.append(FitResult(
            names=names, **vars(est), result=found[i].result, detail=found[i].detail,
            iterations=int(iterations[i]), seconds=seconds, loss_history=per_history[i],
            optimizer="lm", start=setups[i].start, starts=1, best_start=0,
            params=own.params_at(us[i]), data=d, y_start=y_final[i], problem=own, u=us[i],
            recording=recording, arrangement=setups[i].recording, structure=structure,
            smoothing=smoothing,
        ))  # fmt: skip
    return CohortFit(
        names=names, patients=tuple(d.path for d in records), results=results,
        statuses=[o.result for o in found], details=[o.detail for o in found], iterations=it,
        seconds=seconds,
    )  # fmt: skip


__all__ = ["STATUSES", "CohortFit", "fit_cohort"]
