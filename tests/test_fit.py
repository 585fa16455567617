"""Identification: fits of shipped synthetic patients recover their true parameters."""

import json
import math
import os

import numpy as np
import pytest

import cvsjax
from cvsjax.io.data import load_csv

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.path.join(ROOT, "data")
SIX = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")


def _patient(name):
    data = load_csv(os.path.join(DATA, f"{name}.csv"))
    with open(os.path.join(DATA, f"{name}.truth.json")) as f:
        truth = json.load(f)["parameters"]
    return data, truth


def _start(truth, names, off=0.3):
    """Every start value 30 % off the truth, alternately above and below."""
    return {n: truth[n] * (1 + off if i % 2 == 0 else 1 - off) for i, n in enumerate(names)}


def _true_base(truth, fitted):
    """The imi preset with the patient's true values of the six parameters not fitted."""
    return cvsjax.with_values(cvsjax.preset("imi"), **{n: truth[n] for n in SIX if n not in fitted})


def test_transform_round_trip_and_bounds():
    from identification.fitting.problem import Transform

    tr = Transform.for_names(("Ks", "dc"))
    u = tr.to_u([0.05, 0.2])
    np.testing.assert_allclose(np.asarray(tr.to_theta(u)), [0.05, 0.2], rtol=1e-12)
    assert tr.to_u([0.05, 0.0])[1] > -10  # dc = 0 starts just inside its bound, finite
    with pytest.raises(ValueError, match="Ks = -1.0"):
        tr.to_u([-1.0, 0.2])
    with pytest.raises(ValueError, match="low < high"):
        Transform.for_names(("dc",), {"dc": (1.0, 0.5)})


def test_bad_fit_requests_are_named():
    from identification.fitting.fit import fit

    data, _ = _patient("imi_a_clean")
    p = cvsjax.preset("imi")
    with pytest.raises(ValueError, match="unknown parameter 'Kss'.*Ks"):
        fit(data, p, ["Kss"])
    with pytest.raises(ValueError, match="optimizer = 'newton'"):
        fit(data, p, ["Ks"], optimizer="newton")
    with pytest.raises(ValueError, match="'omega', which is not fitted"):
        fit(data, p, ["Ks"], start={"omega": 30.0})


@pytest.fixture(scope="module")
def clean_fit():
    from identification.fitting.fit import fit

    data, truth = _patient("imi_a_clean")
    result = fit(data, cvsjax.preset("imi"), SIX, start=_start(truth, SIX), progress=False)
    return result, truth


def test_clean_fit_recovers_six_parameters_within_1_percent(clean_fit):
    result, truth = clean_fit
    assert result.converged
    for n in SIX:
        assert result.estimates[n] == pytest.approx(truth[n], rel=0.01), n
    assert abs(result.estimates["shift"]) < 1e-4  # s; the data start at the beat start


def test_fit_result_json_has_the_documented_keys(clean_fit, tmp_path):
    result, _ = clean_fit
    path = tmp_path / "fit.json"
    result.save_json(path)
    out = json.loads(path.read_text())
    for key in ("estimates", "stderr", "ci95", "correlation", "rms", "converged", "iterations",
                "seconds"):  # fmt: skip
        assert key in out, key
    for n in SIX:
        lo, hi = out["ci95"][n]
        assert lo <= out["estimates"][n] <= hi
        assert out["correlation"][n][n] == pytest.approx(1.0)
    assert set(out["rms"]) == {"P_lv", "P_ao", "P_pu", "Q_mt", "A_mt"}


def test_fit_figure_is_written(clean_fit, tmp_path):
    from identification.fitting.fit import plot_fit

    result, _ = clean_fit
    plot_fit(result, tmp_path / "fit.png")
    assert (tmp_path / "fit.png").stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.parametrize("patient", ["imi_a_noisy", "imi_b_noisy"])
def test_noisy_fit_intervals_cover_the_truth(patient):
    """2 % noise: the 95 % interval holds the truth (allowing one miss in ten over the
    patients is the criterion; per patient we allow one of six), and a parameter
    reported to better than +-10 % is within 5 % of the truth."""
    from identification.fitting.fit import fit

    data, truth = _patient(patient)
    result = fit(data, cvsjax.preset("imi"), SIX, start=_start(truth, SIX), progress=False)
    assert result.converged
    inside = [result.ci95[n][0] <= truth[n] <= result.ci95[n][1] for n in SIX]
    assert sum(inside) >= 5, result.summary()
    for n in SIX:
        lo, hi = result.ci95[n]
        if (hi - lo) / 2 < 0.1 * result.estimates[n]:
            assert result.estimates[n] == pytest.approx(truth[n], rel=0.05), n


@pytest.mark.slow
def test_pressures_and_flows_identify_dc_over_amax_but_not_each():
    """Without A_mt the scaled R/L form depends on dc / Amax only (see data/README.md):
    the ratio is recovered, and the reported Amax-dc correlation is ~1."""
    from cvsjax.io.data import Dataset
    from identification.fitting.fit import fit

    data, truth = _patient("imi_a_clean")
    keep = ("P_lv", "P_ao", "P_pu", "Q_mt")
    data = Dataset(
        path=data.path, t=data.t, signals={s: data.signals[s] for s in keep},
        units={s: data.units[s] for s in keep}, noise={}, weights={}, scalars=data.scalars,
    )  # fmt: skip
    result = fit(data, cvsjax.preset("imi"), SIX, start=_start(truth, SIX), progress=False)
    ratio = result.estimates["dc"] / result.estimates["Amax"]
    assert ratio == pytest.approx(truth["dc"] / truth["Amax"], rel=1e-3)
    for n in ("Ks", "omega", "D", "Ees_lvf"):
        assert result.estimates[n] == pytest.approx(truth[n], rel=1e-3), n
    assert abs(result.correlation["Amax"]["dc"]) > 0.99
    assert math.isfinite(result.stderr["Amax"])


@pytest.mark.slow
def test_scalar_observations_alone_recover_two_parameters():
    """ESV and SV of a simulated patient (exact targets, 2 % sigma) determine Ees_lvf and
    dc: a fit of scalars alone, from 20 % off, returns the simulated values."""
    from cvsjax.io.data import scalar_dataset
    from identification.fitting.fit import fit

    base = cvsjax.preset("imi")
    truth = {"Ees_lvf": 1.6, "dc": 0.25}
    sol = cvsjax.simulate(cvsjax.with_values(base, **truth), tol=1e-8)
    m = cvsjax.metrics(sol)
    data = scalar_dataset({"ESV": m["ESV"], "SV": m["SV"], "HR": 60.0})
    start = {"Ees_lvf": 1.6 * 0.8, "dc": 0.25 * 1.2}
    result = fit(data, base, ("Ees_lvf", "dc"), start=start, progress=False)
    assert result.converged
    for n, v in truth.items():
        assert result.estimates[n] == pytest.approx(v, rel=1e-3), n
    assert all(math.isnan(result.stderr[n]) for n in truth)  # 2 observations, 2 unknowns


@pytest.mark.slow
@pytest.mark.parametrize("optimizer", ["optimistix", "adam", "lbfgs"])
def test_other_optimizers_lower_the_loss(optimizer):
    from identification.fitting.fit import fit

    data, truth = _patient("imi_a_clean")
    names = ("Ks", "Ees_lvf")
    result = fit(data, _true_base(truth, names), names, start=_start(truth, names, 0.1),
                 optimizer=optimizer, max_iter=6, progress=False)  # fmt: skip
    losses = [x for x in result.loss_history if math.isfinite(x)]
    assert len(losses) >= 2 and min(losses[1:]) < 0.5 * losses[0], losses


@pytest.mark.slow
def test_multistart_and_continuation_run_together():
    from identification.fitting.fit import fit

    data, truth = _patient("imi_a_clean")
    names = ("Ks", "Ees_lvf")
    result = fit(data, _true_base(truth, names), names, start=_start(truth, names, 0.2), starts=3,
                 continuation=(4.0,), progress=False)  # fmt: skip
    assert result.starts == 3 and 0 <= result.best_start < 3 and result.converged
    for n in names:
        assert result.estimates[n] == pytest.approx(truth[n], rel=0.02), n


# --- the LM loop's fault handling, on a toy problem r(u) = u - 1 (no model) ----------------


def _toy_lm(monkeypatch, residual_ok, jacobian_ok, max_iter=60, **loop):
    """Run fit's LM loop on r(u) = u - (1, 1) from u = 0, with residuals NaN where
    `residual_ok(u)` is False and the Jacobian NaN where `jacobian_ok(u)` is False."""
    import jax.numpy as jnp

    from identification.fitting import levenberg_marquardt as lm
    from identification.fitting.problem import Batched

    target = np.ones(2)

    def residuals(problem, us, y_guess, observations, smoothing):
        us = np.asarray(us)
        r = us - target
        ok = np.array([residual_ok(u) for u in us])
        return jnp.where(ok[:, None], r, np.nan), (y_guess, jnp.asarray(ok))

    def jacobian(problem, us, y_guess, observations, smoothing):
        r, (y, ok) = residuals(problem, us, y_guess, observations, smoothing)
        good = np.array([jacobian_ok(u) for u in np.asarray(us)])
        jac = np.where(good[:, None, None], np.eye(2)[None], np.nan)
        return r, jnp.asarray(jac), (y, ok)

    monkeypatch.setattr(lm, "batched", lambda axes: Batched(residuals, jacobian))
    run = lm.run_levenberg_marquardt(
        None, np.zeros((1, 2)), jnp.zeros((1, 12)), None, None, max_iter=max_iter, rtol=1e-10,
        progress=False, history=[], it0=0, record=lambda *a: None, **loop,
    )  # fmt: skip
    return run.us, run.losses, run.converged, run.info


def test_lm_reaches_the_toy_minimum(monkeypatch):
    us, losses, converged, _ = _toy_lm(monkeypatch, lambda u: True, lambda u: True)
    assert converged[0] and np.allclose(us[0], 1.0) and losses[0] < 1e-20


def test_lm_whose_every_trial_fails_is_not_converged(monkeypatch):
    start = lambda u: bool(np.all(u == 0.0))  # noqa: E731 - only the start evaluates
    us, losses, converged, info = _toy_lm(monkeypatch, start, lambda u: True)
    assert not converged[0]
    assert info.trial_failures[0] == info.iterations[0] > 0
    assert np.all(us[0] == 0.0) and np.isfinite(losses[0])


def test_lm_rejects_a_step_whose_jacobian_is_not_finite(monkeypatch):
    us, losses, converged, info = _toy_lm(monkeypatch, lambda u: True, lambda u: u[0] <= 0.5)
    assert info.gradient_failures[0] > 0
    assert np.isfinite(us).all() and np.isfinite(losses).all()  # nothing poisoned
    assert us[0, 0] <= 0.5 and not converged[0]  # it never kept a point past the fault


def test_lm_resumed_from_any_saved_iteration_ends_as_the_uninterrupted_run(monkeypatch, tmp_path):
    """The LM state saved after an iteration (to a file and back), picked at random points,
    continues to the same result, bit for bit, as the run never stopped."""
    from identification.fitting import levenberg_marquardt as lm

    states = []
    full = _toy_lm(monkeypatch, lambda u: True, lambda u: u[0] <= 0.9, save=states.append)
    assert len(states) >= 4
    path = tmp_path / "ck.npz"
    for k in np.random.default_rng(0).choice(len(states), 3, replace=False):
        lm.save_checkpoint(path, "key", 0, states[k])
        saved = lm.load_checkpoint(path, "key")
        resumed = _toy_lm(monkeypatch, lambda u: True, lambda u: u[0] <= 0.9, resume=saved)
        for a, b in zip(full[:3], resumed[:3]):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="belongs to another fit"):
        lm.load_checkpoint(path, "other")


@pytest.mark.slow  # three fits of ~1 min each (compilation)
def test_fit_killed_at_a_random_iteration_resumes_to_the_same_result(tmp_path):
    import json
    import signal
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    # omega, D and Amax at patient a's values: the three fitted can fit the curves (with
    # them at the preset's, the fit is a misfit, and the command exits 1)
    cmd = [sys.executable, "-m", "cvsjax.cli", "fit", "data/imi_a_clean.csv", "--preset", "imi",
           "--set", "omega=29.99", "--set", "D=10.61", "--set", "Amax=0.9324",
           "--fit", "Ks,dc,Ees_lvf", "--start", "Ks=0.05", "--starts", "2"]  # fmt: skip
    whole = subprocess.run([*cmd, "--out", str(tmp_path / "whole")], cwd=root,
                           capture_output=True, text=True, timeout=900)  # fmt: skip
    assert whole.returncode == 0, whole.stderr[-2000:]
    iterations = whole.stderr.count("  iteration ")
    assert iterations >= 2
    stop_after = int(np.random.default_rng().integers(1, iterations))  # a random point
    out = tmp_path / "killed"
    proc = subprocess.Popen([*cmd, "--out", str(out)], cwd=root, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True)  # fmt: skip
    seen = 0
    for line in proc.stderr:
        seen += line.startswith("  iteration ")
        if seen == stop_after:
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=60)
    assert (out / "fit_checkpoint.npz").exists() and not (out / "fit.json").exists()
    again = subprocess.run([*cmd, "--out", str(out), "--resume"], cwd=root,
                           capture_output=True, text=True, timeout=900)  # fmt: skip
    assert again.returncode == 0, again.stderr[-2000:]
    assert f"resuming from {out / 'fit_checkpoint.npz'}" in again.stderr
    a, b = (json.loads((d / "fit.json").read_text()) for d in (tmp_path / "whole", out))
    for key in ("estimates", "stderr", "iterations", "converged", "loss_history"):
        assert a[key] == b[key], key
    assert not (out / "fit_checkpoint.npz").exists()


@pytest.mark.slow  # ~50 s (two vmapped compilations, nine steady states at 1e-9)
def test_the_fit_jacobian_is_the_central_differences_of_its_residuals():
    """`Problem.residuals_and_jacobian` (one derivative pass: `steady_beat` at the samples'
    times, which the time shift and the period 60 / HR move along the flow) equals central
    differences of `Problem.residuals` in every column: two parameters, the heart rate
    (whose period ends the beat: its column was 4 % off before the beat's end time carried
    a derivative) and the time shift, on the IMI patient's five signals."""
    import jax.numpy as jnp

    from identification.fitting.problem import STARTS, batched, prepare

    data, _ = _patient("imi_a_noisy")
    tight = 1e-9
    setup = prepare(data, cvsjax.preset("imi"), ("Ees_lvf", "dc", "HR"), tol=tight,
                    solver=cvsjax.Rodas4(rtol=tight, atol=tight))  # fmt: skip
    problem, obs, smoothing = setup.problem, setup.observations, cvsjax.Smoothing()
    assert problem.labels[-2:] == ("HR", "shift")
    # off the start, with a shift that puts no sample on the wrap of tau = t - shift mod T
    u = jnp.asarray(setup.u0) + jnp.array([0.02, -0.05, 0.01, 0.0013])
    y_guess = jnp.asarray(problem.steady_state(u, jnp.asarray(setup.y0), smoothing).y_start)
    calls = batched(STARTS)
    r, jac, (_, ok) = calls.jacobian(problem, u[None], y_guess[None], obs, smoothing)
    # the Jacobian's residuals are the residuals, bit for bit (the derivative rule's primal
    # is the plain one: inside the derivative pass a beat takes other steps by round-off)
    r0, _ = calls.residuals(problem, u[None], y_guess[None], obs, smoothing)
    np.testing.assert_array_equal(np.asarray(r), np.asarray(r0))
    k, h = u.shape[0], 1e-5
    us = jnp.concatenate([u + h * jnp.eye(k), u - h * jnp.eye(k)])
    rs, (_, oks) = calls.residuals(problem, us, jnp.tile(y_guess, (2 * k, 1)), obs, smoothing)
    assert bool(ok[0]) and np.asarray(oks).all()
    rs = np.asarray(rs)
    fd, jac = ((rs[:k] - rs[k:]) / (2 * h)).T, np.asarray(jac[0])
    for j, label in enumerate(problem.labels):
        scale = np.abs(fd[:, j]).max()
        assert scale > 1.0, label
        assert np.abs(jac[:, j] - fd[:, j]).max() < 1e-4 * scale, label
