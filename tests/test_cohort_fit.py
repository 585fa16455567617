"""Cohort fitting: several patients' datasets fitted at once, each as if alone."""

import math

import numpy as np
import pandas as pd
import pytest

import cvsjax
from cvsjax.io.data import Dataset
from cvsjax.model.equations import SIGNAL_UNITS

NAMES = ("Ks", "Ees_lvf")
SIGNALS = ("P_lv", "P_ao", "Q_mt")
PATIENTS = {  # name: HR [beats/min], Ks [1/Pa], Ees_lvf [mmHg/ml], rate [Hz], samples kept
    "a": (60.0, 0.045, 1.6, 200.0, 200),  # one beat
    "b": (75.0, 0.035, 1.9, 250.0, 200),  # one beat
    "c": (60.0, 0.05, 1.45, 200.0, 170),  # 85 % of a beat
}
"""Small problems (synthesize compiles once: 200 samples each), two lengths."""
BAD_START = {"Ks": 1e4, "Ees_lvf": 1.6}
"""A start at which the steady state fails in its first beat."""


def _dataset(path, t, signals, hr):
    return Dataset(path, t, signals, {s: SIGNAL_UNITS[s] for s in signals},
                   scalars={"HR": hr})  # fmt: skip


@pytest.fixture(scope="module")
def cohort():
    """Three clean synthetic patients (two heart rates, two lengths, two column orders) and
    their truth, each start 15 % off the truth."""
    from identification.studies.synthetic import synthesize

    base = cvsjax.preset("imi")
    datasets, truths, starts = [], [], []
    for name, (hr, ks, ees, rate, keep) in PATIENTS.items():
        truth = {"Ks": ks, "Ees_lvf": ees}
        t, values, _ = synthesize(cvsjax.with_values(base, HR=hr, **truth), signals=SIGNALS,
                                  rate=rate)  # fmt: skip
        values = {s: v[:keep] for s, v in values.items()}
        if name == "c":
            values = dict(reversed(values.items()))  # the same signals in another order
        datasets.append(_dataset(f"{name}.csv", t[:keep], values, hr))
        truths.append(truth)
        starts.append({"Ks": ks * 1.15, "Ees_lvf": ees * 0.85})
    return base, datasets, truths, starts


@pytest.fixture(scope="module")
def fitted(cohort):
    """The three patients and a fourth (patient a's data) started where its steady state
    fails, fitted at once."""
    from identification.fitting.cohort_fit import fit_cohort

    base, datasets, truths, starts = cohort
    a = datasets[0]
    bad = _dataset("bad.csv", a.t, a.signals, a.scalars["HR"])
    result = fit_cohort([*datasets, bad], base, NAMES, start=[*starts, BAD_START],
                        progress=False)  # fmt: skip
    return result, truths


@pytest.mark.slow  # the batched fit compiles and runs for minutes on 2 cores
def test_cohort_recovers_each_patients_truth(cohort, fitted):
    _, datasets, _, _ = cohort
    result, truths = fitted
    assert len({d.n for d in datasets}) == 2  # padded to one length
    assert result.patients[:3] == ("a.csv", "b.csv", "c.csv")
    for res, status, truth in zip(result.results, result.statuses, truths):
        assert status == "converged" and res.converged, result.summary()
        for n in NAMES:
            assert res.estimates[n] == pytest.approx(truth[n], rel=0.01), n
            lo, hi = res.ci95[n]
            assert lo <= res.estimates[n] <= hi
        assert abs(res.estimates["shift"]) < 1e-4
        assert res.iterations == len(res.loss_history) > 0
        assert set(res.rms) == set(SIGNALS) and max(res.rms.values()) < 1e-2


@pytest.mark.slow  # the batched fit compiles and runs for minutes on 2 cores
def test_a_failing_patient_fails_alone(fitted):
    result, _ = fitted
    bad = result.results[3]
    assert result.statuses == ["converged", "converged", "converged", "failed"]
    assert "start failed" in result.details[3]
    assert not bad.converged
    assert bad.estimates["Ks"] == pytest.approx(BAD_START["Ks"], rel=1e-3)  # never moved
    assert math.isnan(bad.stderr["Ks"]) and math.isnan(bad.rms["P_lv"])


@pytest.mark.slow  # the batched fit compiles and runs for minutes on 2 cores
def test_a_cohort_of_failures_returns_their_starts(cohort, fitted):
    """Every patient failing at its start: no Jacobian is taken (the compiled residuals of
    the cohort above serve), and each gets the start's values and NaN elsewhere."""
    from identification.fitting.cohort_fit import fit_cohort

    base, datasets, _, _ = cohort
    a = datasets[0]
    bad = [_dataset(f"bad{i}.csv", a.t, a.signals, a.scalars["HR"]) for i in range(4)]
    result = fit_cohort(bad, base, NAMES, start=BAD_START, progress=False)
    assert result.statuses == ["failed"] * 4
    table = result.table()
    assert table["Ks"].tolist() == pytest.approx([BAD_START["Ks"]] * 4)
    assert table["Ks_stderr"].isna().all() and not table["converged"].any()


@pytest.mark.slow  # the batched fit compiles and runs for minutes on 2 cores
def test_cohort_table_and_csv(fitted, tmp_path):
    result, truths = fitted
    table = result.table()
    assert list(table["patient"]) == ["a.csv", "b.csv", "c.csv", "bad.csv"]
    assert list(table["status"]) == result.statuses
    for column in ("converged", "iterations", "Ks", "Ks_stderr", "Ks_ci95_low", "Ks_ci95_high",
                   "Ees_lvf", "shift", "rms_P_lv", "detail"):  # fmt: skip
        assert column in table.columns, column
    np.testing.assert_allclose(table["Ks"][:3], [t["Ks"] for t in truths], rtol=0.01)
    path = tmp_path / "cohort.csv"
    result.save_csv(path)
    back = pd.read_csv(path)
    assert list(back["status"]) == result.statuses
    np.testing.assert_allclose(back["Ees_lvf"], table["Ees_lvf"], rtol=1e-12)
    assert "converged 3" in result.summary() and "failed 1" in result.summary()


def test_statuses_of_the_lm_outcomes():
    from identification.fitting.results import classify

    info = {"first_ok": [False, True, True, True, True], "trial_failures": [0, 3, 1, 0, 2],
            "iterations": [0, 3, 4, 60, 30], "done": [True, True, True, False, True]}  # fmt: skip
    converged = [False, True, True, False, False]
    got = [classify(**{k: v[i] for k, v in info.items()}, converged=converged[i], max_iter=60)
           for i in range(5)]  # fmt: skip
    assert [s for s, _ in got] == ["failed", "failed", "converged", "max_iter", "failed"]
    assert "every trial step failed" in got[1][1] and "damping" in got[4][1]


def test_mismatched_signals_name_the_file(cohort):
    from identification.fitting.cohort_fit import fit_cohort

    base, datasets, _, _ = cohort
    a, b, c = datasets
    odd = _dataset("odd.csv", b.t, {s: b.signals[s] for s in ("P_ao", "P_lv")}, 75.0)
    with pytest.raises(ValueError, match="odd.csv has signals P_ao, P_lv"):
        fit_cohort([a, odd, c], base, NAMES, progress=False)
    with pytest.raises(ValueError, match="odd.csv has signals"):
        fit_cohort([odd, a, c], base, NAMES, progress=False)  # the odd one first
    extra = Dataset("extra.csv", c.t, c.signals, c.units, scalars={"HR": 60.0, "EDV": 120.0})
    with pytest.raises(ValueError, match="extra.csv has scalars EDV"):
        fit_cohort([a, b, extra], base, NAMES, progress=False)
    with pytest.raises(ValueError, match="2 start mappings for 3 datasets"):
        fit_cohort([a, b, c], base, NAMES, start=[{}, {}], progress=False)
    with pytest.raises(ValueError, match="'omega'.*b.csv.*not fitted"):
        fit_cohort([a, b, c], base, NAMES, start=[{}, {"omega": 30.0}, {}], progress=False)
    stopped = cvsjax.with_values(base, aperture_stop="amax")
    with pytest.raises(ValueError, match="b.csv have aperture_stop = 'amax'.*every patient"):
        fit_cohort([a, b, c], [base, stopped, base], NAMES, progress=False)


@pytest.mark.slow
def test_cohort_equals_each_patient_fitted_alone(cohort):
    """Each patient of a cohort (with a failing fourth) gets what `fit` gets alone. The
    steady state's tolerance sets the fits' noise floor: at the default 1e-6, rounding
    differences between the batched and the single program led to estimates up to 9e-7
    apart; at 1e-8 (used here), up to 9e-8."""
    from identification.fitting.cohort_fit import fit_cohort
    from identification.fitting.fit import fit

    base, datasets, truths, starts = cohort
    a = datasets[0]
    bad = _dataset("bad.csv", a.t, a.signals, a.scalars["HR"])
    result = fit_cohort([*datasets, bad], base, NAMES, start=[*starts, BAD_START],
                        tol=1e-8, progress=False)  # fmt: skip
    assert result.statuses == ["converged", "converged", "converged", "failed"]
    for data, start, truth, res in zip(datasets, starts, truths, result.results):
        alone = fit(data, base, NAMES, start=start, tol=1e-8, progress=False)
        assert alone.converged
        for n in NAMES:
            assert res.estimates[n] == pytest.approx(alone.estimates[n], rel=1e-6), n
            assert res.estimates[n] == pytest.approx(truth[n], rel=1e-6), n
        assert res.estimates["shift"] == pytest.approx(alone.estimates["shift"], abs=1e-8)
