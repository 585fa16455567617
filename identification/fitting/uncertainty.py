"""Gauss-Newton uncertainty of fitted parameters from the residuals and their Jacobian."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from .problem import Observations, Problem

Z95 = 1.959963984540054
"""Standard normal quantile of a two-sided 95 % interval."""


@dataclasses.dataclass
class Estimates:
    """Estimates with Gauss-Newton uncertainty, name -> value. Units: each parameter's
    (`cvsjax.UNITS`), shift in s; `rms` per signal in the signal's model unit, per scalar
    |model - observed| in its unit."""

    estimates: dict[str, float]
    stderr: dict[str, float]
    ci95: dict[str, list[float]]
    correlation: dict[str, dict[str, float]]
    rms: dict[str, float]

    @classmethod
    def unknown(cls, problem: Problem, u) -> Estimates:
        """The values at `u` and NaN elsewhere (no residuals or Jacobian to go on)."""
        k = len(problem.names)
        labels = problem.labels
        theta = np.asarray(problem.transform.to_theta(jnp.asarray(u[:k])))
        est = {n: float(v) for n, v in zip(problem.names, theta)}
        est.update({n: float(u[k + i]) for i, n in enumerate(labels[k:])})
        return cls(
            estimates=est, stderr={n: math.nan for n in labels},
            ci95={n: [math.nan, math.nan] for n in labels},
            correlation={a: {b: math.nan for b in labels} for a in labels},
            rms={s: math.nan for s in (*problem.signals, *problem.scalars)},
        )  # fmt: skip


def gauss_newton(problem: Problem, u, r, jac, observations: Observations) -> Estimates:
    """`Estimates` from the residuals `r` at `u` and their Jacobian `jac` (rows: the
    samples of `observations`, groups x signals x samples, then its scalars): the
    covariance s^2 (J^T J)^+ in u, scaled by the residual variance s^2 (its degrees of
    freedom: the samples less the unknowns and the fitted baseline coefficients), mapped to
    theta. The residuals are projected off the baselines, so the covariance is the
    parameters' own, the baselines profiled out."""
    sigmas = np.asarray(observations.sigmas)
    used = np.isfinite(sigmas)
    n_baseline = int(np.sum(np.any(np.asarray(observations.baseline) != 0, axis=(1, 2))))
    n_sig = sigmas.size
    n = int(used.sum()) + (len(r) - n_sig)
    p = jac.shape[1] + n_baseline
    s2 = float(r @ r) / (n - p) if n > p else np.nan  # no residual variance: no intervals
    cov_u = s2 * np.linalg.pinv(jac.T @ jac)
    sd_u = np.sqrt(np.maximum(np.diag(cov_u), 0.0))
    labels = list(problem.labels)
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
    for j, n in enumerate(labels[k:], start=k):
        est[n] = float(u[j])
        err[n] = float(sd_u[j])
        ci[n] = [float(u[j] - Z95 * sd_u[j]), float(u[j] + Z95 * sd_u[j])]
    scale = np.where(sd_u > 0, sd_u, np.inf)
    corr_m = cov_u / np.outer(scale, scale)
    np.fill_diagonal(corr_m, 1.0)
    corr = {a: {b: float(corr_m[i, j]) for j, b in enumerate(labels)} for i, a in enumerate(labels)}
    rms = signal_rms(problem, r, observations)
    scalar_sigmas = np.asarray(observations.scalar_sigmas)
    off = r[n_sig : n_sig + scalar_sigmas.size] * scalar_sigmas  # |model - observed| [unit]
    rms.update({s: float(abs(v)) for s, v in zip(problem.scalars, off)})
    return Estimates(estimates=est, stderr=err, ci95=ci, correlation=corr, rms=rms)


def signal_rms(problem: Problem, r, observations: Observations) -> dict[str, float]:
    """Per signal: the RMS of model - data over its samples [its model unit]."""
    sigmas = np.asarray(observations.sigmas)
    per = np.asarray(r[: sigmas.size]).reshape(sigmas.shape)
    used = np.isfinite(sigmas)
    out = {}
    for i, s in enumerate(problem.signals):
        m = used[:, i]
        out[s] = float(np.sqrt(np.mean((per[:, i][m] * sigmas[:, i][m]) ** 2))) if m.any() \
            else float("nan")  # fmt: skip
    return out


def sample_beats(problem: Problem, observations: Observations) -> np.ndarray:
    """(groups, rows, samples) the beat each sample lies in: a chained recording's beat
    (`Problem.chain`, at zero shift), a group's own (one beat per group), or for a record on
    one time axis t // T at its heart rate."""
    t = np.asarray(observations.t)
    if problem.chain is not None:
        return np.searchsorted(np.asarray(problem.chain.starts), t, side="right") - 1
    if t.shape[0] > 1:
        return np.broadcast_to(np.arange(t.shape[0])[:, None, None], t.shape)
    period = 60.0 / float(np.asarray(observations.heart_rates)[0])
    return np.floor((t - t.min()) / period).astype(int)


def residual_structure(problem: Problem, r, observations: Observations) -> dict:
    """Is what is left noise? Per signal, the lag-1 autocorrelation of its weighted
    residuals over pairs of successive samples within one beat (no more than 2.5 sample
    intervals apart): `lag1` (-1 to 1), `pairs` and `z` = lag1 sqrt(pairs), ~N(0, 1) for
    white noise; per beat (`sample_beats`), the RMS of the weighted residuals of all its
    samples (1 for noise of the stated size), keyed by the beat's index."""
    sigmas = np.asarray(observations.sigmas)
    per = np.asarray(r[: sigmas.size]).reshape(sigmas.shape)
    t, beats = np.asarray(observations.t), sample_beats(problem, observations)
    signals, by_beat = {}, {}
    for i, (s, row) in enumerate(zip(problem.signals, problem.row_of_signal)):
        num = den_a = den_b = 0.0
        pairs = 0
        for g in range(sigmas.shape[0]):
            m = np.isfinite(sigmas[g, i])
            x, tt, b = per[g, i][m], t[g, row][m], beats[g, row][m]
            for k, v in zip(b, x):
                by_beat.setdefault(int(k), []).append(v)
            if x.size < 2:
                continue
            dt = np.diff(tt)
            ok = (b[1:] == b[:-1]) & (dt <= 2.5 * np.median(dt))
            a, c = x[:-1][ok], x[1:][ok]
            num, den_a, den_b = num + a @ c, den_a + a @ a, den_b + c @ c
            pairs += int(ok.sum())
        lag1 = num / math.sqrt(den_a * den_b) if den_a > 0 and den_b > 0 else math.nan
        signals[s] = {"lag1": float(lag1), "pairs": pairs, "z": float(lag1 * math.sqrt(pairs))}
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in sorted(by_beat.items())}
    return {"signals": signals, "beat_rms": rms}


def signal_ranges(problem: Problem, observations: Observations) -> dict[str, float]:
    """Per signal: max - min of its data [its model unit]."""
    values, used = np.asarray(observations.values), np.isfinite(np.asarray(observations.sigmas))
    return {s: float(np.ptp(values[:, i][used[:, i]])) if used[:, i].any() else 0.0
            for i, s in enumerate(problem.signals)}  # fmt: skip


__all__ = [
    "Z95", "Estimates", "gauss_newton", "signal_rms", "sample_beats", "residual_structure",
    "signal_ranges",
]  # fmt: skip
