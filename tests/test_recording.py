"""A measured patient as it comes: several devices on their own clocks, irregular
beats with an ectopic one, transducer drift, missing samples, Doppler velocity. Checked
against what the synthetic patient was made with (its truth.json), not against the code's
own output: the beats against the known beat times, the clock offset against the true
one, the several-heart-rate residuals against single-rate residuals of the same beats,
the baselines against a least-squares fit done here.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cvsjax
from cvsjax.io.data import load_csv, write_csv
from cvsjax.io.patient import load_patient
from identification.fitting.problem import batched, project_off
from identification.fitting.recording import arrange, baseline_estimates, prepare_recording
from identification.fitting.results import Outcome, misfit
from identification.studies.synthetic import parse_source

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FITTED = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
CLOCK = -104.5
"""The example's echo machine's clock reads true time + 104.5 s."""


EXAMPLE = os.path.join(ROOT, "data", "example_patient")
"""The shipped measured patient (data/README.md): a catheter (P_lv, P_ao, ECG at 250 Hz,
both pressures drifting) and an echo machine on its own clock (v_mt at 150 Hz with 2 % of
its samples missing, A_mt at 30 frames/s, its own ECG) over an overlapping window; 72
beats/min with 4 % RR variability and one ectopic beat."""


@pytest.fixture(scope="module")
def patient_dir():
    import pathlib

    return pathlib.Path(EXAMPLE)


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
    assert 0.15 < np.mean(np.isfinite(area)) < 0.25  # 30 of 150 rows, less the dropouts
    assert 0.005 < np.mean(~np.isfinite(echo.signals["v_mt"])) < 0.05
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


@pytest.mark.slow  # ~65 s: a fit per heart rate; the default suite fits a record at one rate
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
    est = baseline_estimates(arr, model, s2=1.0)["P_lv"]
    assert est["offset"] == pytest.approx(1.7, abs=1e-9)
    assert est["slope"] == pytest.approx(0.4, abs=1e-9)
    # the projected residuals of that model hold nothing of the line
    w = np.where(np.isfinite(sigmas), 1 / sigmas, 0.0)
    res = np.asarray(project_off(jnp.asarray((model - values) * w), obs.baseline))
    assert np.max(np.abs(res[:, i])) < 1e-9


def test_coarse_sampling_is_refused_naming_the_rate(tmp_path):
    """The coarse case: 8 samples per beat, no sidecar (so no stated heart rate)."""
    data = load_csv(os.path.join(ROOT, "data", "imi_a_noisy.csv"))
    coarse = tmp_path / "coarse.csv"
    keep = slice(None, None, 62)  # 500 Hz -> ~8 samples per beat
    write_csv(coarse, data.t[keep], {s: v[keep] for s, v in data.signals.items()})
    from identification.fitting.fit import fit

    with pytest.raises(ValueError, match=r"coarse\.csv: 'P_lv' is sampled at 8.06 Hz, too "
                       r"coarse to resolve the valve events .* at least 40 Hz"):  # fmt: skip
        fit(load_patient(coarse), cvsjax.preset("imi"), ["Ks"], progress=False)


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


def test_beats_from_an_annotation_file_are_the_ecg_beats(patient_dir, tmp_path, truth):
    """The same record timed by a beat annotation file (as PhysioNet gives them), the
    ectopic beat marked 'V': the same beats, the ectopic rejected by its symbol too."""
    import shutil

    for name in ("catheter.csv", "echo.csv"):
        shutil.copy(patient_dir / name, tmp_path / name)
    r = np.array(truth["r_peaks"])
    ectopic = truth["ectopic_beat_starts"][0] + truth["ecg_lag"]
    symbols = ["V" if abs(x - ectopic) < 1e-9 else "N" for x in r]
    (tmp_path / "beats.csv").write_text(
        "t [s],symbol\n" + "".join(f"{x:.6f},{sym}\n" for x, sym in zip(r, symbols))
    )
    manifest = (
        (patient_dir / "patient.toml")
        .read_text()
        .replace('file = "catheter.csv"', 'file = "catheter.csv"\nannotations = "beats.csv"')
    )
    (tmp_path / "patient.toml").write_text(manifest)
    by_ecg = arrange(load_patient(patient_dir / "patient.toml"), "each")
    by_file = arrange(load_patient(tmp_path / "patient.toml"), "each")
    assert by_file.source_timing("catheter").beats.method.startswith("annotations")
    assert by_file.used == by_ecg.used
    np.testing.assert_allclose(by_file.heart_rates, by_ecg.heart_rates, rtol=5e-3)
    k = symbols.index("V")
    assert "annotated ectopic ('V')" in by_file.source_timing("catheter").beats.reasons[k]


def test_a_wfdb_record_of_the_catheter_gives_the_same_beats(patient_dir, tmp_path):
    """The catheter written as a WFDB record by wfdb itself (LVP, ABP, II in mmHg and mV):
    read back and timed as its CSV."""
    wfdb = pytest.importorskip("wfdb")  # the test extra installs it
    cath = load_csv(patient_dir / "catheter.csv")
    signal = np.column_stack([cath.signals["P_lv"], cath.signals["P_ao"], cath.ecg])
    wfdb.wrsamp("cath", fs=250, units=["mmHg", "mmHg", "mV"], sig_name=["LVP", "ABP", "II"],
                p_signal=signal, fmt=["16"] * 3, write_dir=str(tmp_path))  # fmt: skip
    record = load_patient(tmp_path / "cath.hea")
    data = record.sources[0].data
    assert set(data.names) == {"P_lv", "P_ao"} and data.ecg is not None
    np.testing.assert_allclose(data.signals["P_lv"], cath.signals["P_lv"], atol=0.01)
    from_csv = arrange(load_patient(patient_dir / "catheter.csv"), "each")
    from_wfdb = arrange(record, "each")
    assert from_wfdb.used == from_csv.used
    np.testing.assert_allclose(from_wfdb.heart_rates, from_csv.heart_rates, rtol=1e-3)


@pytest.mark.slow
def test_synth_writes_the_shipped_example_patient(tmp_path, truth):
    """`cvsjax synth` with the command in truth.json writes the shipped files again."""
    import shlex

    from cvsjax.cli import main

    argv = shlex.split(truth["made_by"])[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "again")
    assert main(argv) == 0
    for name in ("catheter.csv", "echo.csv"):
        a, b = load_csv(tmp_path / "again" / name), load_csv(os.path.join(EXAMPLE, name))
        np.testing.assert_allclose(a.t, b.t)
        for s in a.names:
            np.testing.assert_allclose(a.signals[s], b.signals[s], rtol=1e-8, atol=1e-8,
                                       equal_nan=True)  # fmt: skip


@pytest.mark.slow
def test_the_readme_fit_of_the_example_patient_recovers_its_truth(tmp_path, truth):
    """The README's command: the six parameters within 3 standard errors of the truth (one
    record: all six inside their 95 % intervals happens in 0.95^6 = 74 % of records; the
    intervals' coverage is benchmarks/RESULTS.md "record_coverage"); the echo clock, both
    drifts and the shifts inside theirs (truth.json)."""
    from cvsjax.cli import main

    out = tmp_path / "fit"
    status = main(["fit", os.path.join(EXAMPLE, "patient.toml"), "--preset", "imi", "--fit",
                   ",".join(FITTED), "--out", str(out)])  # fmt: skip
    assert status == 0
    fit = json.loads((out / "fit.json").read_text())
    assert fit["result"] == "converged"
    for n in FITTED:
        z = (fit["estimates"][n] - truth["parameters"][n]) / fit["stderr"][n]
        assert abs(z) < 3, (n, truth["parameters"][n], fit["estimates"][n], fit["stderr"][n])
    rec = fit["recording"]
    clock = rec["clock_offsets"]["echo"]
    assert abs(clock["clock_offset"] - CLOCK) < 2.5 * clock["stderr"] + 1e-3
    # the record starts in the middle of a rhythm the fit does not know: the first beats'
    # memory of it is a slow transient, fitted by the start volumes, which a drift can
    # partly stand in for; a baseline's standard error is conditional on the model's
    # unknowns (docs/numerics.md 8.1), hence 20 % and 0.2 mmHg
    for s, true in truth["sources"]["catheter"]["baselines"].items():
        b = rec["baselines"][s]
        at_centre = true["offset_at_t0"] + true["slope"] * b["centre_s"]
        slope_ok = max(3 * b["slope_stderr"], 0.2 * abs(true["slope"]))
        assert abs(b["slope"] - true["slope"]) < slope_ok, (s, b)
        assert abs(b["offset"] - at_centre) < max(3 * b["offset_stderr"], 0.2), (s, b)
    for name in ("shift_catheter", "shift_echo"):
        lo, hi = fit["ci95"][name]
        assert lo - 1e-3 <= truth["shift"] <= hi + 1e-3
    ectopic = truth["ectopic_beat_starts"][0] + truth["ecg_lag"]
    beats = rec["beats"]["sources"]["catheter"]["beats"]
    k = int(np.argmin(np.abs(np.array(beats["onsets"]) - ectopic)))
    assert [i for i, ok in enumerate(beats["accepted"]) if not ok] == [k - 1, k, k + 1]
    assert (out / "fit.png").exists()


@pytest.mark.parametrize("name", ["imi_a_noisy", "imi_b_noisy"])
def test_a_shipped_record_is_fitted_as_before(name):
    """A shipped synthetic patient (one CSV, HR in its sidecar) read as a Patient is fitted
    in mode "record" with exactly the problem and observations of the Dataset path (the
    fit of before beat detection): the same compiled function on the same arrays."""
    from identification.fitting.problem import prepare

    path = os.path.join(ROOT, "data", f"{name}.csv")
    params = cvsjax.preset("imi")
    old = prepare(load_csv(path), params, FITTED)
    new = prepare_recording(load_patient(path), params, FITTED)
    assert new.recording.mode == "record"
    assert new.problem == old.problem  # static fields and leaves (the base, HR included)
    for a, b in zip(jax.tree.leaves(old.observations), jax.tree.leaves(new.observations)):
        assert a.shape == b.shape and np.array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(new.u0, old.u0)
    np.testing.assert_array_equal(new.y0, old.y0)
