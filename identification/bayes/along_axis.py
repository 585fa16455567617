"""The posterior along one parameter, without sampling: on a grid of its values, the other
coordinates of z at their conditional mode, and the parameter's marginal density by
Laplace's method in the others,

    log p(z_p | data) = log p(z_p, z_rest*(z_p) | data) - 1/2 log det H_rest(z_p) + const,

with H the Gauss-Newton information of the likelihood plus the prior's exact negative
Hessian (as `Model.laplace`). It is exact for a Gaussian posterior and keeps to a posterior
that is a thin curved ridge, such as Amax and dc without a measured aperture: there one
ellipse (the fit's Laplace approximation) cannot follow the ridge, and NUTS with a dense
mass matrix takes steps as small as the ridge is thin against its bend.

The conditional modes: damped Newton (Levenberg-Marquardt on the log density), all grid
values as lanes of one batched model call per iteration, each lane's steady state
warm-started from its last accepted point. Free noise scales are not supported yet.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable, Mapping
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from cvsjax.files import atomic_write_text

from ..fitting.problem import STARTS, batched
from .posterior_plots import plot_along

SPAN = 4.0
"""The grid spans the optimum +- SPAN Laplace standard deviations of z_p."""
POINTS = 33
"""Grid values."""
DECREMENT_TOL = 1e-3
"""A lane's conditional mode is found when its Newton decrement g H^-1 g (twice what a last
step would gain in log density) is below this..."""
STALLS, STALL_TOL = 4, 1e-2
"""...or below STALL_TOL after STALLS steps in a row that did not raise the log density: the
log density carries the integrator's own noise (~1e-3 at the sampler's rtol 1e-5), where
Newton stalls (measured: lanes stuck at decrements 4e-3 and 6e-3 for 30 iterations). The
marginal needs the log density to ~1e-2."""
MAX_ITER = 30
"""Newton iterations at most."""
NEGLIGIBLE = 1e-6
"""A grid value's density is negligible below this fraction of the peak."""
EDGE = 1e-3
"""The grid is extended past an end while the density (in z) there exceeds this fraction
of its peak..."""
EXTEND = 3
"""...by a quarter of its points at a time, at most this many times per side."""


@dataclasses.dataclass
class Along:
    """The posterior along `name` (module docstring). Per grid value (n,): `z` (n, d) the
    conditional modes, `lp` the log density there, `log_det` of the others' information,
    `converged` and the last Newton `decrement`; `density` and `laplace_density` the
    marginal density of `name` [1/unit] by Laplace along the grid and by the fit's Laplace
    approximation (the Gaussian in z mapped to the parameter's unit); `laplace_z`,
    `laplace_cov_z` that approximation."""

    model: object
    name: str
    z: np.ndarray
    lp: np.ndarray
    log_det: np.ndarray
    converged: np.ndarray
    decrement: np.ndarray
    density: np.ndarray
    laplace_density: np.ndarray
    laplace_z: np.ndarray
    laplace_cov_z: np.ndarray
    seconds: float
    negligible_fraction: ClassVar[float] = NEGLIGIBLE
    """`negligible` is where the density is below this fraction of its peak."""

    @property
    def index(self) -> int:
        return self.model.labels.index(self.name)

    @property
    def values(self) -> np.ndarray:
        """The grid [unit of `name`]."""
        return self.model.values(self.z)[self.name]

    def modes(self) -> dict[str, np.ndarray]:
        """Label -> its conditional mode at each grid value [its unit]."""
        return self.model.values(self.z)

    def laplace_modes(self) -> dict[str, np.ndarray]:
        """Label -> the Laplace approximation's conditional mean at each grid value, mapped
        to its unit."""
        p, m, c = self.index, self.laplace_z, self.laplace_cov_z
        z = m + np.outer(self.z[:, p] - m[p], c[:, p] / c[p, p])
        return self.model.values(z)

    def interval(self, prob: float = 0.95, laplace: bool = False) -> tuple[float, float]:
        """Central `prob` interval of `name` [its unit] from the grid's density (or the
        Laplace one), by the trapezoid rule."""
        x, f = self.values, self.laplace_density if laplace else self.density
        cdf = np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * np.diff(x))])
        cdf /= cdf[-1]
        return tuple(float(np.interp(q, cdf, x)) for q in (0.5 - prob / 2, 0.5 + prob / 2))

    def moments(self, laplace: bool = False) -> tuple[float, float]:
        """Mean and sd of `name` [its unit] on the grid (trapezoid rule)."""
        x, f = self.values, self.laplace_density if laplace else self.density
        w = np.concatenate([[0.0], 0.5 * np.diff(x)]) + np.concatenate([0.5 * np.diff(x), [0]])
        w = w * f / np.sum(w * f)
        mean = float(np.sum(w * x))
        return mean, float(np.sqrt(np.sum(w * (x - mean) ** 2)))

    def departure(self, threshold: float) -> str | None:
        """How the marginal departs from Laplace's (sd ratio or mean shift in Laplace sds
        beyond `threshold`), or None."""
        mean, sd = self.moments()
        lmean, lsd = self.moments(laplace=True)
        ratio, shift = sd / lsd, abs(mean - lmean) / lsd
        if abs(ratio - 1) > threshold or shift > threshold:
            return f"sd {ratio:.2f}x Laplace's, mean off by {shift:.2f} sd"
        return None

    @property
    def negligible(self) -> np.ndarray:
        """Grid values where the density is below `NEGLIGIBLE` of its peak (e.g. past a
        prior's bound, where no mode exists): their modes mean nothing."""
        return self.density < NEGLIGIBLE * np.max(self.density)

    def summary(self, threshold: float) -> str:
        """One line: the 95 % interval along the grid and by Laplace, and whether the marginal
        departs from Laplace's by more than `threshold` (`departure`)."""
        lo, hi = self.interval()
        llo, lhi = self.interval(laplace=True)
        off = self.departure(threshold)
        return (
            f"95 % interval of {self.name}: [{lo:.4g}, {hi:.4g}] along the grid, "
            f"[{llo:.4g}, {lhi:.4g}] by the fit's Laplace; "
            + (f"far from Laplace: {off}" if off else "the marginal agrees with Laplace's")
        )

    def edge(self) -> float:
        """The density of z_name at the grid's ends relative to its peak (the larger end):
        near 0 when the grid holds the whole marginal. (In z: at a bounded parameter's bound
        the density in its unit may stay finite while z goes to infinity.)"""
        log_m = self.lp - 0.5 * self.log_det
        return float(np.exp(max(log_m[0], log_m[-1]) - np.max(log_m)))

    def save_csv(self, path) -> None:
        """The grid as CSV: the value, both densities, lp, log det, converged, decrement, then every
        label's conditional mode and Laplace conditional mean [their units]."""
        modes, lap = self.modes(), self.laplace_modes()
        others = [n for n in self.model.labels if n != self.name]
        head = [self.name, "density", "laplace_density", "log_density", "log_det", "converged",
                "decrement"]  # fmt: skip
        head += [f"{n}_mode" for n in others] + [f"{n}_laplace" for n in others]
        rows = [",".join(head)]
        x = self.values
        for i in range(len(self.lp)):
            cells = [x[i], self.density[i], self.laplace_density[i], self.lp[i],
                     self.log_det[i], int(self.converged[i]), self.decrement[i]]  # fmt: skip
            cells += [modes[n][i] for n in others] + [lap[n][i] for n in others]
            rows.append(",".join(f"{c:.10g}" for c in cells))
        atomic_write_text(path, "\n".join(rows) + "\n")


def conditional_modes(
    evaluate: Callable,
    z: np.ndarray,
    y: np.ndarray,
    fixed: int,
    *,
    max_iter: int = MAX_ITER,
    tol: float = DECREMENT_TOL,
):
    """Maximise a log density over every coordinate but `fixed`, lane by lane: `evaluate(z
    (n, d), y (n, m)) -> (lp (n,), gradient (n, d), information (n, d, d), y_new (n, m),
    ok (n,))` (information: a positive definite stand-in for the negative Hessian). Damped
    Newton from `z` (`DECREMENT_TOL`, `STALLS`); returns (z, lp, log det of the others'
    information, y, converged, the Newton decrement g H^-1 g: twice the log density a last
    step would gain)."""
    z, y = np.array(z, float), np.array(y, float)
    n, d = z.shape
    rest = np.array([i for i in range(d) if i != fixed])
    lp, g, h, y_new, ok = evaluate(z, y)
    if not np.all(ok):
        raise ValueError(f"along: the log density fails at {np.sum(~ok)} starting points")
    y = y_new
    lam = np.full(n, 1e-3)
    stalls = np.zeros(n, int)  # steps in a row that did not raise the log density

    def finished():
        gr, hr = g[:, rest], h[:, rest][:, :, rest]
        dec = np.einsum("ni,ni->n", gr, np.linalg.solve(hr, gr[..., None])[..., 0])
        return dec, (dec < tol) | ((stalls >= STALLS) & (dec < STALL_TOL))

    for _ in range(max_iter):
        decrement, done = finished()
        if done.all():
            break
        hr = h[:, rest][:, :, rest]
        damped = hr + lam[:, None, None] * (np.eye(len(rest)) * hr)
        step = np.linalg.solve(damped, g[:, rest][..., None])[..., 0]
        trial = z.copy()
        trial[:, rest] += np.where(done[:, None], 0.0, step)
        lp_t, g_t, h_t, y_t, ok_t = evaluate(trial, y)
        better = ok_t & (lp_t >= lp) & ~done
        z = np.where(better[:, None], trial, z)
        lp, y = np.where(better, lp_t, lp), np.where(better[:, None], y_t, y)
        g, h = np.where(better[:, None], g_t, g), np.where(better[:, None, None], h_t, h)
        lam = np.where(better, lam / 3, np.where(done, lam, lam * 4))
        stalls = np.where(better, 0, np.where(done, stalls, stalls + 1))
    decrement, done = finished()
    return z, lp, np.linalg.slogdet(h[:, rest][:, :, rest])[1], y, done, decrement


def _density(log_f, x):
    """exp(log_f) normalised on the grid x by the trapezoid rule."""
    f = np.exp(log_f - np.max(log_f))
    return f / np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(x))


def along(
    model,
    name: str,
    z_opt: np.ndarray,
    y_opt: np.ndarray,
    cov: np.ndarray,
    *,
    span: float = SPAN,
    points: int = POINTS,
    where: str = "along",
    evaluate: Callable | None = None,
) -> Along:
    """The posterior of `model` (`identification.bayes.posterior.Model`) along `name` (a fitted
    parameter or the shift): `points` values of z_name over the optimum `z_opt` +- `span`
    Laplace sds (`cov`), the others at their conditional modes from the Laplace
    approximation's conditional means, steady states from `y_opt`; where the density at an
    end is above `EDGE` of its peak, the grid goes on past it (`EXTEND`), each new value
    starting from the end's mode and slope. `evaluate`: as `conditional_modes` takes it
    (default: the model's log density)."""
    t0 = time.perf_counter()
    if name not in model.labels:
        raise ValueError(f"{where}: {name!r} is not sampled ({', '.join(model.labels)})")
    if model.noise_signals:
        raise ValueError(f"{where}: free noise ({', '.join(model.noise_signals)}) is not "
                         "supported yet; state the noise in a sidecar")  # fmt: skip
    if len(model.labels) < 2:
        raise ValueError(f"{where}: nothing besides {name!r} to hold at its mode")
    p = model.labels.index(name)
    z_opt, cov = np.asarray(z_opt, float), np.asarray(cov, float)
    sd = float(np.sqrt(cov[p, p]))
    grid = z_opt[p] + sd * np.linspace(-span, span, points)
    z0 = z_opt + np.outer(grid - z_opt[p], cov[:, p] / cov[p, p])
    z0[:, p] = grid
    evaluate = evaluate or _evaluator(model)
    out = conditional_modes(evaluate, z0, np.tile(np.asarray(y_opt, float), (points, 1)), p)
    more = max(2, points // 4)
    for _ in range(EXTEND):
        out = _extend(evaluate, out, p, more, 2 * span * sd / (points - 1))
    z, lp, log_det, _, converged, decrement = out
    k = len(model.problem.names)
    dtheta = model.problem.transform.dtheta_du(z[:, :k])[:, p] if p < k else np.ones(len(z))
    x = model.values(z)[name]
    laplace = -0.5 * ((z[:, p] - z_opt[p]) / sd) ** 2
    return Along(
        model=model,
        name=name,
        z=z,
        lp=lp,
        log_det=log_det,
        converged=converged,
        decrement=decrement,
        density=_density(lp - 0.5 * log_det - np.log(np.abs(dtheta)), x),
        laplace_density=_density(laplace - np.log(np.abs(dtheta)), x),
        laplace_z=z_opt,
        laplace_cov_z=cov,
        seconds=time.perf_counter() - t0,
    )


def _extend(evaluate, out, p, more, step):
    """`out` (as `conditional_modes` returns it, lanes in increasing z_p) with `more` values
    of z_p added `step` apart past each converged end whose density is above `EDGE`."""
    z, lp, log_det, y, converged, _ = out
    log_m = lp - 0.5 * log_det
    for side, end, inner in ((-1, 0, 1), (1, -1, -2)):
        if not (converged[end] and log_m[end] - np.max(log_m) > np.log(EDGE)):
            continue
        slope = (z[end] - z[inner]) / (z[end, p] - z[inner, p])
        start = z[end] + np.outer(side * step * np.arange(1, more + 1), slope)
        start[:, p] = z[end, p] + side * step * np.arange(1, more + 1)
        block = conditional_modes(evaluate, start, np.tile(y[end], (more, 1)), p)
        if side < 0:
            out = tuple(np.concatenate([b[::-1], a]) for a, b in zip(out, block))
        else:
            out = tuple(np.concatenate([a, b]) for a, b in zip(out, block))
        z, lp, log_det, y, converged, _ = out
        log_m = lp - 0.5 * log_det
    return out


def _evaluator(model):
    """`evaluate` for `conditional_modes` on a posterior `Model` (no free noise): the log
    density, its gradient and Gauss-Newton information plus the prior's negative Hessian,
    from one batched residual-and-Jacobian call."""
    problem, obs, sm = model.problem, model.setup.observations, model.smoothing
    calls = batched(STARTS)
    prior = jax.jit(
        jax.vmap(
            lambda z: (
                model.log_prior(z),
                jax.grad(model.log_prior)(z),
                jax.hessian(model.log_prior)(z),
            )
        )
    )

    def evaluate(z, y):
        r, jac, (y_star, ok) = calls.jacobian(problem, jnp.asarray(z), jnp.asarray(y), obs, sm)
        r, jac, y_star, ok = (np.asarray(a) for a in (r, jac, y_star, ok))
        ok = ok & np.all(np.isfinite(r), axis=1) & np.all(np.isfinite(jac), axis=(1, 2))
        r, jac = np.nan_to_num(r), np.nan_to_num(jac)
        lp0, g0, h0 = (np.asarray(a) for a in prior(jnp.asarray(z)))
        lp = np.where(ok, -0.5 * np.sum(r**2, axis=1) + lp0, -np.inf)
        g = -np.einsum("nm,nmk->nk", r, jac) + g0
        info = np.einsum("nmi,nmj->nij", jac, jac) - h0
        return lp, g, info, np.where(ok[:, None], y_star, y), ok

    return evaluate


def write(result: Along, out, draws: Mapping | None = None) -> dict[str, str]:
    """`along_NAME.csv` and `along_NAME.png` in `out` (NUTS `draws`, label -> array, drawn
    over the figure when given). Returns their paths."""
    os.makedirs(out, exist_ok=True)
    paths = {k: os.path.join(out, f"along_{result.name}.{k}") for k in ("csv", "png")}
    result.save_csv(paths["csv"])
    plot_along(result, paths["png"], draws=draws)
    return paths


__all__ = [
    "SPAN", "POINTS", "DECREMENT_TOL", "STALLS", "STALL_TOL", "MAX_ITER", "EDGE", "EXTEND",
    "NEGLIGIBLE",
    "Along", "conditional_modes", "along", "write",
]  # fmt: skip
