"""cvsjax.io.beats against independent truth: synthetic ECGs and pressures built here from known
beat times, the documented rejection rule, clock matching, annotation files (no JAX)."""

import json

import numpy as np
import pytest

from cvsjax.io.beats import (
    NORMAL_SYMBOLS,
    RR_TOLERANCE,
    Annotations,
    BeatError,
    Beats,
    load_annotations,
    match_clocks,
    r_peaks,
    select_beats,
    upstrokes,
)

HR = 72.0  # [beats/min]
ECTOPIC = 20  # index of the premature beat
FOLLOWS = f"follows an RR interval outside +-{RR_TOLERANCE * 100:g} % of the median"

# (delay from R [s], amplitude [mV], width [s]) of the P, Q, R, S, T waves
NORMAL = ((-0.20, 0.15, 0.025), (-0.03, -0.10, 0.008), (0.0, 1.0, 0.010), (0.03, -0.25, 0.008),
          (0.28, 0.30, 0.040))  # fmt: skip
PREMATURE = ((0.0, 1.3, 0.014), (0.045, -0.30, 0.014), (0.30, -0.40, 0.060))  # wide, no P


def _r_times(n=40, hr=HR, cv=0.04, ectopic=ECTOPIC, seed=0, start=0.6):
    """Known R times [s]: RR drawn with `cv` variability around 60/hr; beat `ectopic` comes
    at 60 % of its interval (premature) and the next one on time (a compensatory pause)."""
    rng = np.random.default_rng(seed)
    rr = 60.0 / hr * (1.0 + cv * rng.standard_normal(n - 1))
    r = start + np.concatenate([[0.0], np.cumsum(rr)])
    if ectopic is not None:
        r[ectopic] = r[ectopic - 1] + 0.6 * (r[ectopic] - r[ectopic - 1])
    return r


def _ecg(fs, r_times, *, ectopic=ECTOPIC, noise=0.02, wander=0.4, seed=1):
    """t [s] and a synthetic ECG [mV]: Gaussian waves per beat, baseline wander, white noise."""
    t = np.arange(int((r_times[-1] + 0.8) * fs)) / fs
    x = np.zeros_like(t)
    for k, r in enumerate(r_times):
        for delay, amp, width in PREMATURE if k == ectopic else NORMAL:
            x += amp * np.exp(-0.5 * ((t - r - delay) / width) ** 2)
    x += wander * np.sin(2 * np.pi * 0.23 * t) + 0.15 * np.sin(2 * np.pi * 0.05 * t + 1.0)
    return t, x + noise * np.random.default_rng(seed).standard_normal(t.size)


# --- R peaks -------------------------------------------------------------------------------


@pytest.mark.parametrize("fs", [250.0, 500.0])
def test_r_peaks_within_2_ms_of_the_truth(fs):
    truth = _r_times()
    found = r_peaks(*_ecg(fs, truth))
    assert found.size == truth.size  # no missed or extra beat
    assert np.max(np.abs(found - truth)) < 2e-3


@pytest.mark.parametrize("hr", [40.0, 180.0])
def test_r_peaks_slow_fast_and_inverted(hr):
    truth = _r_times(n=25, hr=hr, ectopic=None, seed=2)
    t, x = _ecg(500.0, truth, ectopic=None)
    for ecg in (x, -x):
        found = r_peaks(t, ecg)
        assert found.size == truth.size
        assert np.max(np.abs(found - truth)) < 2e-3


def test_r_peaks_irregular_sampling_and_short_nan_gaps():
    truth = _r_times(n=20, ectopic=None, seed=3)
    t, x = _ecg(500.0, truth, ectopic=None)
    t = t + np.random.default_rng(4).uniform(-4e-4, 4e-4, t.size)  # +-20 % of a step
    x = x.copy()
    x[1000:1010] = np.nan  # 20 ms
    x[:5] = np.nan  # trimmed
    found = r_peaks(t, x)
    assert found.size == truth.size
    assert np.max(np.abs(found - truth)) < 2e-3


def test_r_peaks_long_nan_gap_raises():
    t, x = _ecg(250.0, _r_times(n=10, ectopic=None))
    x[500:530] = np.nan  # 124 ms
    with pytest.raises(BeatError, match=r"lead II: 30 missing samples .* split the recording"):
        r_peaks(t, x, label="lead II")


@pytest.mark.parametrize("kind", ["zeros", "constant", "noise", "noise and wander"])
def test_r_peaks_flat_or_noise_raises(kind):
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 20.0, 1 / 250)
    ecg = {
        "zeros": np.zeros_like(t),
        "constant": np.full_like(t, 0.7),
        "noise": 0.1 * rng.standard_normal(t.size),
        "noise and wander": 0.1 * rng.standard_normal(t.size) + np.sin(2 * np.pi * 0.2 * t),
    }[kind]
    with pytest.raises(BeatError, match=r"^Doppler ECG: no R peaks found .*expected an ECG in mV"):
        r_peaks(t, ecg, label="Doppler ECG")


def test_r_peaks_bad_input_raises():
    with pytest.raises(BeatError, match="ECG: expected 1-D times"):
        r_peaks(np.arange(10.0), np.zeros(9))
    with pytest.raises(BeatError, match="strictly increasing"):
        r_peaks(np.r_[np.arange(100.0), 50.0] / 250, np.zeros(101))
    with pytest.raises(BeatError, match=">= 50 Hz"):
        r_peaks(np.arange(200.0) / 20, np.zeros(200))


# --- the rule ------------------------------------------------------------------------------


def test_select_beats_rejects_the_ectopic_beat_and_its_neighbours():
    truth = _r_times()
    beats = select_beats(r_peaks(*_ecg(250.0, truth)), method="ECG R peaks")
    k = ECTOPIC
    rejected = set(np.flatnonzero(~beats.accepted))
    assert rejected == {k - 1, k, k + 1}
    # k-1 is cut short by the premature beat, k is the compensatory pause, k+1 follows it
    assert beats.reasons[k - 1].startswith("RR 0.")
    assert "% below the median 0.8" in beats.reasons[k - 1]
    assert "% above the median 0.8" in beats.reasons[k] and FOLLOWS in beats.reasons[k]
    assert beats.reasons[k + 1] == FOLLOWS
    assert all(beats.reasons[i] == "" for i in range(truth.size - 1) if i not in rejected)
    rr = np.diff(truth)
    expected = 60.0 / np.mean(np.delete(rr, [k - 1, k, k + 1]))
    assert beats.heart_rate == pytest.approx(expected, abs=0.05)
    assert beats.heart_rate == pytest.approx(60.0 / np.mean(beats.rr[beats.accepted]), rel=1e-12)
    assert beats.n_accepted == truth.size - 4
    assert beats.method == "ECG R peaks"


def test_select_beats_the_rule_exactly():
    onsets = np.cumsum([0.0, 1.0, 1.0, 1.0, 1.19, 1.0, 0.79, 1.0, 1.0])  # median RR 1.0
    beats = select_beats(onsets)
    assert beats.accepted.tolist() == [True, True, True, True, True, False, False, True]
    assert beats.reasons[5] == "RR 0.79 s is 21 % below the median 1 s"
    assert beats.reasons[6] == FOLLOWS
    tight = select_beats(onsets, tolerance=0.1)
    assert tight.reasons[3] == "RR 1.19 s is 19 % above the median 1 s"
    assert tight.reasons[4] == "follows an RR interval outside +-10 % of the median"


def test_select_beats_symbols():
    onsets = np.arange(10) * 0.8
    symbols = ["N"] * 10
    symbols[4], symbols[7] = "V", "Q"
    beats = select_beats(onsets, symbols=symbols)
    assert np.flatnonzero(~beats.accepted).tolist() == [4, 7]
    assert beats.reasons[4] == "annotated ectopic ('V')"
    assert "('Q')" in beats.reasons[7]
    assert set("NLRej") == set(NORMAL_SYMBOLS)


def test_select_beats_errors():
    with pytest.raises(BeatError, match="at least 2"):
        select_beats([1.0])
    with pytest.raises(BeatError, match="no beat accepted"):
        select_beats([0.0, 1.0, 2.0], symbols="VVV")
    with pytest.raises(BeatError, match="one each"):
        select_beats([0.0, 1.0, 2.0], symbols="NN")
    with pytest.raises(BeatError, match="increasing"):
        select_beats([0.0, 1.0, 1.0])


def test_beats_to_dict_and_summary():
    beats = select_beats(_r_times(), method="ECG R peaks")
    d = json.loads(json.dumps(beats.to_dict()))
    assert set(d) == {"method", "onsets", "rr", "accepted", "reasons", "heart_rate"}
    assert len(d["onsets"]) == len(d["rr"]) + 1 == len(d["accepted"]) + 1
    assert d["heart_rate"] == pytest.approx(beats.heart_rate)
    text = beats.summary()
    assert f"{beats.n_accepted} of {beats.rr.size} beats accepted (ECG R peaks)" in text
    assert f"beat {ECTOPIC} at t = {beats.onsets[ECTOPIC]:.3f} s" in text
    assert FOLLOWS in text
    with pytest.raises(BeatError, match="accepted flags"):
        Beats(onsets=np.arange(4.0), accepted=np.ones(2, bool), reasons=("", ""), method="")


# --- upstrokes -----------------------------------------------------------------------------


def _logistic(z):
    return 0.5 * (1.0 + np.tanh(0.5 * z))


def _pressure(t, u, tau=0.012):
    """Aortic-like pressure [mmHg]: per beat a logistic rise (steepest at u_k), a decay 0.3 s
    later and a dicrotic notch."""
    p = np.full_like(t, 8.0)
    for uk in u:
        p += 110.0 * _logistic((t - uk) / tau) * (1.0 - _logistic((t - uk - 0.3) / 0.03))
        p -= 6.0 * np.exp(-0.5 * ((t - uk - 0.33) / 0.01) ** 2)
    return p


@pytest.mark.parametrize("fs", [100.0, 250.0, 1000.0])
def test_upstrokes_at_the_steepest_point(fs):
    u = _r_times(n=30, ectopic=None, seed=6) + 0.1
    t = np.arange(0.0, u[-1] + 0.7, 1 / fs)
    p = _pressure(t, u) + 0.3 * np.random.default_rng(7).standard_normal(t.size)
    truth = []  # the steepest point of the noiseless sum, on a 10 us grid around each u_k
    for uk in u:
        fine = uk + np.arange(-0.05, 0.05, 1e-5)
        truth.append(fine[np.argmax(np.gradient(_pressure(fine, u), fine))])
    found = upstrokes(t, p, label="P_ao")
    assert found.size == u.size
    assert np.max(np.abs(found - truth)) < 2e-3


def test_upstrokes_none_raises():
    t = np.arange(0.0, 10.0, 1 / 250)
    with pytest.raises(BeatError, match=r"^P_ao: no upstrokes found \(the curve is flat\)"):
        upstrokes(t, np.full_like(t, 80.0), label="P_ao")
    noise = 80.0 + np.random.default_rng(8).standard_normal(t.size)
    with pytest.raises(BeatError, match="^P_lv: no upstrokes found .*noise-like"):
        upstrokes(t, noise)


# --- two clocks ----------------------------------------------------------------------------


def test_match_clocks_recovers_offset_and_shift():
    beats = _r_times(n=120, seed=9)
    rng = np.random.default_rng(10)
    reference = beats[:80] + 0.003 * rng.standard_normal(80)
    other = beats[30:] - 3.217 + 0.003 * rng.standard_normal(90)  # beats 30..119
    offset, shift = match_clocks(reference, other, label="Doppler")
    assert shift == 30
    assert offset == pytest.approx(3.217, abs=5e-3)
    offset, shift = match_clocks(other, reference)
    assert shift == -30 and offset == pytest.approx(-3.217, abs=5e-3)


@pytest.mark.parametrize("jitter", [0.0, 0.002])
def test_match_clocks_regular_rhythm_has_no_fingerprint(jitter):
    rng = np.random.default_rng(11)
    beats = np.arange(100) * 0.8
    reference = beats[:70] + jitter * rng.standard_normal(70)  # each device its own jitter
    other = beats[20:] + 5.0 + jitter * rng.standard_normal(80)
    with pytest.raises(BeatError, match="^Doppler: no clear match"):
        match_clocks(reference, other, label="Doppler")


def test_match_clocks_too_few_or_unrelated():
    beats = _r_times(n=60, seed=12, ectopic=None)
    with pytest.raises(BeatError, match="at least 5"):
        match_clocks(beats, beats[:3])
    unrelated = _r_times(n=60, seed=13, ectopic=None)
    with pytest.raises(BeatError, match="no clear match"):
        match_clocks(beats, unrelated)


# --- annotation files ----------------------------------------------------------------------


def test_load_annotations_round_trip(tmp_path):
    times = _r_times()
    symbols = ["N"] * times.size
    symbols[ECTOPIC] = "V"
    path = tmp_path / "rec.ann.csv"
    rows = [f"{x * 1e3:.3f},{s}" for x, s in zip(times, symbols)]
    path.write_text("t [ms],symbol\n" + "\n".join(rows) + "\n")
    ann = load_annotations(path)
    assert isinstance(ann, Annotations) and ann.path == str(path)
    np.testing.assert_allclose(ann.times, times, atol=1e-6)
    assert ann.symbols == tuple(symbols)
    beats = select_beats(ann.times, symbols=ann.symbols, method=f"annotations {ann.path}")
    assert np.flatnonzero(~beats.accepted).tolist() == [ECTOPIC - 1, ECTOPIC, ECTOPIC + 1]
    assert "annotated ectopic ('V')" in beats.reasons[ECTOPIC]

    plain = tmp_path / "plain.csv"
    plain.write_text("t [s]\n0.5\n1.3\n2.1\n")
    ann = load_annotations(plain)
    assert ann.times.tolist() == [0.5, 1.3, 2.1] and ann.symbols == ("N", "N", "N")


@pytest.mark.parametrize(
    "text, message",
    [
        (None, "file does not exist"),
        ("", "file is empty"),
        ("symbol\nN\n", "missing time column; expected a 't [s]' or 't [ms]'"),
        ("time,symbol\n0.5,N\n", "unknown column 'time'"),
        ("t [s],symbol\n0.5,N\n1.3,N\nabc,N\n", "line 4: time 'abc' is not a number"),
        ("t [s]\n0.5\n0.4\n", "line 3: time 0.4 is not after 0.5"),
        ("t [s],symbol\n0.5,N\n1.3\n", "line 3 has 1 fields"),
        ("t [s],symbol\n0.5,\n", "line 2: empty symbol"),
        ("t [s]\n", "no beat times"),
    ],
)
def test_load_annotations_bad_input(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    if text is not None:
        path.write_text(text)
    with pytest.raises(BeatError, match="^" + str(path).replace("\\", "\\\\") + ": ") as info:
        load_annotations(path)
    assert message in str(info.value)
