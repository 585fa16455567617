"""Posteriors of fitted parameters by NUTS (`identification.bayes.nuts`, blackjax) on the periodic
steady state, with the outputs people expect: ArviZ InferenceData (`posterior.nc`), a
summary table (`posterior.csv`), trace, pair and posterior-predictive figures.

The log density, in the fit's unconstrained space z (log, or a scaled logistic onto a
bounded prior's support) with its Jacobian term, is
    sum_i log prior_i(theta_i(z)) + log |dtheta/dz| + log likelihood,
the likelihood that of `identification.fitting.problem`'s residuals: Gaussian with the stated noise
(the sidecar's sigma, as the fit), or, for the signals named in `noise`, an unknown noise
std per signal with its own prior. The time shift between data and model is sampled too
(prior `SHIFT_PRIOR`). Chains start from draws around the fit's optimum of the Laplace
covariance (Gauss-Newton and the prior's curvature) with its axes' widths measured on the
density (`identification.bayes.nuts.axis_corrected`), which is also the mass matrix; each
chain's steady state is warm-started from its last draw's.

Default priors (`default_priors`): lognormal around the preset's value (`PRIOR_SIGMA` of
log) for positive parameters, uniform on the bounds of bounded ones (dc, atrial
elastances, AV delay); noise std lognormal around the stated one (`NOISE_PRIOR_SIGMA`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
import tomllib
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cvsjax.files import atomic_write, atomic_write_text, finite_or_none
from cvsjax.io.data import Dataset
from cvsjax.io.patient import Patient
from cvsjax.model.parameters import Parameters, suggest
from cvsjax.model.smoothing import Smoothing
from cvsjax.solve.solver import default_integrator, named

from ..distributions import ConfigError, Distribution
from ..fitting.fit import FitResult, fit
from ..fitting.problem import (
    DEFAULT_BOUNDS,
    SHIFT,
    START,
    START_SD,
    STARTS,
    batched,
    curves,
    prepare,
    unit_of,
)  # fmt: skip
from ..fitting.recording import prepare_recording
from .nuts import Chains, Likelihood, axis_corrected, check_lengths, check_threads, sample
from .posterior_plots import plot_pair, plot_predictive, plot_trace

PRIOR_SIGMA = 0.5
"""Default prior of a positive parameter: lognormal, median the preset's value, this sigma of
log (a factor 1.65 for one sd; 95 % within a factor 2.7)."""
SHIFT_PRIOR = Distribution("normal", (("mean", 0.0), ("std", 0.05)))
"""Prior of a fitted time shift [s]: the data and the model's beat start within ~0.1 s."""
START_PRIOR = Distribution("normal", (("mean", 0.0), ("std", START_SD)))
"""Prior of a chained recording's start volume [ml] (`identification.fitting.problem.START`): its
departure from the run-in's steady state, the fit's (`identification.fitting.problem.START_SD`)."""
NOISE_PRIOR_SIGMA = 1.0
"""Default prior of an unknown noise std: lognormal, median the stated (or the fit's
default) sigma, this sigma of log."""
CHECKPOINT = "posterior_checkpoint.npz"
"""The sampler's state in the output folder, after every block of draws (`--resume`)."""
SAMPLER_RTOL = 1e-5
"""The rtol = atol of the sampler's log density's integrator (the fit's default is 1e-6;
the steady state keeps its tol 1e-6): 1.7x faster per gradient; the log likelihood moves
by at most ~0.01 against 1e-8 at draws of imi_a_noisy's posterior (docs/posterior.md),
against differences of order 1 between draws (`tests/test_posterior.py` checks it)."""


def sampler_solver():
    """The integrator of the sampler's log density: the smooth law's default integrator
    (`cvsjax.solve.solver.default_integrator`) at `SAMPLER_RTOL`."""
    return named(default_integrator("smooth"), rtol=SAMPLER_RTOL, atol=SAMPLER_RTOL)


R_HAT_MAX = 1.01
"""Chains whose R-hat exceeds this disagree: their draws are not yet the posterior."""
HDI_PROB = 0.94
"""Probability of the highest-density interval in `posterior.csv` (ArviZ's default)."""


def default_priors(params: Parameters, names: Sequence[str]) -> dict[str, Distribution]:
    """Weakly informative priors (module docstring) for `names` at `params`."""
    out = {}
    for n in names:
        if n in DEFAULT_BOUNDS:
            lo, hi = DEFAULT_BOUNDS[n]
            out[n] = Distribution("uniform", (("high", hi), ("low", lo)))
        else:
            value = float(getattr(params, n))
            out[n] = Distribution("lognormal", (("median", value), ("sigma", PRIOR_SIGMA)))
    return out


def load_priors(path) -> tuple[dict[str, Distribution], dict[str, Distribution]]:
    """(priors, noise priors) from a TOML file with tables `[priors]` (parameter or "shift"
    -> distribution) and `[noise]` (signal -> prior of its unknown noise std [its unit]),
    each entry as in sweep configs: `Ks = { dist = "loguniform", low = 0.01, high = 0.1 }`.
    ConfigError naming the file, key and value otherwise."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the priors file: {e.strerror}") from None
    for key in doc:
        if key not in ("priors", "noise"):
            raise ConfigError(
                f"{path}: unknown table [{key}]{suggest(key, ('priors', 'noise'))}"
                "; expected [priors] and [noise]"
            )
    out = []
    for table in ("priors", "noise"):
        entries = doc.get(table, {})
        if not isinstance(entries, Mapping):
            raise ConfigError(f"{path}: {table} = {entries!r}: expected a table [{table}]")
        out.append(
            {k: Distribution.from_spec(v, f"{path}: [{table}] {k}") for k, v in entries.items()}
        )
    return out[0], out[1]


def _bounds_of(priors: Mapping[str, Distribution], names, where: str) -> dict:
    """The fit's bounds for `names`: a prior's support where it is bounded on both sides;
    ConfigError for a prior that reaches below 0 on a positive (log-space) parameter."""
    bounds = {}
    for n in names:
        lo, hi = priors[n].support
        if math.isfinite(lo) and math.isfinite(hi):
            bounds[n] = (lo, hi)
        elif n not in DEFAULT_BOUNDS and lo < 0:
            raise ConfigError(
                f"{where}: prior of {n} ({priors[n].describe()}) reaches below "
                f"0; {n} is positive: give low >= 0, or low and high"
            )
    return bounds


@dataclasses.dataclass
class Model:
    """A posterior made ready to sample: the fit's `Problem` and observations, the labels
    of z (parameters, shifts, then log noise scales), the priors of each, and the stated
    noise sigma of each free-noise signal."""

    setup: object
    labels: tuple[str, ...]
    priors: dict[str, Distribution]
    noise_signals: tuple[str, ...]
    stated_sigma: dict[str, float]
    smoothing: Smoothing
    bounds: dict[str, tuple[float, float]]

    @property
    def problem(self):
        return self.setup.problem

    @property
    def n_u(self) -> int:
        return len(self.problem.labels)

    def log_prior(self, z):
        """Log prior density of z (JAX), with the transforms' Jacobian terms."""
        problem = self.problem
        k = len(problem.names)
        theta = problem.transform.to_theta(z[:k])
        lo, hi = np.nan_to_num(problem.transform.lows), np.nan_to_num(problem.transform.highs)
        bounded = problem.transform.bounded
        log_jac = jnp.where(
            bounded, jnp.log((theta - lo) * (hi - theta) / np.where(bounded, hi - lo, 1.0)), z[:k]
        )
        lp = jnp.sum(log_jac)
        for i, n in enumerate(problem.names):
            lp = lp + self.priors[n].log_pdf(theta[i])
        for j, n in enumerate(problem.labels[k:], start=k):
            lp = lp + self.priors[n].log_pdf(z[j])
        for j, s in enumerate(self.noise_signals, start=self.n_u):
            sigma = self.stated_sigma[s] * jnp.exp(z[j])
            lp = lp + self.priors[f"sigma_{s}"].log_pdf(sigma) + z[j]
        return lp

    def units(self) -> dict[str, str]:
        """Label -> its unit (a parameter's, the shift's s, a noise std its signal's)."""
        from cvsjax.model.equations import SIGNAL_UNITS

        out = {}
        for n in self.labels:
            if n.startswith("sigma_"):
                out[n] = SIGNAL_UNITS.get(n[len("sigma_") :], "")
            else:
                out[n] = unit_of(n)
        return out

    def values(self, z: np.ndarray) -> dict[str, np.ndarray]:
        """Label -> values [its unit] of positions `z` (..., d)."""
        problem = self.problem
        k = len(problem.names)
        theta = np.asarray(problem.transform.to_theta(jnp.asarray(z[..., :k])))
        out = {n: theta[..., i] for i, n in enumerate(problem.names)}
        out.update({n: z[..., j] for j, n in enumerate(problem.labels[k:], start=k)})
        for j, s in enumerate(self.noise_signals, start=self.n_u):
            out[f"sigma_{s}"] = self.stated_sigma[s] * np.exp(z[..., j])
        return out

    def likelihood(self) -> Likelihood:
        """The host side: batched residuals and their Jacobian (`identification.fitting.problem`)
        as per-signal sums of squares (then one part for the scalars)."""
        problem, obs, sm = self.problem, self.setup.observations, self.smoothing
        calls = batched(STARTS)
        g, s, n = obs.sigmas.shape
        n_sig = g * s * n
        d = len(self.labels)
        used = np.isfinite(np.asarray(obs.sigmas))
        columns = np.asarray(obs.baseline).shape[-1]
        counts = [float(used[:, i].sum()) - g * columns * bool(columns) for i in range(s)]
        index = [
            self.n_u + self.noise_signals.index(x) if x in self.noise_signals else -1
            for x in problem.signals
        ]
        if problem.scalars:
            counts.append(float(len(problem.scalars)))
            index.append(-1)

        def sums(z, y):
            r, jac, (_, ok) = calls.jacobian(
                problem, jnp.asarray(z[:, : self.n_u]), jnp.asarray(y), obs, sm
            )
            r, jac, ok = np.asarray(r), np.asarray(jac), np.asarray(ok)
            c = len(z)
            rs = r[:, :n_sig].reshape(c, g, s, n)
            js = jac[:, :n_sig].reshape(c, g, s, n, -1)
            parts = [np.sum(rs**2, axis=(1, 3))]
            grads = [2 * np.einsum("cgsn,cgsnk->csk", rs, js)]
            if problem.scalars:
                end = n_sig + len(problem.scalars)  # the start volumes' rows: their prior's
                rc = r[:, n_sig:end]
                parts.append(np.sum(rc**2, axis=1, keepdims=True))
                grads.append(2 * np.einsum("cm,cmk->ck", rc, jac[:, n_sig:end])[:, None])
            ds = np.zeros((c, len(counts), d))
            ds[:, :, : self.n_u] = np.concatenate(grads, axis=1)
            ok = ok & np.all(np.isfinite(r), axis=1)
            return np.concatenate(parts, axis=1), np.nan_to_num(ds), ok

        def advance(z, y):
            _, (y_star, ok) = calls.residuals(
                problem, jnp.asarray(z[:, : self.n_u]), jnp.asarray(y), obs, sm
            )
            return np.where(np.asarray(ok)[:, None], np.asarray(y_star), y)

        return Likelihood(
            sums=sums,
            advance=advance,
            counts=tuple(counts),
            scale_index=tuple(index),
            state_size=len(self.setup.y0),
        )

    def laplace(self, z, y) -> np.ndarray:
        """The Laplace covariance at `z`: the inverse of the Gauss-Newton information of
        the likelihood plus the negative Hessian of the log prior."""
        lik = self.likelihood()
        d = len(z)
        r, jac, _ = batched(STARTS).jacobian(
            self.problem,
            jnp.asarray(z[None, : self.n_u]),
            jnp.asarray(y[None]),
            self.setup.observations,
            self.smoothing,
        )
        obs = self.setup.observations
        jac = np.asarray(jac[0])[: obs.sigmas.size + len(self.problem.scalars)]  # not the
        info = np.zeros((d, d))  # start volumes' rows: their prior is in log_prior
        info[: self.n_u, : self.n_u] = jac.T @ jac
        for j, (count, i) in enumerate(zip(lik.counts, lik.scale_index)):
            if i >= 0:
                info[i, i] += 2 * count  # Fisher information of a log noise scale
        info -= np.asarray(jax.hessian(self.log_prior)(jnp.asarray(z)))
        return np.linalg.inv(0.5 * (info + info.T))


def build(
    data: Dataset | Patient,
    params: Parameters,
    names: Sequence[str],
    *,
    priors: Mapping[str, Distribution] | None = None,
    noise: Mapping[str, Distribution] | Sequence[str] = (),
    smoothing: Smoothing | None = None,
    beats: str | None = None,
    where: str = "posterior",
    tol: float = 1e-6,
    solver=None,
    fit_shift: bool = True,
) -> Model:
    """The `Model` of the posterior of `names` given `data` (as `fit` takes them). `priors`:
    name -> Distribution replacing `default_priors` (a fitted shift "shift"); `noise`: the
    signals whose noise std is unknown, a sequence (default priors) or signal -> prior.
    `tol`, `solver`: the steady state's tolerance and integrator (default `sampler_solver()`;
    both traced, so other values reuse the compiled model); `fit_shift`: sample the time
    shift (else 0)."""
    names = tuple(names)
    given = dict(priors or {})
    for n in given:
        if n not in names and n != SHIFT:
            raise ConfigError(
                f"{where}: a prior for {n!r}, which is not fitted ({', '.join(names)})"
            )
    all_priors = {**default_priors(params, names), SHIFT: SHIFT_PRIOR, **given}
    bounds = _bounds_of(all_priors, names, where)
    solver = sampler_solver() if solver is None else solver
    options = dict(bounds=bounds, tol=tol, solver=solver, fit_shift=fit_shift)
    if isinstance(data, Patient):
        setup = prepare_recording(data, params, names, beats=beats, **options)
    else:
        setup = prepare(data, params, names, **options)
    problem = setup.problem
    for n in problem.labels[len(names) :]:
        all_priors.setdefault(n, START_PRIOR if n.startswith(START) else SHIFT_PRIOR)
    noise_map = dict(noise) if isinstance(noise, Mapping) else dict.fromkeys(noise)
    sigmas = np.asarray(setup.observations.sigmas)
    stated = {}
    for s in noise_map:
        if s not in problem.signals:
            raise ConfigError(
                f"{where}: noise of {s!r}, which is not a fitted signal "
                f"({', '.join(problem.signals)})"
            )
        col = sigmas[:, problem.signals.index(s)]
        stated[s] = float(np.min(col[np.isfinite(col)]))
        all_priors[f"sigma_{s}"] = noise_map[s] or Distribution(
            "lognormal", (("median", stated[s]), ("sigma", NOISE_PRIOR_SIGMA))
        )
    noise_signals = tuple(s for s in problem.signals if s in noise_map)
    labels = problem.labels + tuple(f"sigma_{s}" for s in noise_signals)
    return Model(
        setup=setup,
        labels=labels,
        priors=all_priors,
        noise_signals=noise_signals,
        stated_sigma=stated,
        smoothing=Smoothing.or_default(smoothing),
        bounds=bounds,
    )


@dataclasses.dataclass
class PosteriorResult:
    """Draws of every label (`draws[name]`: (chains, draws), each label's unit; noise stds
    `sigma_SIGNAL` in the signal's unit), the sampler's `chains`, the fit it started from,
    and the Laplace approximation at the fit's optimum (`laplace_mean`, `laplace_cov`, in
    the labels' values, by the delta method)."""

    model: Model
    labels: tuple[str, ...]
    draws: dict[str, np.ndarray]
    chains: Chains
    fit: FitResult
    z_start: np.ndarray
    laplace_z: np.ndarray
    laplace_cov_z: np.ndarray
    seconds: float

    def inference_data(self):
        """ArviZ InferenceData: posterior, sample_stats, observed_data."""
        import arviz as az

        ch = self.chains
        stats = dict(
            lp=ch.lp,
            acceptance_rate=ch.accept,
            diverging=ch.diverging,
            n_steps=ch.n_steps,
            tree_depth=ch.depth,
            energy=ch.energy,
            step_size=np.broadcast_to(ch.step_size[:, None], ch.lp.shape).copy(),
        )
        obs = self.model.setup.observations
        observed = {
            s: np.asarray(obs.values)[:, i].reshape(-1)
            for i, s in enumerate(self.model.problem.signals)
        }
        attrs = dict(
            seconds=self.seconds,
            warmup_divergences=ch.warmup_divergences,
            sampler="blackjax NUTS",
            units=json.dumps(self.units()),
        )
        return az.from_dict(
            posterior=self.draws, sample_stats=stats, observed_data=observed, attrs=attrs
        )

    def units(self) -> dict[str, str]:
        return self.model.units()

    def summary(self):
        """pandas DataFrame per label: mean, sd, 94 % HDI, MCSE, ESS bulk and tail, R-hat."""
        import arviz as az

        return az.summary(self.inference_data(), hdi_prob=HDI_PROB, round_to="none")

    def interval(self, name: str, prob: float = 0.95) -> tuple[float, float]:
        """The central `prob` credible interval of `name`."""
        x = self.draws[name].reshape(-1)
        a = (1 - prob) / 2
        return float(np.quantile(x, a)), float(np.quantile(x, 1 - a))

    @property
    def divergences(self) -> int:
        return int(self.chains.diverging.sum())

    def laplace(self) -> tuple[dict[str, float], np.ndarray]:
        """The Laplace approximation in the labels' values: means and covariance, the z
        covariance mapped by the transforms' derivatives (each label depends on its own z:
        a diagonal Jacobian)."""
        model, z = self.model, self.laplace_z
        vals = model.values(z)
        k = len(model.problem.names)
        scale = np.ones(len(z))
        scale[:k] = model.problem.transform.dtheta_du(z[:k])
        for j, s in enumerate(model.noise_signals, start=model.n_u):
            scale[j] = vals[f"sigma_{s}"]  # sigma = stated exp(v)
        cov = scale[:, None] * self.laplace_cov_z * scale[None, :]
        return {n: float(vals[n]) for n in self.labels}, cov

    def save(self, out) -> dict[str, str]:
        """Write posterior.nc, posterior.csv, posterior.json, trace.png, pair.png and
        predictive.png to the folder `out`; returns name -> path."""
        os.makedirs(out, exist_ok=True)
        paths = {
            k: os.path.join(out, f)
            for k, f in (
                ("netcdf", "posterior.nc"),
                ("table", "posterior.csv"),
                ("json", "posterior.json"),
                ("trace", "trace.png"),
                ("pair", "pair.png"),
                ("predictive", "predictive.png"),
            )
        }
        idata = self.inference_data()
        atomic_write(paths["netcdf"], lambda tmp: idata.to_netcdf(tmp, engine="h5netcdf"))
        table = self.summary()
        atomic_write_text(paths["table"], table.to_csv(index_label="parameter"))
        atomic_write_text(paths["json"], json.dumps(self.to_dict(table), indent=2) + "\n")
        plot_trace(self, paths["trace"])
        plot_pair(self, paths["pair"], table=table)
        plot_predictive(self, paths["predictive"], predictive_curves(self))
        return paths

    def to_dict(self, table=None) -> dict:
        table = self.summary() if table is None else table
        ch = self.chains
        mean, cov = self.laplace()
        sd = np.sqrt(np.diag(cov))
        return finite_or_none(
            dict(
                labels=list(self.labels),
                units=self.units(),
                chains=int(ch.lp.shape[0]),
                draws=int(ch.lp.shape[1]),
                divergences=self.divergences,
                warmup_divergences=ch.warmup_divergences,
                leapfrog_steps_per_draw=float(ch.n_steps.mean()),
                step_size=[float(x) for x in ch.step_size],
                seconds=self.seconds,
                sampling_seconds=ch.seconds,
                max_r_hat=float(table["r_hat"].max()),
                min_ess_bulk=float(table["ess_bulk"].min()),
                interval95={n: list(self.interval(n)) for n in self.labels},
                laplace={n: dict(mean=mean[n], sd=float(sd[i])) for i, n in enumerate(self.labels)},
                priors={n: self.model.priors[n].describe() for n in self.labels},
                fit_estimates=self.fit.estimates,
            )
        )

    def not_converged(self, table=None) -> str | None:
        """What says the chains disagree (the largest R-hat above `R_HAT_MAX`), or None."""
        table = self.summary() if table is None else table
        worst = table["r_hat"].idxmax()
        if not table.loc[worst, "r_hat"] > R_HAT_MAX:
            return None
        return (f"not converged: R-hat {table.loc[worst, 'r_hat']:.3f} > {R_HAT_MAX} on "
                f"{worst}, the draws are not yet the posterior (longer chains: --warmup, "
                "--draws; a thin ridge: --along)")  # fmt: skip

    def summary_text(self) -> str:
        table = self.summary()
        lines = [
            f"{'parameter':>14} {'mean':>11} {'sd':>10} {'hdi 3%':>11} {'hdi 97%':>11}"
            f" {'ess_bulk':>8} {'r_hat':>6}"
        ]
        for n, row in table.iterrows():
            lines.append(
                f"{n:>14} {row['mean']:11.5g} {row['sd']:10.3g} {row['hdi_3%']:11.5g} "
                f"{row['hdi_97%']:11.5g} {row['ess_bulk']:8.0f} {row['r_hat']:6.3f}"
            )
        ch = self.chains
        lines.append(
            f"{ch.lp.shape[0]} chains x {ch.lp.shape[1]} draws, {self.divergences} "
            f"divergent ({ch.warmup_divergences} in warmup), "
            f"{ch.n_steps.mean():.1f} leapfrog steps per draw, {self.seconds:.0f} s"
        )
        warning = self.not_converged(table)
        if warning:
            lines.append(warning)
        return "\n".join(lines)


def posterior(
    data: Dataset | Patient,
    params: Parameters,
    names: Sequence[str],
    *,
    priors: Mapping[str, Distribution] | None = None,
    noise: Mapping[str, Distribution] | Sequence[str] = (),
    chains: int = 4,
    draws: int = 300,
    warmup: int = 100,
    seed: int = 0,
    block: int = 10,
    fit_result: FitResult | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    beats: str | None = None,
    where: str = "posterior",
    solver=None,
    smoothing: Smoothing | None = None,
) -> PosteriorResult:
    """NUTS posterior of `names` given `data` (module docstring): `chains` chains (run
    vmapped), each `warmup` adaptation draws and `draws` kept, from Laplace draws around
    the optimum of `fit_result` (default: a fit run here, `identification.fitting.fit.fit`, with
    the priors' bounds); `seed` sets the starts and the chains. `checkpoint`, `resume`:
    as `identification.bayes.nuts.sample`; the fit's optimum is kept in the checkpoint's
    folder so that a resumed run does not fit again. `where` starts the errors about the
    priors (e.g. "posterior: priors.toml"); `solver`: the log density's integrator (the fit
    keeps its own default); `smoothing`: the smooth law's widths, of the fit and the log
    density (default `Smoothing()`)."""
    t0 = time.perf_counter()
    check_lengths(chains, warmup, draws, block)  # before the fit, not after it
    check_threads()
    model, fit_result, z_opt, y_opt, cov = start(
        data, params, names, priors=priors, noise=noise, fit_result=fit_result,
        checkpoint=checkpoint, resume=resume, progress=progress, beats=beats, where=where,
        solver=solver, smoothing=smoothing,
    )  # fmt: skip
    likelihood = model.likelihood()
    metric = axis_corrected(likelihood, model.log_prior, z_opt, y_opt, cov)
    rng = np.random.default_rng(seed)
    z0 = z_opt + rng.standard_normal((chains, len(z_opt))) @ np.linalg.cholesky(metric).T
    y0 = np.tile(y_opt, (chains, 1))
    ch = sample(
        likelihood,
        model.log_prior,
        z0,
        y0,
        metric,
        warmup=warmup,
        draws=draws,
        seed=seed,
        block=block,
        checkpoint=checkpoint,
        resume=resume,
        progress=progress,
        fingerprint=_describe(model),
    )
    values = model.values(ch.positions)
    return PosteriorResult(
        model=model,
        labels=model.labels,
        draws=values,
        chains=ch,
        fit=fit_result,
        z_start=z0,
        laplace_z=z_opt,
        laplace_cov_z=cov,
        seconds=time.perf_counter() - t0,
    )


def start(
    data: Dataset | Patient,
    params: Parameters,
    names: Sequence[str],
    *,
    priors: Mapping[str, Distribution] | None = None,
    noise: Mapping[str, Distribution] | Sequence[str] = (),
    fit_result: FitResult | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    beats: str | None = None,
    where: str = "posterior",
    solver=None,
    fit_shift: bool = True,
    smoothing: Smoothing | None = None,
):
    """Where a posterior starts (arguments as `posterior`; `fit_shift` as `build`): (the
    `Model`, the fit, its optimum z (d,) with free noise scales at 0, the steady state there,
    the Laplace covariance of z (d, d))."""
    model = build(data, params, names, priors=priors, noise=noise, beats=beats, where=where,
                  solver=solver, fit_shift=fit_shift, smoothing=smoothing)  # fmt: skip
    problem = model.problem
    if fit_result is None:
        fit_result = _fit_once(data, params, names, model, checkpoint, resume, progress, beats,
                               fit_shift)  # fmt: skip
    z_opt = np.concatenate([np.asarray(fit_result.u, float), np.zeros(len(model.noise_signals))])
    if len(fit_result.u) != model.n_u or tuple(fit_result.names) != problem.names:
        raise ValueError(
            f"{where}: fit_result is not a fit of {', '.join(problem.names)} to these data"
        )
    z_opt[: len(problem.names)] = problem.transform.to_u(
        [fit_result.estimates[n] for n in problem.names]
    )
    y_opt = np.asarray(fit_result.y_start, float)
    return model, fit_result, z_opt, y_opt, model.laplace(z_opt, y_opt)


def read_draws(path, labels: Sequence[str]) -> dict[str, np.ndarray]:
    """The draws (chains, draws) of `labels` from a `posterior.nc` that `PosteriorResult.save`
    wrote; an error names the file and the labels it lacks."""
    import arviz as az

    try:
        post = az.from_netcdf(os.fspath(path), engine="h5netcdf").posterior
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read it as a posterior ({err})") from None
    missing = [n for n in labels if n not in post]
    if missing:
        raise ValueError(f"{path}: no draws of {', '.join(missing)} (it has "
                         f"{', '.join(post.data_vars)})")  # fmt: skip
    return {n: np.asarray(post[n].values) for n in labels}


def checkpoint_files(checkpoint) -> tuple[str, str]:
    """The files a run with `checkpoint` keeps until its outputs are written: the sampler's
    state and the fit's optimum beside it."""
    checkpoint = os.fspath(checkpoint)
    return checkpoint, checkpoint + ".fit.npz"


def _describe(model: Model) -> str:
    """What the checkpoint must match beyond the sampler's arguments: labels, priors and the
    integrator's tolerances."""
    solver = model.problem.solver
    tolerances = f"|{type(solver).__name__}:{float(solver.rtol):g},{float(solver.atol):g}"
    return "|".join(f"{n}:{model.priors[n].describe()}" for n in model.labels) + tolerances


def _fit_once(
    data, params, names, model, checkpoint, resume, progress, beats, fit_shift=True
) -> FitResult:
    """The fit the chains start from; with a checkpoint, its optimum is saved beside it
    (fit.json-like) and reused by a resumed run."""
    saved = None if checkpoint is None else checkpoint_files(checkpoint)[1]
    if resume and saved is not None and os.path.exists(saved):
        with np.load(saved) as f:
            est = json.loads(str(f["estimates"]))
            return dataclasses.replace(
                _EMPTY, names=model.problem.names, estimates=est, u=f["u"], y_start=f["y"]
            )
    result = fit(data, params, names, bounds=model.bounds, progress=progress, beats=beats,
                 fit_shift=fit_shift, smoothing=model.smoothing)  # fmt: skip
    if saved is not None:

        def write(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, estimates=json.dumps(result.estimates), u=result.u, y=result.y_start)

        atomic_write(saved, write)
    return result


_EMPTY = FitResult(
    names=(),
    estimates={},
    stderr={},
    ci95={},
    correlation={},
    rms={},
    result="converged",
    detail="",
    iterations=0,
    seconds=0.0,
    loss_history=[],
    optimizer="lm",
    start={},
    starts=1,
    best_start=0,
    params=None,
)
"""A resumed posterior's fit: only its optimum (`u`, `y_start`, `estimates`) is kept."""


def predictive_curves(result: PosteriorResult, n: int = 100, seed: int = 0):
    """Model signals at the data's times (n, groups, signals, samples) at `n` draws spread
    over all chains (with their steady states), and the noise std of each draw per signal
    (n, signals)."""
    ch, model = result.chains, result.model
    flat_z = ch.positions.reshape(-1, ch.positions.shape[-1])
    flat_y = ch.states.reshape(-1, ch.states.shape[-1])
    pick = np.linspace(0, len(flat_z) - 1, min(n, len(flat_z))).astype(int)
    obs = model.setup.observations
    out = [
        np.asarray(
            curves(
                model.problem,
                jnp.asarray(flat_z[i, : model.n_u]),
                jnp.asarray(flat_y[i]),
                model.smoothing,
                obs,
            )
        )
        for i in pick
    ]
    sig = np.asarray(obs.sigmas)
    base = np.array(
        [
            np.min(sig[:, i][np.isfinite(sig[:, i])]) if np.isfinite(sig[:, i]).any() else np.nan
            for i in range(sig.shape[1])
        ]
    )
    noise = np.tile(base, (len(pick), 1))
    for j, s in enumerate(model.noise_signals):
        i = model.problem.signals.index(s)
        noise[:, i] = model.stated_sigma[s] * np.exp(flat_z[pick, model.n_u + j])
    return np.stack(out), noise


__all__ = [
    "PRIOR_SIGMA",
    "SHIFT_PRIOR",
    "NOISE_PRIOR_SIGMA",
    "CHECKPOINT",
    "R_HAT_MAX",
    "HDI_PROB",
    "default_priors",
    "load_priors",
    "Model",
    "build",
    "PosteriorResult",
    "posterior",
    "start",
    "read_draws",
    "predictive_curves",
]
