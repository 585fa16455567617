"""Posteriors by NUTS: the sampler on problems whose posterior is known exactly, the custom
gradient against finite differences, resume after a kill, priors and their transforms; a
short real run on the README's patient (slow)."""

import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

import cvsjax
from cvsjax.io.data import load_csv
from identification.bayes.nuts import Likelihood, axis_corrected, log_density_fn, sample
from identification.bayes.posterior import build, default_priors, load_priors
from identification.distributions import ConfigError, Distribution

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class LinearGaussian:
    """y = A x + noise (sigma), prior x ~ N(m0, s0^2 I): the posterior is Gaussian with
    precision A^T A / sigma^2 + I / s0^2. Two of the three columns nearly collinear (a
    correlation of ~0.99, like omega and D)."""

    def __init__(self, seed=0, d=3, n=20, sigma=0.5, m0=0.0, s0=3.0):
        rng = np.random.default_rng(seed)
        a = rng.normal(size=(n, d))
        a[:, 1] = a[:, 0] + 0.1 * a[:, 1]
        self.a, self.sigma, self.m0, self.s0 = a, sigma, m0, s0
        self.b = a @ np.array([1.0, -0.5, 2.0]) + sigma * rng.normal(size=n)
        precision = a.T @ a / sigma**2 + np.eye(d) / s0**2
        self.cov = np.linalg.inv(precision)
        self.mean = self.cov @ (a.T @ self.b / sigma**2 + m0 / s0**2)

    def sums(self, z, y):
        r = (z @ self.a.T - self.b) / self.sigma
        grad = 2 * r @ self.a / self.sigma
        return (r**2).sum(1, keepdims=True), grad[:, None, :], np.ones(len(z), bool)

    def likelihood(self):
        return Likelihood(
            sums=self.sums,
            advance=lambda z, y: y + 1.0,
            counts=(len(self.b),),
            scale_index=(-1,),
            state_size=1,
        )

    def log_prior(self, z):
        return -0.5 * jnp.sum(((z - self.m0) / self.s0) ** 2)

    def starts(self, chains, seed=1):
        rng = np.random.default_rng(seed)
        return self.mean + rng.normal(size=(chains, 3)) @ np.linalg.cholesky(self.cov).T


def _run(problem, **kw):
    options = dict(warmup=100, draws=400, seed=3, block=20, progress=False)
    options.update(kw)
    return sample(
        problem.likelihood(),
        problem.log_prior,
        problem.starts(4),
        np.zeros((4, 1)),
        problem.cov,
        **options,
    )


@pytest.fixture(scope="module")
def linear_chains():
    problem = LinearGaussian()
    return problem, _run(problem)


def test_nuts_recovers_the_exact_gaussian_posterior(linear_chains):
    import arviz as az

    problem, ch = linear_chains
    x = ch.positions.reshape(-1, 3)
    ess = float(np.min(az.ess(az.convert_to_dataset(ch.positions)).to_array()))
    assert ess > 400  # effective draws of the worst coordinate, of 1600
    sd = np.sqrt(np.diag(problem.cov))
    # Monte Carlo errors, each allowed 4.5 of its standard errors
    np.testing.assert_array_less(np.abs(x.mean(0) - problem.mean), 4.5 * sd / np.sqrt(ess))
    np.testing.assert_allclose(x.std(0), sd, rtol=4.5 / np.sqrt(2 * ess))
    exact = problem.cov / np.outer(sd, sd)
    fisher = np.arctanh(np.clip(np.corrcoef(x.T), -0.999999, 0.999999))
    off = ~np.eye(3, dtype=bool)
    np.testing.assert_array_less(
        np.abs(fisher - np.arctanh(np.where(off, exact, 0.0)))[off], 4.5 / np.sqrt(ess)
    )
    assert abs(exact[0, 1]) > 0.95  # the hard, correlated direction is checked
    assert ch.diverging.sum() == 0 and 0.6 < ch.accept.mean() < 0.98


def test_warm_start_state_follows_each_accepted_draw(linear_chains):
    _, ch = linear_chains
    # advance() adds 1 per draw: after warmup (100) the k-th kept draw has y = 101 + k
    np.testing.assert_array_equal(ch.states[:, :, 0], np.tile(101.0 + np.arange(400), (4, 1)))


def test_axis_correction_keeps_a_gaussian_and_measures_a_flat_axis():
    """A Gaussian's Laplace covariance is kept (its fall at +-1 sd is a Gaussian's); along
    an axis whose residual is quadratic (zero Gauss-Newton information, the prior's width)
    the width becomes the density's measured one."""
    problem = LinearGaussian(seed=4)
    got = axis_corrected(problem.likelihood(), problem.log_prior, problem.mean, np.zeros(1),
                         problem.cov)  # fmt: skip
    np.testing.assert_allclose(got, problem.cov, rtol=1e-8, atol=1e-12)

    c, s0 = 0.05, 10.0  # residuals x and c y^2 (sigma 1); prior N(0, s0^2) on y only

    def sums(z, y):
        r = np.stack([z[:, 0], c * z[:, 1] ** 2], axis=1)
        grad = 2 * np.stack([r[:, 0], r[:, 1] * 2 * c * z[:, 1]], axis=1)
        return (r**2).sum(1, keepdims=True), grad[:, None, :], np.ones(len(z), bool)

    lik = Likelihood(sums=sums, advance=lambda z, y: y, counts=(2,), scale_index=(-1,),
                     state_size=1)  # fmt: skip
    laplace = np.diag([1.0, s0**2])  # Gauss-Newton at 0: information 1 in x, 0 in y
    got = axis_corrected(lik, lambda z: -0.5 * (z[1] / s0) ** 2, np.zeros(2), np.zeros(1), laplace)
    fall = 0.5 * (c * s0**2) ** 2 + 0.5  # the log density's fall at y = +-s0
    np.testing.assert_allclose(np.diag(got), [1.0, s0**2 / (fall / 0.5)], rtol=1e-10)
    assert abs(got[0, 1]) < 1e-12


def test_the_host_gradient_is_the_gradient_of_the_log_density():
    problem = LinearGaussian(seed=2)
    density = log_density_fn(problem.likelihood(), problem.log_prior, 3)
    z = jnp.asarray(problem.mean + 0.3)
    y = jnp.zeros(1)
    f = jax.vmap(density, in_axes=(0, None))
    g = jax.vmap(jax.grad(density), in_axes=(0, None))(z[None], y)[0]
    h = 1e-5
    fd = [(f((z + h * e)[None], y)[0] - f((z - h * e)[None], y)[0]) / (2 * h) for e in np.eye(3)]
    np.testing.assert_allclose(np.asarray(g), np.asarray(fd), rtol=1e-7)
    exact = -np.linalg.inv(problem.cov) @ (np.asarray(z) - problem.mean)
    np.testing.assert_allclose(np.asarray(g), exact, rtol=1e-9)


CHILD = """
import sys, time
import jax
jax.config.update("jax_enable_x64", True)
sys.path.insert(0, {tests!r})
import test_posterior as t
problem = t.LinearGaussian()
sums = problem.sums
problem.sums = lambda z, y: (time.sleep(0.002), sums(z, y))[1]  # slow enough to be killed
t._run(problem, checkpoint={path!r})
"""


def test_a_killed_run_resumes_to_the_same_draws(linear_chains, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    problem, ref = linear_chains
    path = tmp_path / "ck.npz"
    code = CHILD.format(tests=os.path.dirname(__file__), path=str(path))
    child = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT)
    done = 0
    try:
        for _ in range(1200):  # until a third of the draws are checkpointed, then kill -9
            time.sleep(0.1)
            if path.exists():
                with np.load(path) as f:
                    done = int(f["done"])
                if done >= 160 or child.poll() is not None:
                    break
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait()
    assert 0 < done < 500, done
    again = _run(LinearGaussian(), checkpoint=path, resume=True)
    np.testing.assert_array_equal(again.positions, ref.positions)
    np.testing.assert_array_equal(again.n_steps, ref.n_steps)
    np.testing.assert_array_equal(again.step_size, ref.step_size)
    with pytest.raises(ValueError, match="another run"):
        _run(LinearGaussian(), checkpoint=path, resume=True, seed=4)


def test_free_noise_scale_is_sampled_with_its_exact_posterior():
    """Known mean, unknown sigma: n residuals of sum of squares S at the stated sigma 1;
    with a flat prior on v = log sigma the posterior of sigma^-2 is Gamma(n / 2, S / 2)."""
    rng = np.random.default_rng(5)
    n, true_sigma = 50, 1.7
    e = true_sigma * rng.normal(size=n)
    s = float(e @ e)

    def sums(z, y):
        return np.full((len(z), 1), s), np.zeros((len(z), 1, 1)), np.ones(len(z), bool)

    lik = Likelihood(sums=sums, advance=lambda z, y: y, counts=(n,), scale_index=(0,), state_size=1)
    sd = 1 / math.sqrt(2 * n)
    z0 = np.log(math.sqrt(s / n)) + sd * rng.normal(size=(4, 1))
    ch = sample(
        lik,
        lambda z: 0.0 * z[0],
        z0,
        np.zeros((4, 1)),
        np.array([[sd**2]]),
        warmup=100,
        draws=500,
        seed=0,
        block=20,
        progress=False,
    )
    precision = np.exp(-2 * ch.positions.reshape(-1))
    exact = stats.gamma(a=n / 2, scale=2 / s)
    for q in (0.1, 0.5, 0.9):
        assert np.quantile(precision, q) == pytest.approx(exact.ppf(q), rel=0.05), q


# ---------------------------------------------- priors, transforms and the model's density


def test_priors_with_their_transforms_sample_the_prior():
    """With a likelihood of zero the draws are the prior's: checks the transforms'
    Jacobian terms (log for Ks, a logistic onto the support for dc and Amax)."""
    data = load_csv(os.path.join(ROOT, "data", "imi_a_clean.csv"))
    priors = {
        "dc": Distribution("uniform", (("high", 0.4), ("low", 0.05))),
        "Amax": Distribution("loguniform", (("high", 2.0), ("low", 0.5))),
    }
    model = build(data, cvsjax.preset("imi"), ("Ks", "dc", "Amax"), priors=priors)
    assert model.bounds == {"dc": (0.05, 0.4), "Amax": (0.5, 2.0)}
    d = len(model.labels)  # Ks, dc, Amax, shift

    def sums(z, y):
        return np.zeros((len(z), 1)), np.zeros((len(z), 1, d)), np.ones(len(z), bool)

    lik = Likelihood(
        sums=sums, advance=lambda z, y: y, counts=(1.0,), scale_index=(-1,), state_size=1
    )
    z0 = np.zeros((4, d)) + np.array([math.log(0.05), 0.0, 0.0, 0.0])
    ch = sample(
        lik,
        model.log_prior,
        z0,
        np.zeros((4, 1)),
        np.diag([0.25, 1.0, 1.0, 0.0025]),
        warmup=100,
        draws=1000,
        seed=1,
        block=50,
        progress=False,
    )
    v = model.values(ch.positions)
    assert set(v) == {"Ks", "dc", "Amax", "shift"}
    ks = stats.kstest
    assert ks(np.log(v["Ks"].ravel() / 0.05), stats.norm(0, 0.5).cdf).statistic < 0.05
    assert ks(v["dc"].ravel(), stats.uniform(0.05, 0.35).cdf).statistic < 0.05
    assert ks(np.log(v["Amax"].ravel()), stats.uniform(np.log(0.5), np.log(4)).cdf).statistic < 0.05
    assert ks(v["shift"].ravel(), stats.norm(0, 0.05).cdf).statistic < 0.05


def test_default_priors_are_centred_on_the_preset():
    p = cvsjax.preset("imi")
    pri = default_priors(p, ("Ks", "dc"))
    assert pri["Ks"] == Distribution("lognormal", (("median", p.Ks), ("sigma", 0.5)))
    assert pri["dc"].kind == "uniform" and pri["dc"].support == (0.0, 1.0)


def test_priors_file_is_read_and_checked(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text(
        '[priors]\nKs = { dist = "normal", mean = 0.04, std = 0.01, low = 0.0, '
        'high = 0.1 }\n[noise]\nP_lv = { dist = "lognormal", median = 2, sigma = 1 }\n'
    )
    priors, noise = load_priors(f)
    assert priors["Ks"].support == (0.0, 0.1) and set(noise) == {"P_lv"}
    data = load_csv(os.path.join(ROOT, "data", "imi_a_noisy.csv"))
    model = build(data, cvsjax.preset("imi"), ("Ks",), priors=priors, noise=noise)
    assert model.labels == ("Ks", "shift", "sigma_P_lv")
    assert model.stated_sigma["P_lv"] == pytest.approx(
        json.load(open(os.path.join(ROOT, "data", "imi_a_noisy.json")))["noise"]["P_lv"]
    )
    with pytest.raises(ConfigError, match="'omega', which is not fitted"):
        build(data, cvsjax.preset("imi"), ("Ks",), priors={"omega": priors["Ks"]})


# ------------------------------------------------------------ the real model (slow)


@pytest.mark.slow
def test_posterior_command_on_the_readme_patient(tmp_path):
    """`cvsjax posterior` end to end, short chains, Q_mt's noise std sampled: every output
    file, the draws near the fit, the truth inside the 95 % intervals."""
    import arviz as az
    import pandas as pd

    from cvsjax.cli import main

    out = tmp_path / "post"
    argv = ["posterior", os.path.join(ROOT, "data", "imi_a_noisy.csv"), "--preset", "imi",
            "--fit", "Ks,omega,D,Amax,dc,Ees_lvf", "--chains", "2", "--warmup", "30",
            "--draws", "30", "--noise-unknown", "Q_mt", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    for name in ("trace.png", "pair.png", "predictive.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000, name
    idata = az.from_netcdf(out / "posterior.nc")
    assert dict(idata.posterior.sizes) == {"chain": 2, "draw": 30}
    assert {"diverging", "n_steps", "lp"} <= set(idata.sample_stats.data_vars)
    table = pd.read_csv(out / "posterior.csv", index_col=0)
    assert list(table.columns) == ["mean", "sd", "hdi_3%", "hdi_97%", "mcse_mean", "mcse_sd",
                                   "ess_bulk", "ess_tail", "r_hat"]  # fmt: skip
    summary = json.loads((out / "posterior.json").read_text())
    truth = json.load(open(os.path.join(ROOT, "data", "imi_a_noisy.truth.json")))["parameters"]
    for n in ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf"):
        lo, hi = summary["interval95"][n]
        # 60 draws: the interval is itself uncertain; widen it by half its width each side
        w = hi - lo
        assert lo - 0.5 * w <= truth[n] <= hi + 0.5 * w, (n, lo, hi, truth[n])
        assert abs(table.loc[n, "mean"] - summary["fit_estimates"][n]) < 2 * table.loc[n, "sd"]
    assert summary["draws"] == 30 and not (out / "posterior_checkpoint.npz").exists()
    # the sampled noise std of Q_mt against the one the synthetic data were made with
    stated = json.load(open(os.path.join(ROOT, "data", "imi_a_noisy.json")))["noise"]["Q_mt"]
    lo, hi = summary["interval95"]["sigma_Q_mt"]
    assert lo - 0.5 * (hi - lo) <= stated <= hi + 0.5 * (hi - lo), (lo, hi, stated)
    assert table.loc["sigma_Q_mt", "mean"] == pytest.approx(stated, rel=0.1)


@pytest.mark.slow
def test_the_model_log_density_gradient_matches_central_differences():
    """The sampler's gradient (host Jacobian through the custom JVP, reverse mode) against
    central differences of the log density computed from the fit's residuals directly, at
    tight tolerances (traced: the fit's compiled functions are reused). Slow (~4-7 min):
    the default suite checks the same custom JVP on a toy
    (`test_the_host_gradient_is_the_gradient_of_the_log_density`)."""
    from cvsjax.solve.solver import Rodas4
    from identification.bayes.nuts import log_density_fn
    from identification.fitting.problem import STARTS, batched

    six = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
    data = load_csv(os.path.join(ROOT, "data", "imi_a_clean.csv"))
    model = build(data, cvsjax.preset("imi"), six, tol=1e-11,
                  solver=Rodas4(rtol=1e-10, atol=1e-10))  # fmt: skip
    truth = json.load(open(os.path.join(ROOT, "data", "imi_a_clean.truth.json")))["parameters"]
    z = np.concatenate([model.problem.transform.to_u([truth[n] for n in six]), [0.0]])
    z = z + 0.01 * np.array([1, -1, 1, -1, 1, -1, 0.1])  # off the optimum: a real gradient
    p = model.problem.params_at(z)  # the warm start: the smooth law, as the likelihood
    y = np.asarray(cvsjax.simulate(p, valve_law="smooth", tol=1e-10, max_beats=400).y_start)
    density = log_density_fn(model.likelihood(), model.log_prior, len(z))
    grad = jax.vmap(jax.grad(density))(jnp.asarray(z[None]), jnp.asarray(y[None]))[0]
    residuals = batched(STARTS).residuals

    def log_density(v):
        r, _ = residuals(model.problem, jnp.asarray(v[None]), jnp.asarray(y[None]),
                         model.setup.observations, model.smoothing)  # fmt: skip
        return -0.5 * float(np.sum(np.asarray(r) ** 2)) + float(model.log_prior(jnp.asarray(v)))

    h = 1e-5
    fd = np.array([(log_density(z + h * e) - log_density(z - h * e)) / (2 * h)
                   for e in np.eye(len(z))])  # fmt: skip
    np.testing.assert_allclose(np.asarray(grad), fd, rtol=1e-5, atol=1e-5 * np.abs(fd).max())


def test_the_sampler_integrator_moves_the_log_likelihood_by_little():
    """The log likelihood the sampler uses (`sampler_solver()`, rtol 1e-5) against a tight
    integration (rtol 1e-9, steady state 1e-10) at points around the truth of the README's
    patient: far below the changes of order 1 that set the posterior's width."""
    from cvsjax.solve.solver import Rodas4
    from identification.bayes.posterior import SAMPLER_RTOL, sampler_solver
    from identification.fitting.problem import STARTS, batched

    six = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
    data = load_csv(os.path.join(ROOT, "data", "imi_a_noisy.csv"))
    fast = build(data, cvsjax.preset("imi"), six)
    assert fast.problem.solver == sampler_solver() and SAMPLER_RTOL == 1e-5
    tight = build(data, cvsjax.preset("imi"), six, tol=1e-10,
                  solver=Rodas4(rtol=1e-9, atol=1e-9))  # fmt: skip
    truth = json.load(open(os.path.join(ROOT, "data", "imi_a_noisy.truth.json")))["parameters"]
    z0 = np.concatenate([fast.problem.transform.to_u([truth[n] for n in six]), [0.0]])
    y = np.asarray(cvsjax.simulate(fast.problem.params_at(z0), valve_law="smooth",
                                   solver=Rodas4()).y_start)  # fmt: skip
    residuals = batched(STARTS).residuals
    rng = np.random.default_rng(0)
    moved = []
    for z in z0 + 0.003 * rng.standard_normal((3, len(z0))):
        chi2 = []
        for m in (fast, tight):
            r, _ = residuals(m.problem, jnp.asarray(z[None]), jnp.asarray(y[None]),
                             m.setup.observations, m.smoothing)  # fmt: skip
            chi2.append(float(np.sum(np.asarray(r) ** 2)))
        moved.append(0.5 * abs(chi2[0] - chi2[1]))
    assert max(moved) < 0.05, moved


def test_laplace_in_values_and_departures_from_it():
    """`PosteriorResult.laplace` maps the z covariance to the labels' values (delta method):
    against the moments of Gaussian z draws pushed through the transforms; `departures`
    names exactly the labels whose draws are wider, or shifted, by more than `DEPARTS`."""
    from identification.bayes.posterior import PosteriorResult
    from identification.bayes.posterior_plots import DEPARTS, departures

    data = load_csv(os.path.join(ROOT, "data", "imi_a_noisy.csv"))
    model = build(data, cvsjax.preset("imi"), ("Ks", "dc"))
    assert model.labels == ("Ks", "dc", "shift")
    z_opt = np.concatenate([model.problem.transform.to_u([0.04, 0.16]), [0.0]])
    sd = np.array([0.01, 0.02, 1e-4])
    corr = np.array([[1.0, 0.6, 0.0], [0.6, 1.0, -0.3], [0.0, -0.3, 1.0]])
    cov = sd[:, None] * corr * sd[None, :]
    rng = np.random.default_rng(3)

    def result_of(z):
        draws = {n: v.reshape(4, -1) for n, v in model.values(z).items()}
        return PosteriorResult(model=model, labels=model.labels, draws=draws, chains=None,
                               fit=None, z_start=z_opt[None], laplace_z=z_opt,
                               laplace_cov_z=cov, seconds=0.0)  # fmt: skip

    z = rng.multivariate_normal(z_opt, cov, size=8000)
    res = result_of(z)
    mean, cov_values = res.laplace()
    x = np.stack([res.draws[n].reshape(-1) for n in model.labels], axis=1)
    se = np.sqrt(np.diag(cov_values) / len(x))  # Monte Carlo standard error of the means
    assert np.all(np.abs([mean[n] for n in model.labels] - x.mean(axis=0)) < 4 * se)
    np.testing.assert_allclose(np.sqrt(np.diag(cov_values)), x.std(axis=0), rtol=0.04)
    np.testing.assert_allclose(np.corrcoef(x.T), cov_values / np.sqrt(
        np.outer(np.diag(cov_values), np.diag(cov_values))), atol=0.05)  # fmt: skip
    assert departures(res) == {}
    wide = z_opt + (z - z_opt) * np.array([1.0, 1 + 2 * DEPARTS, 1.0])
    assert set(departures(result_of(wide))) == {"dc"}
    shifted = z + np.array([0.0, 0.0, 2 * DEPARTS * sd[2]])
    assert set(departures(result_of(shifted))) == {"shift"}


def test_chains_that_disagree_are_said_to_be_not_converged():
    """R-hat above 1.01 (chains about different means) gives the warning the summary and
    pair.png show, naming the worst label; chains of one distribution give none."""
    import arviz as az

    from identification.bayes.posterior import PosteriorResult

    rng = np.random.default_rng(0)
    same = {"Ks": rng.normal(size=(4, 300)), "dc": rng.normal(size=(4, 300))}
    apart = {**same, "dc": same["dc"] + np.arange(4)[:, None]}
    res = PosteriorResult(*([None] * 9))
    assert res.not_converged(az.summary(az.from_dict(posterior=same))) is None
    warning = res.not_converged(az.summary(az.from_dict(posterior=apart)))
    assert warning.startswith("not converged: R-hat") and "on dc" in warning


def test_a_process_started_on_one_core_is_refused_not_left_waiting():
    """XLA sizes its CPU pool from the cores allowed when JAX starts; with one thread the
    sampler's model call would wait on itself forever (docs/posterior.md, Threads), so
    `check_threads` refuses with a message that says what to do."""
    import subprocess
    import sys

    code = ("import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
            "from identification.bayes.nuts import check_threads; check_threads()")  # fmt: skip
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert run.returncode != 0
    assert "XLA's CPU thread pool has 1 thread" in run.stderr
    assert "at least 2 cores" in run.stderr
