"""A recording fitted as the heart beat it (`beats = "chain"`, the default for a recording
with beat times): which samples are fitted, the residuals' Jacobian against central
differences, and, on a record made by the exact law (data/example_patient_no_ecg), the fit
against the record's truth, with the approximation `each` shown to be a misfit there."""

import dataclasses
import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import cvsjax
from cvsjax.io.patient import load_patient
from identification.fitting.fit import fit
from identification.fitting.problem import STARTS, batched
from identification.fitting.recording import CHAIN_MARGIN, arrange, prepare_recording
from identification.studies.synthetic import parse_source, write_synthetic_patient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIX = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
NO_ECG = os.path.join(ROOT, "data", "example_patient_no_ecg")


@pytest.fixture(scope="module")
def short_record(tmp_path_factory):
    """A 4 s chained record (smooth law, no noise): a catheter with an ECG and an echo
    without one on a clock stated 20 ms off; beat 2 premature."""
    out = tmp_path_factory.mktemp("chained")
    params = cvsjax.with_values(cvsjax.preset("imi"), HR=75.0)
    sources = [parse_source("catheter:P_lv@250,P_ao,ECG"),
               parse_source("echo:A_mt@50:clock=-0.05:stated=-0.03")]  # fmt: skip
    write_synthetic_patient(out, params, sources, duration=4.0, variability=0.04, ectopic=(2,),
                            noise=0.0, seed=2)  # fmt: skip
    return out, params


def test_auto_chains_a_recording_and_fits_only_the_chosen_beats(short_record):
    folder, _ = short_record
    patient = load_patient(folder / "patient.toml")
    arr = arrange(patient)
    assert arr.mode == "chain" and arr.plan is not None
    beats = arr.source_timing("catheter").beats
    rejected = [k for k, ok in enumerate(beats.accepted) if not ok]
    assert rejected and not set(rejected) & set(arr.used)
    rr = np.diff(beats.onsets)
    n = rr.size
    plan = arr.plan
    np.testing.assert_allclose(np.asarray(plan.rr)[:n], rr)  # every beat, rejected ones too
    margin = CHAIN_MARGIN * np.median(rr)
    starts = np.asarray(plan.starts)[:n]
    t = np.asarray(arr.observations.t)[0, 0]  # the catheter's samples, reference clock
    fitted = np.isfinite(np.asarray(arr.observations.sigmas)[0, 0])
    k = np.searchsorted(starts, t, side="right") - 1
    assert np.all(np.isin(k[fitted], arr.used))
    assert np.all(t[fitted] >= starts[0] + margin) and np.all(t[fitted] < starts[-1] + rr[-1])
    every = arrange(dataclasses.replace(patient, fit_beats="all"))
    assert set(every.used) == set(range(n))
    fewer = arrange(dataclasses.replace(patient, exclude=(arr.used[0],)))
    assert fewer.used == arr.used[1:]


@pytest.fixture(scope="module")
def setup(short_record):
    folder, params = short_record
    patient = dataclasses.replace(load_patient(folder / "patient.toml"), fit_run_in=True)
    return prepare_recording(patient, params, ("Ks", "Ees_lvf"))


def test_the_model_at_the_truth_reproduces_the_chained_record(setup):
    """Noise-free data made by chaining beats (from a steady state 10 s before the record)
    against the fit's chain (from the run-in's steady state at the record's first beats):
    at the truth only the start state's memory is left, a fraction of a mmHg."""
    calls = batched(STARTS)
    u = jnp.asarray(setup.u0)[None]
    r, (_, ok) = calls.residuals(setup.problem, u, jnp.asarray(setup.y0)[None],
                                 setup.observations, cvsjax.Smoothing())  # fmt: skip
    assert bool(ok[0])
    sigmas = np.asarray(setup.observations.sigmas)
    fitted = np.isfinite(sigmas[0, 0])
    p_lv = (
        np.asarray(r[0])[: sigmas.size].reshape(sigmas.shape)[0, 0][fitted] * sigmas[0, 0][fitted]
    )
    assert np.sqrt(np.mean(p_lv**2)) < 0.5, np.sqrt(np.mean(p_lv**2))  # mmHg, of a 100 range


def test_the_jacobian_is_the_residuals_central_differences(setup):
    """Both parameters, both shifts (the echo's moves samples between beats), the run-in's
    RR interval (through the run-in's steady state) and the start volumes."""
    calls = batched(STARTS)
    problem, obs, sm = setup.problem, setup.observations, cvsjax.Smoothing()
    starts = ("start_V_lv", "start_V_ao", "start_V_vc", "start_V_rv", "start_V_pa")
    assert problem.labels == ("Ks", "Ees_lvf", "shift_catheter", "shift_echo", "run_in", *starts)
    u = np.asarray(setup.u0, float)
    u[3] = 0.012  # the echo's shift: its stated clock is 20 ms off
    u[5:] = [3.0, -2.0, 10.0, -5.0, 4.0]  # ml
    r0, (y_star, _) = calls.residuals(problem, jnp.asarray(u)[None], jnp.asarray(setup.y0)[None],
                                      obs, sm)  # fmt: skip
    _, jac, _ = calls.jacobian(problem, jnp.asarray(u)[None], y_star, obs, sm)
    jac = np.asarray(jac[0])
    for j, h in enumerate([1e-3, 1e-3, 2e-5, 2e-5, 1e-3, 0.1, 0.1, 0.1, 0.1, 0.1]):
        up, down = u.copy(), u.copy()
        up[j] += h
        down[j] -= h
        r_up = np.asarray(calls.residuals(problem, jnp.asarray(up)[None], y_star, obs, sm)[0][0])
        r_dn = np.asarray(calls.residuals(problem, jnp.asarray(down)[None], y_star, obs, sm)[0][0])
        fd = (r_up - r_dn) / (2 * h)
        scale = np.max(np.abs(fd))
        assert scale > 0, problem.labels[j]
        err = np.max(np.abs(jac[:, j] - fd))
        assert err < 2e-2 * scale, (problem.labels[j], err, scale)


def test_the_native_jacobian_of_the_chain_is_the_xla_rodas4s(short_record, setup):
    """The chained record's residual Jacobian on NativeRodas4 (the smooth law's default on
    the CPU: the setup above) against the XLA Rodas4's at the same point: the same discrete
    derivative, to the integrators' round-off."""
    folder, params = short_record
    assert type(setup.problem.solver) is cvsjax.NativeRodas4
    patient = dataclasses.replace(load_patient(folder / "patient.toml"), fit_run_in=True)
    xla = prepare_recording(patient, params, ("Ks", "Ees_lvf"), solver=cvsjax.Rodas4())
    calls, sm = batched(STARTS), cvsjax.Smoothing()
    u = jnp.asarray(setup.u0)[None]
    jacobians = []
    for s in (setup, xla):
        r, (y_star, _) = calls.residuals(s.problem, u, jnp.asarray(s.y0)[None], s.observations, sm)
        jacobians.append(np.asarray(calls.jacobian(s.problem, u, y_star, s.observations, sm)[1][0]))
    native, reference = jacobians
    for j, label in enumerate(setup.problem.labels):
        scale = np.max(np.abs(reference[:, j]))
        err = np.max(np.abs(native[:, j] - reference[:, j]))
        assert scale > 0 and err < 1e-4 * scale, (label, err, scale)


@pytest.mark.slow  # ~4 min: two six-parameter fits of a 14-beat record
def test_a_chained_exact_law_record_is_fitted_and_each_is_a_misfit():
    """The exact law at rtol 1e-8, RR variability, an ectopic beat, the echo without an ECG
    on a clock stated 37 ms off: the default mode recovers all six parameters inside their
    95 % intervals, the echo clock within 5 ms and the drift within 20 %; `each` (every beat
    its own steady state) is structured where the chain is not, and ends as a misfit."""
    truth = json.loads(open(os.path.join(NO_ECG, "truth.json")).read())
    patient = load_patient(os.path.join(NO_ECG, "patient.toml"))
    res = fit(patient, cvsjax.preset("imi"), SIX, progress=False)
    assert res.result == "converged", res.detail
    assert res.arrangement.mode == "chain"
    for n in SIX:
        lo, hi = res.ci95[n]
        assert lo <= truth["parameters"][n] <= hi, (n, truth["parameters"][n], lo, hi)
    clock = res.recording["clock_offsets"]["echo"]["clock_offset"]
    assert abs(clock - truth["sources"]["echo"]["clock_offset"]) < 5e-3
    slope = res.recording["baselines"]["P_lv"]["slope"]
    true_slope = truth["sources"]["catheter"]["baselines"]["P_lv"]["slope"]
    assert abs(slope / true_slope - 1) < 0.2
    each = fit(patient, cvsjax.preset("imi"), SIX, beats="each", progress=False)
    assert each.result == "misfit", (each.result, each.structure["signals"])


def test_a_single_beat_without_sidecar_fits_at_the_given_heart_rate(tmp_path):
    """One beat of noise-free curves made by the exact law (not the fit's smooth law), 1 s
    at 500 Hz in a CSV with no sidecar: fewer than two beats, so the fit takes its period
    from --set HR, says so, and recovers the parameters that made it within 3 %."""
    from cvsjax.cli import main
    from cvsjax.io.data import write_csv

    true = {"Ks": 0.046, "dc": 0.18}
    params = cvsjax.with_values(cvsjax.preset("imi"), HR=60.0, **true)
    sol = cvsjax.simulate(params, valve_law="exact", n_points=501, tol=1e-8, max_beats=200)
    keep = slice(0, 500)  # 1 s at 500 Hz (the beat's last sample is the next one's first)
    write_csv(tmp_path / "beat.csv", sol.t[keep],
              {s: sol[s][keep] for s in ("P_lv", "P_ao", "P_pu", "Q_mt")})  # fmt: skip
    out = tmp_path / "fit"
    status = main(["fit", str(tmp_path / "beat.csv"), "--preset", "imi", "--set", "HR=60",
                   "--fit", "Ks,dc", "--out", str(out)])  # fmt: skip
    fitted = json.loads((out / "fit.json").read_text())
    assert status == 0, fitted["detail"]
    for n, v in true.items():
        assert abs(fitted["estimates"][n] / v - 1) < 0.03, (n, fitted["estimates"][n], v)
    assert fitted["recording"]["beats"]["mode"] == "record"
    assert "--set HR (fewer than two beats" in fitted["recording"]["beats"]["heart_rate_from"]
