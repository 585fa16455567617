"""A measured patient as it comes (issue 14): several devices on their own clocks, irregular
beats with an ectopic one, transducer drift, missing samples, Doppler velocity. Checked
against what the synthetic patient was made with (its truth.json), not against the code's
own output: the beats against the known beat times, the clock offset against the true
one, the several-heart-rate residuals against single-rate residuals of the same beats,
the baselines against a least-squares fit done here.
"""

import json
import os

import jax.numpy as jnp
import numpy as np
import pytest

import cvsjax
from cvsjax.data import load_csv, write_csv
from cvsjax.patient import load_patient
from identification.problem import batched, project_off
from identification.recording import arrange, baseline_estimates, prepare_recording
from identification.results import Outcome, misfit
from identification.synth import SourceSpec, parse_source, write_synthetic_patient

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRUE = {"Ks": 0.03886, "omega": 29.99, "D": 10.61, "Amax": 0.9324, "dc": 0.1578,
        "Ees_lvf": 1.81, "HR": 72.0}  # fmt: skip
CLOCK = -104.5
"""The echo machine's clock reads true time + 104.5 s."""


@pytest.fixture(scope="module")
def patient_dir(tmp_path_factory):
    """A 10 s synthetic recording: a catheter (P_lv, P_ao, ECG at 250 Hz; P_lv drifting)
    and an echo machine on its own clock (v_mt at 150 Hz with 3 % of its samples missing,
    A_mt at 30 frames/s, its own ECG), covering an overlapping window; one ectopic beat."""
    out = tmp_path_factory.mktemp("patient")
    sources = [
        SourceSpec("catheter", {"P_lv": 250.0, "P_ao": 250.0, "ECG": 250.0}),
        SourceSpec("echo", {"v_mt": 150.0, "ECG": 150.0, "A_mt": 30.0}, clock_offset=CLOCK,
                   window=(0.5, 9.8), dropout=0.03),
    ]  # fmt: skip
    params = cvsjax.with_values(cvsjax.preset("imi"), **TRUE)
    write_synthetic_patient(out, params, sources, duration=10.0, ectopic=(5,), seed=4,
                            drift={"P_lv": 0.3}, offset={"P_lv": -2.0}, beats="each")  # fmt: skip
    return out


@pytest.fixture(scope="module")
def truth(patient_dir):
    return json.loads((patient_dir / "truth.json").read_text())


def test_beats_are_the_synthetic_beats(patient_dir, truth):
    arr = arrange(load_patient(patient_dir / "patient.toml"), "each")
    cath = arr.source_timing("catheter").beats
    r_true = np.array(truth["r_peaks"])
    assert cath.method == "ECG R peaks"
    # every R peak within 2 ms of the truth (the ectopic beat's wide QRS within 5 ms),
    # none missed, none extra
    assert cath.onsets.size == r_true.size
    ectopic = truth["ectopic_beat_starts"][0] + truth["ecg_lag"]
    k = int(np.argmin(np.abs(r_true - ectopic)))
    normal = np.arange(r_true.size) != k
    np.testing.assert_allclose(cath.onsets[normal], r_true[normal], atol=2e-3)
    assert abs(cath.onsets[k] - r_true[k]) < 5e-3
    # the ectopic (premature) beat, the one it cut short and the one after its pause
    assert [i for i, ok in enumerate(cath.accepted) if not ok] == [k - 1, k, k + 1]
    assert arr.used == tuple(i for i in range(cath.accepted.size) if i not in (k - 1, k, k + 1))
    # each beat simulated at its own RR interval, the reference's
    np.testing.assert_allclose(arr.heart_rates, 60.0 / np.diff(r_true)[list(arr.used)],
                               rtol=1e-2)  # fmt: skip


def test_the_echo_clock_is_found_from_its_rr_intervals(patient_dir):
    arr = arrange(load_patient(patient_dir / "patient.toml"), "ensemble")
    echo = arr.source_timing("echo")
    assert echo.how == "RR intervals matched"
    assert abs(echo.clock_offset - CLOCK) < 5e-3
    assert arr.reference == "catheter"


def test_missing_samples_are_left_out_not_filled(patient_dir):
    patient = load_patient(patient_dir / "patient.toml")
    echo = patient.sources[1].data
    area = echo.signals["A_mt"]
    assert 0.15 < np.mean(np.isfinite(area)) < 0.25  # 30 of 150 rows
    arr = arrange(patient, "ensemble")
    i = arr.signals.index("A_mt")
    used = np.isfinite(np.asarray(arr.observations.sigmas)[:, i])
    r = arr.rows[i]
    ix = arr.index[0][r]
    # exactly the finite samples within the used beats are compared
    assert used.sum() == np.isfinite(area[ix]).sum()


def _single_beat_observations(obs, g):
    return type(obs)(
        t=obs.t[g : g + 1], values=obs.values[g : g + 1], sigmas=obs.sigmas[g : g + 1],
        heart_rates=obs.heart_rates[g : g + 1], baseline=obs.baseline[:, g : g + 1],
        scalar_values=obs.scalar_values, scalar_sigmas=obs.scalar_sigmas,
    )  # fmt: skip


def test_several_heart_rates_are_single_rate_fits_of_the_same_beats(patient_dir):
    """The objective of a fit of several beats, each at its own RR, is the sum of the
    objectives of single-rate fits of each beat alone (residuals equal, beat by beat)."""
    patient = load_patient(patient_dir / "patient.toml")
    patient = type(patient)(**{**vars(patient), "sources": tuple(
        type(s)(**{**vars(s), "baseline": {}}) for s in patient.sources)})  # fmt: skip
    names = ("Ks", "Ees_lvf")
    setup = prepare_recording(patient, cvsjax.preset("imi"), names, beats="each")
    obs, problem = setup.observations, setup.problem
    n_groups = obs.heart_rates.shape[0]
    assert n_groups >= 5 and np.ptp(np.asarray(obs.heart_rates)) > 2.0  # really several rates
    u = jnp.asarray(setup.u0 + np.r_[0.05, -0.03, 0.01, -0.02])[None]
    y0 = jnp.asarray(setup.y0)[None]
    r_all, (y_all, ok_all) = batched().residuals(problem, u, y0, obs, cvsjax.Smoothing())
    assert bool(ok_all[0])
    r_all = np.asarray(r_all[0]).reshape(np.asarray(obs.values).shape)
    picked = [0, n_groups // 2, n_groups - 1]
    for g in picked:
        one = _single_beat_observations(obs, g)
        y1 = jnp.asarray(setup.y0[:12])[None]
        r1, (_, ok1) = batched().residuals(problem, u, y1, one, cvsjax.Smoothing())
        assert bool(ok1[0])
        np.testing.assert_allclose(np.asarray(r1[0]).reshape(one.values.shape)[0], r_all[g],
                                   rtol=1e-4, atol=1e-4)  # fmt: skip


def test_baselines_are_linear_least_squares_and_projected_off(patient_dir):
    arr = arrange(load_patient(patient_dir / "patient.toml"), "each")
    i = arr.signals.index("P_lv")
    obs = arr.observations
    values = np.asarray(obs.values)
    sigmas = np.asarray(obs.sigmas)
    # a model that is the data less a known line: the estimate is that line
    r = arr.rows[i]
    t_abs = np.zeros(values.shape[::2][:1] + values.shape[2:])
    for g in range(values.shape[0]):
        ix = arr.index[g][r]
        t_abs[g, : ix.size] = load_patient(patient_dir / "patient.toml").sources[r].data.t[ix]
    centre, half = arr.t_mid["P_lv"]
    model = values.copy()
    model[:, i] -= 1.7 + 0.4 * (t_abs - centre)
    est = baseline_estimates(arr, None, model, s2=1.0)["P_lv"]
    assert est["offset"] == pytest.approx(1.7, abs=1e-9)
    assert est["slope"] == pytest.approx(0.4, abs=1e-9)
    # the projected residuals of that model hold nothing of the line
    w = np.where(np.isfinite(sigmas), 1 / sigmas, 0.0)
    res = np.asarray(project_off(jnp.asarray((model - values) * w), obs.baseline))
    assert np.max(np.abs(res[:, i])) < 1e-9


def test_coarse_sampling_is_refused_naming_the_rate(tmp_path):
    data = load_csv(os.path.join(ROOT, "data", "imi_a_clean.csv"))
    coarse = tmp_path / "coarse.csv"
    keep = slice(None, None, 62)  # 500 Hz -> ~8 samples per beat
    write_csv(coarse, data.t[keep], {s: v[keep] for s, v in data.signals.items()})
    (tmp_path / "coarse.json").write_text(json.dumps({"scalars": {"HR": 60.0}}))
    from identification.fit import fit

    with pytest.raises(ValueError, match=r"coarse\.csv: 'P_lv' is sampled at 8.06 Hz .*"
                       r"at least 40 Hz"):  # fmt: skip
        fit(load_csv(coarse), cvsjax.preset("imi"), ["Ks"], progress=False)


def test_a_converged_fit_far_above_the_noise_is_a_misfit():
    ok = Outcome("converged", "")
    assert misfit(ok, {"P_lv": 2.0}, {"P_lv": 1.5}, {"P_lv": 120.0}) == ok
    bad = misfit(ok, {"P_lv": 40.0}, {"P_lv": 1.5}, {"P_lv": 120.0})
    assert bad.result == "misfit" and "26.7x the stated noise" in bad.detail
    unstated = misfit(ok, {"P_lv": 40.0}, {}, {"P_lv": 120.0})
    assert unstated.result == "misfit" and "33% of the signal's range" in unstated.detail
    assert misfit(Outcome("max_iter", "x"), {"P_lv": 40.0}, {}, {"P_lv": 1.0}).result == "max_iter"


@pytest.mark.parametrize("text, message", [
    ("catheter", "expected NAME:SIG@RATE"),
    ("echo:v_mt", "give the first signal a rate"),
    ("echo:v_mt@fast", "rate 'fast' is not a number"),
    ("echo:P_xx@100", "unknown signal 'P_xx'"),
    ("echo:v_mt@100:clock=soon", "clock='soon' is not a number"),
    ("echo:v_mt@100:speed=2", "unknown option 'speed'"),
])  # fmt: skip
def test_bad_synthetic_sources_are_named(text, message):
    with pytest.raises(ValueError, match=message):
        parse_source(text)


def test_a_source_parses():
    spec = parse_source("echo:v_mt@150,ECG,A_mt@30:clock=-104.5:window=1.3-11.2")
    assert spec.signals == {"v_mt": 150.0, "ECG": 150.0, "A_mt": 30.0}
    assert spec.clock_offset == -104.5 and spec.window == (1.3, 11.2)
