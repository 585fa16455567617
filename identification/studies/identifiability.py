"""Which parameters can a set of measurements determine? Fisher information and profiles.

Local (Fisher) analysis at a parameter point theta: noise-free synthetic curves of the
model at theta (`identification.studies.synthetic.synthesize`), each signal with the noise std
sigma = `noise` x its range (the sigma `identification.fitting.fit` uses for a sidecar's noise),
each scalar observation with sigma = `SCALAR_REL_SIGMA` x its value (fit's default).
The residuals r = (model - data) / sigma are those of `identification.fitting.problem.Problem` (no
time shift), and

    J = dr / d ln(theta)        (dimensionless: residuals per relative change)
    F = J^T J                   Fisher information of ln(theta) under Gaussian noise
    C = F^-1                    Cramer-Rao covariance of ln(theta)

so sqrt(C_ii) is the relative standard error stderr(theta_i) / theta_i (to first order)
that a fit of data with that noise would report. Along an eigenvector v of F with
eigenvalue lambda, the log-combination v . ln(theta) has standard error 1 / sqrt(lambda).

Verdicts, per parameter (thresholds are arguments; defaults below):
- "identifiable": relative standard error <= `REL_STDERR_MAX` (a correlation above
  `CORRELATION_MAX` with another parameter is noted, but does not change the verdict).
- "correlated": not identifiable on its own, but it and one or more partners lie along a
  single poorly determined direction: the data fix every combination of the group but
  one. For two parameters the identifiable combination is named, e.g. "dc/Amax".
- "not identifiable": the parameter alone is poorly determined (the signals hardly depend
  on it), or its group of partners has more poorly determined directions than one.
A poorly determined ("weak") direction is an eigenvector of F with 1 / sqrt(lambda) >
`REL_STDERR_MAX`; a parameter takes part in it when |v_i| / sqrt(lambda) > `REL_STDERR_MAX`
(that direction alone leaves it uncertain beyond the threshold). Parameters taking part in
the same weak directions form a group (connected components).

The numerical rank counts eigenvalues of F above `RANK_RTOL` x the largest. The
sensitivities come from an integrator at relative tolerance 1e-6 and a steady state
converged to `STEADY_TOL`, so singular values of J below ~3e-5 of the largest (F: 1e-9)
cannot be told from 0: a structural non-identifiability (the model depends on a
combination only) shows up as a rank deficit, a practical one (the data are too noisy
or too short) as a large standard error.

Profile likelihood (`profile_likelihood`): for each fixed value of one parameter, a refit
of the others with `fit.fit`; 2 (loss - min loss) against the chi-square (1 dof) 95 %
quantile 3.84 gives a likelihood-ratio interval, open on a side the profile never leaves.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from cvsjax.files import atomic_write_text, finite_or_none
from cvsjax.io.data import Dataset
from cvsjax.io.patient import Patient
from cvsjax.model.chambers import chambers_of
from cvsjax.model.equations import SIGNAL_UNITS
from cvsjax.model.parameters import UNITS, Parameters, initial_state, with_values
from cvsjax.model.smoothing import Smoothing
from cvsjax.solve.solver import Solver, resolve
from identification.fitting.fit import fit
from identification.fitting.problem import (
    SCALAR_REL_SIGMA,
    STARTS,
    Observations,
    Problem,
    Transform,
    batched,
    check_fitted_names,
    fittable_scalars,
    observations_of,
)
from identification.fitting.recording import prepare_recording
from identification.studies.synthetic import synthesize

REL_STDERR_MAX = 1.0
"""A parameter whose relative standard error exceeds this (100 %) is not identifiable."""
CORRELATION_MAX = 0.95
"""|correlation| above this is reported as a strong correlation."""
RANK_RTOL = 1e-9
"""Eigenvalues of F below this times the largest count as 0 (numerical rank)."""
STEADY_TOL = 3e-8
"""Steady-state tolerance (relative change per beat) of the analysis: tighter than a fit's
1e-6 so that the sensitivities (and finite differences of the residuals) are accurate;
integrator noise puts a floor of ~5e-9 under it."""
MAX_BEATS = 60
"""Beats allowed for the analysis's steady state."""
CHI2_95 = 3.841458820694124
"""chi-square quantile, 1 degree of freedom, 95 %: the profile-likelihood threshold."""
LOADING_MIN = 0.05
"""Components of a weak direction below this are left out of its description."""


@dataclasses.dataclass
class Identifiability:
    """Local identifiability of `names` from `signals` and `scalars` at `theta`.

    Units: `theta` and `stderr` in each parameter's unit (`cvsjax.UNITS`); `fisher`,
    `eigenvalues`, `rel_stderr` (stderr / theta) and `correlation` are dimensionless (log
    parameters). `singular_values` are F's (= its eigenvalues, F being symmetric positive
    semi-definite), largest first; `condition_number` = largest / smallest (inf if 0).
    `verdicts`: name -> sentence starting with the kind; `kinds`: name -> "identifiable",
    "correlated" or "not identifiable". `null_combinations`: the weak directions, each a
    dict with `eigenvalue`, `stderr` (of the log-combination), `structural` (below the rank
    tolerance), `direction` (name -> component, unit vector in ln theta), `parameters`
    (those taking part), `identifiable` (for a pair: the combination the data fix, e.g.
    "dc/Amax", else None) and `description`.
    """

    names: tuple[str, ...]
    theta: dict[str, float]
    signals: tuple[str, ...]
    scalars: tuple[str, ...]
    noise: float | None
    fisher: np.ndarray
    singular_values: np.ndarray
    rank: int
    condition_number: float
    rel_stderr: dict[str, float]
    stderr: dict[str, float]
    correlation: np.ndarray
    verdicts: dict[str, str]
    kinds: dict[str, str]
    null_combinations: list[dict]
    thresholds: dict[str, float]

    def to_dict(self) -> dict:
        out = {
            "names": list(self.names),
            "signals": list(self.signals),
            "scalars": list(self.scalars),
            "noise": self.noise,
            "theta": self.theta,
            "units": {n: UNITS.get(n) for n in self.names},
            "rank": self.rank,
            "n_parameters": len(self.names),
            "condition_number": float(self.condition_number),
            "singular_values": [float(x) for x in self.singular_values],
            "rel_stderr": self.rel_stderr,
            "stderr": self.stderr,
            "verdicts": self.verdicts,
            "kinds": self.kinds,
            "null_combinations": self.null_combinations,
            "correlation": {
                a: {b: float(self.correlation[i, j]) for j, b in enumerate(self.names)}
                for i, a in enumerate(self.names)
            },
            "fisher": self.fisher.tolist(),
            "thresholds": self.thresholds,
        }
        return finite_or_none(out)

    def summary(self) -> str:
        head = f"{'parameter':>10} {'value':>11} {'rel stderr':>11}   verdict"
        lines = [
            f"identifiability of {', '.join(self.names)} from "
            f"{', '.join(self.signals + self.scalars)}: rank {self.rank} of {len(self.names)}, "
            f"condition number {self.condition_number:.3g}",
            head,
        ]
        for n in self.names:
            lines.append(
                f"{n:>10} {self.theta[n]:11.5g} {self.rel_stderr[n]:11.3g}   {self.verdicts[n]}"
            )
        return "\n".join(lines)


def assess(
    fisher,
    names: Sequence[str],
    *,
    theta: dict | None = None,
    signals: Sequence[str] = (),
    scalars: Sequence[str] = (),
    noise: float | None = None,
    rel_stderr_max: float = REL_STDERR_MAX,
    correlation_max: float = CORRELATION_MAX,
    rank_rtol: float = RANK_RTOL,
) -> Identifiability:
    """Rank, condition number, standard errors, correlations and verdicts of a Fisher
    matrix `fisher` (k x k) of ln(theta) for parameters `names` (see the module's text
    for the rules). `theta` (name -> value) only converts relative to absolute errors."""
    names = tuple(names)
    f = np.asarray(fisher, float)
    k = len(names)
    if f.shape != (k, k):
        raise ValueError(f"identifiability: Fisher matrix of shape {f.shape} for {k} parameters")
    f = 0.5 * (f + f.T)
    lam, vec = np.linalg.eigh(f)
    lam, vec = lam[::-1], vec[:, ::-1]  # largest first
    for j in range(k):  # a sign convention: largest component positive
        if vec[np.argmax(np.abs(vec[:, j])), j] < 0:
            vec[:, j] = -vec[:, j]
    top = max(float(lam[0]), 0.0) if k else 0.0
    lam = np.maximum(lam, 0.0)
    rank = int(np.sum(lam > rank_rtol * top)) if top > 0 else 0
    cond = float(lam[0] / lam[-1]) if k and lam[-1] > 0 else math.inf
    # covariance with the eigenvalues floored at round-off of F, so that a direction F
    # does not see gets a huge (not a zero or infinite) variance and correlations exist
    floor = max(top * 1e-16, np.finfo(float).tiny)
    inv = 1.0 / np.maximum(lam, floor)
    cov = (vec * inv) @ vec.T
    se = np.sqrt(np.diag(cov))
    corr = cov / np.outer(se, se)
    np.fill_diagonal(corr, 1.0)
    theta = {n: float("nan") for n in names} if theta is None else dict(theta)

    # weak directions and the parameters taking part in each
    weak = [j for j in range(k) if inv[j] > rel_stderr_max**2]
    part = {j: [i for i in range(k) if abs(vec[i, j]) * math.sqrt(inv[j]) > rel_stderr_max]
            for j in weak}  # fmt: skip
    poor = [i for i in range(k) if se[i] > rel_stderr_max]
    for j in weak:  # a weak direction belongs at least to its largest poorly determined loader
        main = int(np.argmax(np.abs(vec[:, j])))
        if main in poor and main not in part[j]:
            part[j].append(main)
    for i in poor:  # uncertain through several directions, beyond the threshold in none
        if not any(i in p for p in part.values()):
            part[max(weak, key=lambda j: vec[i, j] ** 2 * inv[j])].append(i)
    group = {i: {i} for i in poor}
    for members in part.values():  # union of the parameters of each weak direction
        merged = set().union(*(group.get(i, {i}) for i in members))
        for i in merged:
            group[i] = merged

    combinations = []
    for j in weak:
        part[j] = members = sorted(part[j])
        direction = {names[i]: float(vec[i, j]) for i in range(k)}
        pair = _pair_combination(names, vec[:, j], members) if len(members) == 2 else None
        combinations.append({
            "eigenvalue": float(lam[j]),
            "stderr": float(math.sqrt(inv[j])),
            "structural": bool(lam[j] <= rank_rtol * top),
            "direction": direction,
            "parameters": [names[i] for i in members],
            "identifiable": pair,
            "description": _describe(names, vec[:, j], members, pair),
        })  # fmt: skip

    verdicts, kinds = {}, {}
    for i, n in enumerate(names):
        partners = [names[m] for m in sorted(group.get(i, ())) if m != i]
        strong = [
            f"{names[m]} (r = {corr[i, m]:+.3f})"
            for m in np.argsort(-np.abs(corr[i]))
            if m != i and abs(corr[i, m]) > correlation_max
        ]
        if se[i] <= rel_stderr_max:
            kinds[n] = "identifiable"
            text = f"identifiable (relative stderr {_percent(se[i])})"
            if strong:
                text += "; correlated with " + ", ".join(strong)
        else:
            directions = [c for j, c in zip(weak, combinations) if i in part[j]]
            n_weak = sum(1 for j in weak if set(part[j]) <= group[i] and part[j])
            if partners and n_weak == 1:
                kinds[n] = "correlated"
                c = directions[0]
                text = f"correlated with {', '.join(partners)}: "
                if c["identifiable"]:
                    text += f"only {c['identifiable']} is identifiable from these signals"
                else:
                    text += f"not identifiable along {c['description']}"
            else:
                kinds[n] = "not identifiable"
                text = "not identifiable from these signals"
                if partners:
                    free = len(partners) + 1 - n_weak
                    plural = "s" if free != 1 else ""
                    text += (f" (trades off with {', '.join(partners)}: {n_weak} undetermined"
                             f" directions among {len(partners) + 1} parameters, {free}"
                             f" combination{plural} determined)")  # fmt: skip
                else:
                    text += " (they hardly depend on it)"
            text += f"; relative stderr {_percent(se[i])}"
        verdicts[n] = text
    return Identifiability(
        names=names, theta=theta, signals=tuple(signals), scalars=tuple(scalars), noise=noise,
        fisher=f, singular_values=lam, rank=rank, condition_number=cond,
        rel_stderr={n: float(se[i]) for i, n in enumerate(names)},
        stderr={n: float(se[i] * abs(theta.get(n, math.nan))) for i, n in enumerate(names)},
        correlation=corr, verdicts=verdicts, kinds=kinds, null_combinations=combinations,
        thresholds={"rel_stderr_max": rel_stderr_max, "correlation_max": correlation_max,
                    "rank_rtol": rank_rtol},
    )  # fmt: skip


def _power(name, p):
    """name^p for a positive exponent p, the exponent left out when it is ~1."""
    return name if abs(p - 1.0) < 0.05 else f"{name}^{p:.2g}"


def _pair_combination(names, v, members):
    """The combination of two parameters that a weak direction v leaves unchanged:
    b / a^(v_b / v_a) (b the later of the two in `names`), as a formula."""
    a, b = members
    p = v[b] / v[a]
    return f"{names[b]}{'/' if p > 0 else '*'}{_power(names[a], abs(p))}"


def _describe(names, v, members, pair):
    shown = [i for i in range(len(names)) if abs(v[i]) >= LOADING_MIN]
    move = " ".join(f"{names[i]}^{v[i]:+.2f}" for i in shown)
    text = f"d ln(theta) ~ ({move})"
    if pair:
        text += f": only {pair} is determined"
    return text


A_WAVE_SIGNALS = ("Q_mt", "v_mt")
"""Transmitral flow signals whose A wave `without_a_wave` leaves out."""


def a_wave_window(params) -> tuple[float, float]:
    """(start, end) [s, beat time, may wrap past T] of atrial systole: the chamber group's
    `contraction_window` (active atria: the atrial pulse's peak C - AV_delay +- 2 sigma,
    sigma = 1 / sqrt(2 B_a), MODEL.md 11.3's a-wave window). ValueError if the model's
    atria do not contract."""
    group = chambers_of(params)
    window = group.contraction_window(params)
    if window is None:
        raise ValueError(f"identifiability: without_a_wave needs atria that contract (active "
                         f"atria: atria = 'active', e.g. --set atria=active); this model has "
                         f"{group.description}: there is no A wave")  # fmt: skip
    return window


@dataclasses.dataclass
class Sensitivity:
    """Weighted residual sensitivities at `theta`: `jacobian` observation -> (samples, k)
    array of dr / d ln(theta) (signals: one row per sample; scalars: one row), with r in
    units of `sigma` (observation -> sigma in its model unit). `data`: the noise-free
    synthetic dataset (noise std in its sidecar, scalars with HR), fit-ready. `problem`,
    `u`, `y_guess` (the steady state), `observations` and `smoothing` evaluate the same
    residuals: `problem.residuals(u, y_guess, observations, smoothing)`."""

    names: tuple[str, ...]
    theta: dict[str, float]
    signals: tuple[str, ...]
    scalars: tuple[str, ...]
    noise: float
    jacobian: dict[str, np.ndarray]
    sigma: dict[str, float]
    data: Dataset = dataclasses.field(repr=False)
    problem: Problem = dataclasses.field(repr=False)
    u: np.ndarray = dataclasses.field(repr=False)
    y_guess: np.ndarray = dataclasses.field(repr=False)
    observations: Observations = dataclasses.field(repr=False)
    smoothing: Smoothing = dataclasses.field(repr=False)

    def _observed(self, observed):
        observed = self.signals + self.scalars if observed is None else tuple(observed)
        for s in observed:
            if s not in self.jacobian:
                raise ValueError(
                    f"identifiability: {s!r} was not among the observations analysed "
                    f"({', '.join(self.jacobian)})"
                )
        return observed

    def rows(self, signal: str, without_a_wave: bool = False) -> np.ndarray:
        """The Jacobian rows of `signal`; `without_a_wave`: a flow's or velocity's samples
        inside `a_wave_window` left out (the Doppler A wave not measured)."""
        jac = self.jacobian[signal]
        if not without_a_wave or signal not in A_WAVE_SIGNALS:
            return jac
        lo, hi = a_wave_window(self.problem.base)
        tau = np.mod(np.asarray(self.data.t) - lo, float(self.problem.base.period))
        return jac[tau > hi - lo]

    def fisher(self, observed: Sequence[str] | None = None, without_a_wave: bool = False):
        """F = J^T J over `observed` (default: all) [dimensionless, ln theta], the A wave's
        samples left out if `without_a_wave` (`rows`)."""
        k = len(self.names)
        f = np.zeros((k, k))
        for s in self._observed(observed):
            jac = self.rows(s, without_a_wave)
            f += jac.T @ jac
        return f

    def identifiability(
        self, observed: Sequence[str] | None = None, without_a_wave: bool = False, **thresholds
    ):
        """`assess` of the Fisher matrix of a subset `observed` of the observations (the A
        wave's samples left out if `without_a_wave`)."""
        observed = self._observed(observed)
        return assess(
            self.fisher(observed, without_a_wave), self.names, theta=self.theta,
            signals=tuple(s for s in observed if s in self.signals),
            scalars=tuple(s for s in observed if s in self.scalars), noise=self.noise,
            **thresholds,
        )  # fmt: skip


def _jacobian_in_ln_theta(problem: Problem, u, y_star, observations, smoothing):
    """(r, dr / d ln(theta), (steady state, ok)) of the log-space `problem` at `u` = ln(theta),
    warm from its steady state `y_star` (1 x states). Where every value lies well inside
    the bounds of `fit`'s transforms, by the compiled Jacobian of a fit of these names and
    observations: the problem as `identification.fitting.problem.prepare` builds it (its bounded
    transforms, a time shift held at 0, its beat limit, which a converged warm start does
    not reach), the columns scaled by d u / d ln(theta) and the shift's dropped; one
    compilation then serves fits and analyses alike. Otherwise by `problem`'s own."""
    calls = batched(STARTS)
    k = len(problem.names)
    theta = np.exp(np.asarray(u, float))
    fitted = Transform.for_names(problem.names)
    lo, hi = np.asarray(fitted.lows), np.asarray(fitted.highs)
    margin = 1e-2 * (hi - lo)
    inside = ~fitted.bounded | ((theta > lo + margin) & (theta < hi - margin))
    if not inside.all():
        r, jac, aux = calls.jacobian(problem, jnp.asarray(u)[None], y_star, observations,
                                     smoothing)  # fmt: skip
        return np.asarray(r[0]), np.asarray(jac[0]), aux
    shift = bool(problem.signals)
    fit_problem = Problem(problem.base, problem.names, problem.signals, fitted, shift,
                          problem.scalars, problem.tol, solver=problem.solver)  # fmt: skip
    v = np.concatenate([fitted.to_u(theta), [0.0] if shift else []])
    r, jac, aux = calls.jacobian(fit_problem, jnp.asarray(v)[None], y_star, observations,
                                 smoothing)  # fmt: skip
    du_dln = theta / fitted.dtheta_du(v[:k])  # 1 for a log transform
    return np.asarray(r[0]), np.asarray(jac[0])[:, :k] * du_dln, aux


def observation_jacobian(
    params: Parameters,
    names: Sequence[str],
    signals: Sequence[str],
    *,
    scalars: Sequence[str] = (),
    noise: float = 0.02,
    rate: float = 500.0,
    beats: int = 1,
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    tol: float = STEADY_TOL,
) -> Sensitivity:
    """dr / d ln(theta) of `names` at `params`, for `signals` sampled at `rate` [Hz] over
    `beats` beats with sigma = `noise` x range, and `scalars` (`problem.fittable_scalars`) with
    sigma = 2 % of their value, as a `Sensitivity`: one forward-mode Jacobian (the fit's
    compiled `batched(STARTS).jacobian`, with the implicit-function-theorem steady state)
    from the steady state of one residual call. Every fitted value must be > 0 (log).
    `solver`, `tol`: the integrator and the steady-state tolerance (`STEADY_TOL`)."""
    names, signals, scalars = tuple(names), tuple(signals), tuple(scalars)
    check_fitted_names(names)
    if not names:
        raise ValueError("identifiability: no parameters to analyse")
    if not signals and not scalars:
        raise ValueError("identifiability: no signals and no scalar observations")
    fittable = fittable_scalars(params)
    for n in scalars:
        if n not in fittable:
            raise ValueError(
                f"identifiability: scalar observation {n!r} has no derivative in this "
                f"configuration; expected one of {', '.join(fittable)}"
            )
    if not noise > 0:
        raise ValueError(f"identifiability: noise = {noise}: expected > 0 (sigma = noise x range)")
    theta = {n: float(getattr(params, n)) for n in names}
    for n, x in theta.items():
        if not x > 0:
            raise ValueError(
                f"identifiability: {n} = {x} [{UNITS[n]}]: the analysis is in ln(theta); "
                "expected a positive value"
            )
    smoothing = Smoothing.or_default(smoothing)
    t, values, _ = synthesize(
        params, signals=signals, noise=0.0, rate=rate, beats=beats, smoothing=smoothing,
        solver=solver,
    )  # fmt: skip
    std = {s: noise * float(np.ptp(values[s])) for s in signals}
    for s, v in std.items():
        if not v > 0:
            raise ValueError(f"identifiability: signal {s} is constant at these parameters")
    data = Dataset(
        path="synthetic", t=t, signals=values, units={s: SIGNAL_UNITS[s] for s in signals},
        noise=std, scalars={"HR": float(params.HR)},
    )  # fmt: skip
    k = len(names)
    log = Transform(names, (math.nan,) * k, (math.nan,) * k)
    problem = Problem(params, names, signals, log, fit_shift=False, scalars=scalars, tol=tol,
                      max_beats=MAX_BEATS, solver=resolve(solver, "smooth"))  # fmt: skip
    u = np.log([theta[n] for n in names])
    n_s = len(scalars)
    observations = dataclasses.replace(  # scalars: observed 0 with sigma 1: r is the model value
        observations_of(data, ()), scalar_values=jnp.zeros(n_s), scalar_sigmas=jnp.ones(n_s)
    )
    # the steady state first by a residual call, then the Jacobian from it (as `fit` does:
    # a cold steady state inside forward mode is several times slower)
    calls = batched(STARTS)
    u1 = jnp.asarray(u)[None]
    _, (y_star, ok) = calls.residuals(
        problem, u1, initial_state(params)[None], observations, smoothing
    )
    r, jac, (y_star, ok_jac) = _jacobian_in_ln_theta(problem, u, y_star, observations, smoothing)
    ok = bool(ok[0]) and bool(ok_jac[0])
    if not (ok and np.isfinite(r).all() and np.isfinite(jac).all()):
        raise RuntimeError(
            f"identifiability: the steady state did not converge to {tol} in {MAX_BEATS} beats"
        )
    n = len(t)
    jacobian = {s: jac[i * n : (i + 1) * n] for i, s in enumerate(signals)}
    sigma = dict(std)
    model_scalars = r[len(signals) * n :]
    for i, s in enumerate(scalars):
        sig = SCALAR_REL_SIGMA * abs(float(model_scalars[i]))
        if not sig > 0:
            raise ValueError(f"identifiability: scalar {s} is 0 at these parameters (sigma 0)")
        jacobian[s] = jac[len(signals) * n + i][None] / sig
        sigma[s] = sig
        data.scalars[s] = float(model_scalars[i])
    observations = dataclasses.replace(  # the model's scalars observed, with their sigma
        observations, scalar_values=jnp.asarray([data.scalars[s] for s in scalars]),
        scalar_sigmas=jnp.asarray([sigma[s] for s in scalars]),
    )  # fmt: skip
    return Sensitivity(
        names=names, theta=theta, signals=signals, scalars=scalars, noise=float(noise),
        jacobian=jacobian, sigma=sigma, data=data, problem=problem, u=u, y_guess=y_star[0],
        observations=observations, smoothing=smoothing,
    )  # fmt: skip


def analyse(
    params: Parameters,
    names: Sequence[str],
    signals: Sequence[str],
    *,
    without_a_wave: bool = False,
    rel_stderr_max: float = REL_STDERR_MAX,
    correlation_max: float = CORRELATION_MAX,
    rank_rtol: float = RANK_RTOL,
    **options,
) -> Identifiability:
    """Local identifiability of `names` at `params` from `signals` measured as `options`
    say (`scalars`, `noise`, `rate`, `beats`, `smoothing`, `solver`, `tol` of
    `observation_jacobian`), judged by the thresholds of `assess`; `without_a_wave`: the
    transmitral flow's samples in atrial systole left out (`a_wave_window`, active atria).

    To compare several measurement sets, compute `observation_jacobian` once for all their
    signals and call its `identifiability(observed)` per set (no new Jacobian)."""
    if without_a_wave:
        a_wave_window(params)  # a clear error before the Jacobian if there is no A wave
    sens = observation_jacobian(params, names, signals, **options)
    return sens.identifiability(without_a_wave=without_a_wave, rel_stderr_max=rel_stderr_max,
                                correlation_max=correlation_max, rank_rtol=rank_rtol)  # fmt: skip


def recording_identifiability(
    patient: Patient,
    params: Parameters,
    names: Sequence[str],
    *,
    beats: str | None = None,
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    tol: float = STEADY_TOL,
    nuisance: Mapping[str, float] | None = None,
    rel_stderr_max: float = REL_STDERR_MAX,
    correlation_max: float = CORRELATION_MAX,
    rank_rtol: float = RANK_RTOL,
) -> Identifiability:
    """Local identifiability of `names` at `params` from a recording's design: its sources'
    sample times, fitted beats, stated noise and scalars, its beats arranged as `fit` would
    (`beats`, default the manifest's; a recording with beat times is chained), the model
    run at `params` (the recorded values only choose the samples, as a fit's sigmas do).
    F = J^T J of dr / d ln(theta) with the nuisance unknowns (time shifts, a fitted run-in)
    profiled out (its Schur complement; the start volumes' prior, `problem.START_SD`,
    included) and the baselines projected off, as a fit's covariance has them; `assess`'s
    verdicts. `nuisance`: values of those unknowns (label -> value, e.g. a fit's
    estimates; default 0: the stated clocks, the run-in's volumes). Every value must lie
    inside the fit's bounds."""
    names = tuple(names)
    check_fitted_names(names)
    if not names:
        raise ValueError("identifiability: no parameters to analyse")
    theta = np.array([float(getattr(params, n)) for n in names])
    setup = prepare_recording(patient, params, names, beats=beats, tol=tol, solver=solver,
                              start=dict(zip(names, theta)))  # fmt: skip
    problem, obs = setup.problem, setup.observations
    smoothing = Smoothing.or_default(smoothing)
    calls = batched(STARTS)
    u0 = np.array(setup.u0, float)
    for label, value in (nuisance or {}).items():
        if label not in problem.labels[len(names) :]:
            raise ValueError(f"identifiability: nuisance {label!r} is not an unknown of this "
                             f"recording ({', '.join(problem.labels[len(names) :])})")  # fmt: skip
        u0[problem.labels.index(label)] = float(value)
    u = jnp.asarray(u0)[None]
    _, (y_star, _) = calls.residuals(problem, u, jnp.asarray(setup.y0)[None], obs, smoothing)
    r, jac, (_, ok) = calls.jacobian(problem, u, y_star, obs, smoothing)
    r, jac = np.asarray(r[0]), np.array(jac[0])
    if not (bool(ok[0]) and np.isfinite(r).all() and np.isfinite(jac).all()):
        raise RuntimeError(f"identifiability: {patient.path}: no steady state or chain at "
                           f"these parameters (tolerance {tol})")  # fmt: skip
    k = len(names)
    jac[:, :k] *= theta / np.asarray(problem.transform.dtheta_du(u0[:k]))  # d/d ln theta
    info = jac.T @ jac
    a, b, d = info[:k, :k], info[:k, k:], info[k:, k:]
    fisher = a - b @ np.linalg.pinv(d) @ b.T if d.size else a
    return assess(fisher, names, theta=dict(zip(names, map(float, theta))),
                  signals=problem.signals, scalars=problem.scalars,
                  rel_stderr_max=rel_stderr_max, correlation_max=correlation_max,
                  rank_rtol=rank_rtol)  # fmt: skip


KIND_COLOURS = {"identifiable": "#1a9850", "correlated": "#e08214", "not identifiable": "#c51b1b"}


def plot(result: Identifiability, path) -> None:
    """PNG: the correlation matrix (heatmap, values written in) beside the relative
    standard errors (log scale, the threshold dashed), each row labelled with its verdict."""
    from matplotlib.colors import TwoSlopeNorm
    from matplotlib.transforms import blended_transform_factory

    from cvsjax.analysis.plotting import new_figure, save_figure

    names = result.names
    k = len(names)
    size = max(3.2, 0.62 * k + 1.4)
    fig, (ax, bx) = new_figure(
        1, 2, figsize=(size + 6.4, size + 1.3), gridspec_kw={"width_ratios": [size, 3.0]}
    )
    im = ax.imshow(result.correlation, cmap="RdBu_r", norm=TwoSlopeNorm(0.0, -1.0, 1.0))
    for i in range(k):
        for j in range(k):
            c = result.correlation[i, j]
            ax.text(j, i, f"{c:.2f}", ha="center", va="center", fontsize=8 if k < 9 else 6,
                    color="white" if abs(c) > 0.6 else "black")  # fmt: skip
    ax.set_xticks(range(k), names, rotation=45, ha="right")
    ax.set_yticks(range(k), names)
    for lab in ax.get_yticklabels():
        lab.set_color(KIND_COLOURS[result.kinds[lab.get_text()]])
        lab.set_fontweight("bold")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.03, label="correlation")

    se = np.array([result.rel_stderr[n] for n in names])
    y = np.arange(k)
    colours = [KIND_COLOURS[result.kinds[n]] for n in names]
    shown = np.clip(se, 1e-4, 1e8)
    bx.barh(y, shown, color=colours, height=0.6)
    bx.set_xscale("log")
    bx.set_xlim(min(1e-3, shown.min() / 3), max(10.0, shown.max() * 3))
    thr = result.thresholds["rel_stderr_max"]
    bx.axvline(thr, color="0.3", ls="--", lw=1)
    bx.text(thr, -0.55, " threshold", fontsize=7, color="0.3", va="bottom")
    bx.set_ylim(k - 0.5, -0.5)
    bx.set_yticks(y, [""] * k)
    bx.set_xlabel("relative standard error (stderr / value)")
    at_right = blended_transform_factory(bx.transAxes, bx.transData)
    for i, n in enumerate(names):
        kind = result.kinds[n]
        label = kind
        if kind == "correlated":
            c = next((c for c in result.null_combinations if n in c["parameters"]), None)
            label = f"only {c['identifiable']} identifiable" if c and c["identifiable"] else kind
        bx.text(1.03, i, f"{_percent(se[i])}\n{label}", transform=at_right, va="center",
                fontsize=8, color=colours[i])  # fmt: skip
    observed = ", ".join(result.signals + result.scalars)
    noise = f", noise {100 * result.noise:g} % of range" if result.noise else ""
    fig.suptitle(
        f"identifiability of {k} parameters from {observed}{noise}\nrank {result.rank} of {k}, "
        f"condition number {result.condition_number:.3g}",
        fontsize=10,
    )
    save_figure(fig, path)


def _percent(x):
    """A relative error as a percentage: 2 significant digits, exponent from 1000 %."""
    return f"{100 * x:.2g} %" if x < 10 else f"{100 * x:.1e} %"


def write(result: Identifiability, out_dir) -> dict:
    """Write `out_dir/identifiability.json` (`to_dict`) and `out_dir/identifiability.png`
    (`plot`), each atomically. Returns the paths written."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {
        "json": os.path.join(out_dir, "identifiability.json"),
        "png": os.path.join(out_dir, "identifiability.png"),
    }
    atomic_write_text(paths["json"], json.dumps(result.to_dict(), indent=2) + "\n")
    plot(result, paths["png"])
    return paths


def profile_likelihood(
    data: Dataset | Patient,
    params: Parameters,
    names: Sequence[str],
    profile: str,
    values: Sequence[float],
    *,
    min_loss: float | None = None,
    **fit_kwargs,
) -> dict:
    """Profile likelihood of `profile` on `data` (a `Dataset`, or a `Patient`'s recording,
    arranged as `fit` arranges it): at each of `values` [its unit], `profile`
    is fixed and `names` (without `profile`) are refitted with `fit.fit` (`fit_kwargs`
    passed on, `progress=False`), walking out from the value nearest the one in `params`
    (which starts that first fit); each later fit starts from its neighbours' estimates,
    extrapolated linearly in ln(estimate).

    loss = 0.5 sum r^2 of each fit's final point (the last entry of its loss history:
    use the Levenberg-Marquardt solvers, "lm" or "optimistix"); chi2 = 2 (loss - min),
    min = `min_loss` if given (e.g. the loss of a full fit), else the smallest loss of the
    profile. The 95 % interval is where chi2 < `CHI2_95`, its ends interpolated linearly;
    an end is None ("unbounded") where the profile stays below the threshold up to the
    last value on that side. Every fit has the same names and data, so the compiled
    functions of the first are reused.

    **Returns:** a dict with `parameter`, `unit`, `values`, `loss`, `chi2`, `threshold`,
    `min_loss`, `best` (value at the smallest loss), `interval` [low, high] (None where
    unbounded), `bounded` [low, high], `converged`, `iterations` and `estimates` (per
    value: name -> estimate, shift included when fitted).

    On noise-free data the loss is ~0 at the optimum and the solver's relative stopping
    tests may keep it iterating up to `max_iter`; a profile needs the loss only to
    ~0.01, so a small `max_iter` (e.g. 10) is enough from the extrapolated starts.
    """
    others = tuple(n for n in names if n != profile)
    check_fitted_names(others + (profile,))
    if not others:
        raise ValueError(f"profile_likelihood: no parameter besides {profile} to refit")
    values = np.sort(np.asarray(values, float))
    if values.ndim != 1 or len(values) < 2:
        raise ValueError("profile_likelihood: expected at least two values")
    fit_kwargs = {"progress": False, **fit_kwargs}
    start0 = {**{n: float(getattr(params, n)) for n in others}, **fit_kwargs.pop("start", {})}
    centre = int(np.argmin(np.abs(values - float(getattr(params, profile)))))
    order = [centre, *range(centre + 1, len(values)), *range(centre - 1, -1, -1)]
    results = [None] * len(values)
    for i in order:
        step = 1 if i > centre else -1
        start = start0 if i == centre else _extrapolate(values, results, others, i, step)
        base = with_values(params, **{profile: float(values[i])})
        results[i] = fit(data, base, others, start=start, **fit_kwargs)
    loss = np.array([r.loss_history[-1] if r.loss_history else np.nan for r in results])
    best = int(np.nanargmin(loss))
    low = float(np.nanmin(loss)) if min_loss is None else float(min(min_loss, np.nanmin(loss)))
    chi2 = 2.0 * (loss - low)
    interval = [_crossing(values, chi2, best, -1), _crossing(values, chi2, best, +1)]
    return finite_or_none({
        "parameter": profile,
        "unit": UNITS[profile],
        "fitted": list(others),
        "values": values.tolist(),
        "loss": loss.tolist(),
        "chi2": chi2.tolist(),
        "threshold": CHI2_95,
        "min_loss": low,
        "best": float(values[best]),
        "interval": interval,
        "bounded": [interval[0] is not None, interval[1] is not None],
        "converged": [bool(r.converged) for r in results],
        "iterations": [int(r.iterations) for r in results],
        "estimates": [dict(r.estimates) for r in results],
    })  # fmt: skip


def _extrapolate(values, results, names, i, step):
    """Start values at `values[i]` from the fits before it on its side (`step` away from
    the centre): linear in ln(estimate) through the last two, else the last one."""
    near, far = i - step, i - 2 * step
    last = {n: results[near].estimates[n] for n in names}
    if not 0 <= far < len(values) or results[far] is None:
        return last
    w = (values[i] - values[near]) / (values[near] - values[far])
    out = {}
    for n in names:
        a, b = last[n], results[far].estimates[n]
        out[n] = a * (a / b) ** w if a > 0 and b > 0 else a
    return out


def _crossing(values, chi2, best, side):
    """The value where chi2 first rises through the threshold going from `best` towards
    `side` (-1 lower, +1 upper), linearly interpolated; None if it never does."""
    i = best
    while 0 <= i + side < len(values):
        j = i + side
        if np.isfinite(chi2[j]) and chi2[j] >= CHI2_95:
            a, b = chi2[i], chi2[j]
            w = (CHI2_95 - a) / (b - a) if b != a else 0.0
            return float(values[i] + w * (values[j] - values[i]))
        i = j
    return None


__all__ = [
    "REL_STDERR_MAX", "CORRELATION_MAX", "RANK_RTOL", "STEADY_TOL", "MAX_BEATS", "CHI2_95",
    "LOADING_MIN", "Identifiability", "assess", "Sensitivity", "observation_jacobian",
    "analyse", "recording_identifiability", "KIND_COLOURS", "plot", "write",
    "profile_likelihood",
]  # fmt: skip
