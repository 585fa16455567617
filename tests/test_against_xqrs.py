"""cvsjax.io.beats.r_peaks against wfdb's XQRS detector (the field's library) and the truth, on
the project's synthetic ECG (identification.studies.synthetic.synthetic_ecg) with known R times."""

import numpy as np
import pytest

from cvsjax.io.beats import BeatError, r_peaks
from identification.studies.synthetic import synthetic_ecg

processing = pytest.importorskip("wfdb.processing")

DURATION = 20.0  # [s]; XQRS learns its thresholds from the record's first seconds


def _record(fs, hr, noise):
    """t [s], the ECG [mV] and the true R times [s]: sinus rhythm at `hr` beats/min with 4 %
    RR variability, sampled at `fs` [Hz], white noise of std `noise` [mV]."""
    rng = np.random.default_rng([int(fs), int(hr), int(round(noise * 1000))])
    rr = 60.0 / hr * (1.0 + 0.04 * rng.standard_normal(int(DURATION * hr / 60.0) + 2))
    truth = 0.5 + np.concatenate([[0.0], np.cumsum(rr)])
    truth = truth[truth < DURATION - 0.5]
    t = np.arange(int(DURATION * fs)) / fs
    return t, synthetic_ecg(t, truth, np.zeros(truth.size, bool), rng, noise=noise), truth


@pytest.mark.parametrize("noise", [0.02, 0.1])
@pytest.mark.parametrize("hr", [40.0, 75.0, 120.0, 180.0])
@pytest.mark.parametrize("fs", [250.0, 360.0, 500.0])
def test_r_peaks_and_xqrs_find_the_same_beats(fs, hr, noise):
    t, ecg, truth = _record(fs, hr, noise)
    ours = r_peaks(t, ecg)
    xqrs = t[processing.xqrs_detect(ecg, fs=fs, verbose=False)]
    # Every beat found once by both: the same counts as the truth, so the sorted times pair up
    assert ours.size == xqrs.size == truth.size
    err_ours, err_xqrs = np.abs(ours - truth), np.abs(xqrs - truth)
    assert err_ours.max() < 3.5e-3, err_ours.max()  # measured <= 2.6 ms
    assert err_xqrs.max() < 0.5 / fs + 2e-3, err_xqrs.max()  # a sample index: half a step
    assert np.abs(ours - xqrs).max() < 5e-3  # measured <= 3.0 ms
    if noise <= 0.02:
        # ours are refined between samples, XQRS's are sample indices
        assert np.median(err_ours) < np.median(err_xqrs), (np.median(err_ours), err_xqrs)


@pytest.mark.parametrize("kind", ["flat", "noise"])
def test_a_record_without_qrs_raises_where_xqrs_returns_beats_or_none(kind):
    """The reason the project keeps its detector: XQRS answers a flat record with no beats
    and white noise with dozens, r_peaks raises BeatError saying which it saw."""
    fs = 250.0
    t = np.arange(int(DURATION * fs)) / fs
    noise = 0.1 * np.random.default_rng(0).standard_normal(t.size)
    x = np.zeros(t.size) if kind == "flat" else noise
    found = processing.xqrs_detect(x, fs=fs, verbose=False).size
    assert found == 0 if kind == "flat" else found > 20
    with pytest.raises(BeatError, match="flat" if kind == "flat" else "noise-like"):
        r_peaks(t, x)
