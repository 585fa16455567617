"""The tools beside `fit` on recordings fitted as the heart beat them (`beats = "chain"`):
a cohort of recordings (`fit_cohort`), the identifiability of a recording's design, and the
posterior's likelihood."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import cvsjax
from cvsjax.io.patient import load_patient
from identification.studies.synthetic import parse_source, write_synthetic_patient

NAMES = ("Ks", "Ees_lvf")
TRUTHS = ({"Ks": 0.04, "Ees_lvf": 1.7}, {"Ks": 0.055, "Ees_lvf": 1.4})
"""Two patients (imi, 70 and 80 beats/min)."""


def _record(folder, truth, hr, seed, duration):
    params = cvsjax.with_values(cvsjax.preset("imi"), HR=hr, **truth)
    sources = [parse_source("catheter:P_lv@250,P_ao,ECG"),
               parse_source("echo:A_mt@50:clock=-0.05:stated=-0.03")]  # fmt: skip
    write_synthetic_patient(folder, params, sources, duration=duration, variability=0.04,
                            ectopic=(2,), noise=0.02, drift={"P_lv": 0.3}, seed=seed)  # fmt: skip
    return load_patient(folder / "patient.toml")


@pytest.fixture(scope="module")
def patients(tmp_path_factory):
    """Two noisy chained records of different lengths and rhythms (4 and 5 s), each with a
    premature beat, a catheter with an ECG and an echo without one."""
    out = tmp_path_factory.mktemp("cohort_records")
    return [_record(out / f"p{i}", truth, hr, seed=10 + i, duration=4.0 + i)
            for i, (truth, hr) in enumerate(zip(TRUTHS, (70.0, 80.0)))]  # fmt: skip


@pytest.fixture(scope="module")
def cohort(patients):
    from identification.fitting.cohort_fit import fit_cohort

    return fit_cohort(patients, cvsjax.preset("imi"), NAMES, progress=False)


def test_a_cohort_of_recordings_recovers_each_patients_truth(patients, cohort):
    assert cohort.statuses == ["converged", "converged"], cohort.details
    for res, truth in zip(cohort.results, TRUTHS):
        assert res.arrangement.mode == "chain" and res.recording is not None
        for n in NAMES:
            z = (res.estimates[n] - truth[n]) / res.stderr[n]
            assert abs(z) < 3.5, (n, res.estimates[n], truth[n], res.stderr[n])
        # the echo's clock from the fitted shifts, within a few ms of the truth
        clock = res.recording["clock_offsets"]["echo"]["clock_offset"]
        assert abs(clock - (-0.05)) < 5e-3, clock
        assert max(v["lag1"] for v in res.structure["signals"].values()) < 0.3


@pytest.mark.slow  # ~40 s: another compiled chain (one patient, not the cohort's batch)
def test_a_cohort_fit_is_each_recording_fitted_alone(patients, cohort):
    """Padded to the cohort's beats, slots and samples, patient 0's fit is its own fit."""
    from identification.fitting.fit import fit

    alone = fit(patients[0], cvsjax.preset("imi"), NAMES, progress=False)
    res = cohort.results[0]
    for n in res.problem.labels:  # the parameters, the shifts, the start volumes
        assert abs(res.estimates[n] - alone.estimates[n]) < 1e-2 * alone.stderr[n], n
        assert res.stderr[n] == pytest.approx(alone.stderr[n], rel=1e-3), n
    assert res.recording["baselines"]["P_lv"]["slope"] == pytest.approx(
        alone.recording["baselines"]["P_lv"]["slope"], rel=1e-3, abs=1e-6
    )


def test_a_cohort_refuses_records_arranged_differently(patients):
    from identification.fitting.cohort_fit import fit_cohort

    with pytest.raises(ValueError, match="p1.*each.*one compiled model|groups of beats"):
        fit_cohort(patients, cvsjax.preset("imi"), NAMES, beats="each", progress=False)
    one = dataclasses.replace(patients[1], sources=patients[1].sources[:1])
    with pytest.raises(ValueError, match="signals"):
        fit_cohort([patients[0], one], cvsjax.preset("imi"), NAMES, progress=False)


def test_a_recordings_identifiability_is_its_fits_uncertainty(patients, cohort):
    """At the fit's estimates, the Fisher standard errors of the recording's design (the
    shifts, start volumes and drift profiled out) are the fit's Gauss-Newton ones (its
    residual variance ~1: the noise is as stated)."""
    from identification.studies.identifiability import recording_identifiability

    res = cohort.results[0]
    at = cvsjax.with_values(cvsjax.preset("imi"), **{n: res.estimates[n] for n in NAMES})
    nuisance = {n: res.estimates[n] for n in res.problem.labels[len(NAMES) :]}
    ident = recording_identifiability(patients[0], at, NAMES, nuisance=nuisance)
    for n in NAMES:
        assert ident.stderr[n] == pytest.approx(res.stderr[n], rel=0.15), n
    assert set(ident.kinds.values()) <= {"identifiable", "correlated", "not identifiable"}


@pytest.mark.slow  # ~40 s: another arrangement, another compiled Jacobian
def test_a_recording_without_its_echo_knows_the_valve_less(patients):
    from identification.studies.identifiability import recording_identifiability

    at = cvsjax.with_values(cvsjax.preset("imi"), **TRUTHS[0])
    both = recording_identifiability(patients[0], at, NAMES)
    catheter = dataclasses.replace(patients[0], sources=patients[0].sources[:1])
    less = recording_identifiability(catheter, at, NAMES)
    assert less.rel_stderr["Ks"] > both.rel_stderr["Ks"]


def test_the_posteriors_likelihood_of_a_recording_has_its_gradient(patients):
    """The posterior of a chained recording (the start volumes sampled too, in ml): its
    per-signal sums of squares and their gradient (the chain's forward-mode Jacobian)
    against central differences."""
    from identification.bayes.posterior import build

    model = build(patients[0], cvsjax.preset("imi"), NAMES)
    assert model.problem.chain is not None
    starts = tuple(n for n in model.labels if n.startswith("start_"))
    assert model.labels == (*NAMES, "shift_catheter", "shift_echo", *starts) and starts
    assert model.units()[starts[0]] == "ml" and model.priors[starts[0]].log_pdf(0.0) > -10
    lik = model.likelihood()
    z = np.concatenate([model.problem.transform.to_u([0.042, 1.65]), [0.0, 0.01],
                        np.linspace(-5.0, 5.0, len(starts))])[None]  # fmt: skip
    y = np.asarray(model.setup.y0)[None]
    y = lik.advance(z, y)
    sums, grads, ok = lik.sums(z, y)
    assert bool(ok[0])
    for j, h in enumerate([1e-3, 1e-3, 2e-5, 2e-5] + [0.1] * len(starts)):
        up, down = z.copy(), z.copy()
        up[0, j] += h
        down[0, j] -= h
        fd = (lik.sums(up, y)[0] - lik.sums(down, y)[0])[0] / (2 * h)
        scale = np.max(np.abs(fd))
        assert scale > 0, model.labels[j]
        assert np.max(np.abs(grads[0, :, j] - fd)) < 2e-2 * scale, (model.labels[j], fd)
    assert jnp.isfinite(model.log_prior(jnp.asarray(z[0])))


@pytest.mark.slow  # 45 min or more: 2 chains of 30 draws, each leapfrog step a chained Jacobian
def test_the_posterior_command_samples_a_chained_recording(tmp_path):
    """`cvsjax posterior` on data/example_patient (beats chained by default): the draws
    and summaries of the parameters and of both clocks' shifts, near the fit."""
    import json
    import os

    import pandas as pd

    from cvsjax.cli import main

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = tmp_path / "post"
    argv = ["posterior", os.path.join(root, "data", "example_patient", "patient.toml"),
            "--preset", "imi", "--fit", ",".join(NAMES), "--chains", "2", "--warmup", "20",
            "--draws", "10", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    summary = json.loads((out / "posterior.json").read_text())
    table = pd.read_csv(out / "posterior.csv", index_col=0)
    assert {*NAMES, "shift_catheter", "shift_echo"} <= set(table.index)
    assert summary["draws"] == 10
    for n in NAMES:
        assert abs(table.loc[n, "mean"] - summary["fit_estimates"][n]) < 3 * table.loc[n, "sd"]
