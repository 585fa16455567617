"""Gauss-Newton uncertainty of fitted parameters from the residuals and their Jacobian."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp
import numpy as np

from cvsjax.data import Dataset

from .problem import SHIFT, Problem, sigmas_of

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
        labels = problem.names + ((SHIFT,) if problem.fit_shift else ())
        theta = np.asarray(problem.transform.to_theta(jnp.asarray(u[:k])))
        est = {n: float(v) for n, v in zip(problem.names, theta)}
        if problem.fit_shift:
            est[SHIFT] = float(u[k])
        return cls(
            estimates=est, stderr={n: math.nan for n in labels},
            ci95={n: [math.nan, math.nan] for n in labels},
            correlation={a: {b: math.nan for b in labels} for a in labels},
            rms={s: math.nan for s in (*problem.signals, *problem.scalars)},
        )  # fmt: skip


def gauss_newton(problem: Problem, u, r, jac, scalar_sigmas, data: Dataset) -> Estimates:
    """`Estimates` from the residuals `r` at `u` and their Jacobian `jac` (rows: `data`'s
    samples per signal, then the scalars, of sigma `scalar_sigmas`): the covariance
    s^2 (J^T J)^+ in u, scaled by the residual variance s^2, mapped to theta."""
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
    sig = sigmas_of(data)
    n_sig = len(problem.signals) * data.n
    per = r[:n_sig].reshape(len(problem.signals), data.n)
    rms = {
        s: float(np.sqrt(np.mean((per[i] * sig[i]) ** 2))) for i, s in enumerate(problem.signals)
    }
    off = r[n_sig:] * np.asarray(scalar_sigmas)  # scalars: |model - observed| in their units
    rms.update({s: float(abs(v)) for s, v in zip(problem.scalars, off)})
    return Estimates(estimates=est, stderr=err, ci95=ci, correlation=corr, rms=rms)


__all__ = ["Z95", "Estimates", "gauss_newton"]
