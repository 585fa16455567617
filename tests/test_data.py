"""Measured data in and out: units, sidecar, beats, and one test per DataError case."""

import json
import math

import numpy as np
import pytest

from cvsjax.io.data import DataError, estimate_heart_rate, load_csv, split_beats, write_csv

FS, HR = 500.0, 75.0  # sampling [Hz], heart rate [beats/min]


def _write(tmp_path, text, name="rec.csv", sidecar=None):
    """Write CSV `text` (str or bytes) and, if given, a sidecar (dict or str) beside it."""
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    if sidecar is not None:
        side = path.with_suffix(".json")
        side.write_text(sidecar if isinstance(sidecar, str) else json.dumps(sidecar))
    return path


def _rows(n, t_step=0.002, p=80.0, v=100.0):
    """`t [s],P_lv [mmHg],V_lv [ml]` with n rows."""
    lines = ["t [s],P_lv [mmHg],V_lv [ml]"]
    lines += [f"{i * t_step:.6g},{p},{v}" for i in range(n)]
    return "\n".join(lines) + "\n"


def _beats(n_beats=3, offsets=(0.0, 0.0, 0.0)):
    """t [s] at FS over n_beats at HR, and a periodic P_lv [mmHg] plus one offset per beat."""
    t = np.arange(int(round(n_beats * 60.0 / HR * FS))) / FS
    phase = 2 * np.pi * HR / 60.0 * t
    p = 60.0 + 50.0 * np.sin(phase) + 10.0 * np.sin(2 * phase + 0.5)
    p = p + np.asarray(offsets)[np.minimum((t * HR / 60.0).astype(int), n_beats - 1)]
    v = 110.0 - 40.0 * np.cos(phase)
    return t, {"P_lv": p, "V_lv": v}


def test_round_trip(tmp_path):
    t, sig = _beats()
    sig["Q_mt"] = 300.0 * np.sin(2 * np.pi * t)
    sig["A_mt"] = 2.0 + np.cos(t)
    path = tmp_path / "out.csv"
    write_csv(path, t, sig, units={"P_lv": "kPa", "Q_mt": "l/min", "A_mt": "mm^2"})
    assert [p.name for p in tmp_path.iterdir()] == ["out.csv"]  # no temporary file left
    data = load_csv(path)
    assert data.names == ("P_lv", "V_lv", "Q_mt", "A_mt")
    assert data.units == {"P_lv": "kPa", "V_lv": "ml", "Q_mt": "l/min", "A_mt": "mm^2"}
    assert data.n == len(t) and data.duration == pytest.approx(t[-1])
    np.testing.assert_allclose(data.t, t, rtol=1e-9, atol=1e-12)
    for name, x in sig.items():
        np.testing.assert_allclose(data.signals[name], x, rtol=1e-9, atol=1e-9)
    assert data.noise == {} and data.weights == {} and data.scalars == {}


@pytest.mark.parametrize(
    "column, value, expected",
    [
        ("P_lv [kPa]", 10.0, 75.00616827),
        ("P_lv [Pa]", 1000.0, 7.500616827),
        ("V_lv [l]", 0.12, 120.0),
        ("V_lv [L]", 0.05, 50.0),
        ("Q_mt [l/min]", 6.0, 100.0),
        ("Q_mt [mL/s]", 50.0, 50.0),
        ("A_mt [mm^2]", 400.0, 4.0),
        ("dA_mt [cm^2/s]", -3.0, -3.0),
        ("e [-]", 0.5, 0.5),
    ],
    ids=["kPa", "Pa", "l", "L", "l/min", "mL/s", "mm^2", "cm^2/s", "e"],
)
def test_unit_conversion(tmp_path, column, value, expected):
    data = load_csv(_write(tmp_path, f"t [s], {column}\n0,{value}\n0.01,{value}\n"))
    name = column.split("[")[0].strip()
    np.testing.assert_allclose(data.signals[name], expected, rtol=1e-12)
    assert data.units[name] == column.split("[")[1].rstrip("]")


def test_time_in_ms_and_any_column_order(tmp_path):
    data = load_csv(_write(tmp_path, " P_ao [ mmHg ] ,t [ms]\n80,0\n81,2\n82,4\n"))
    np.testing.assert_allclose(data.t, [0.0, 0.002, 0.004])
    np.testing.assert_allclose(data.signals["P_ao"], [80.0, 81.0, 82.0])


def test_sidecar_noise_weights_scalars(tmp_path):
    text = "t [s],P_lv [kPa],Q_mt [l/min]\n" + "".join(f"{i / 100},1,6\n" for i in range(100))
    side = {
        "noise": {"P_lv": 0.2, "Q_mt": 0.6},
        "weights": {"P_lv": 2.0},
        "scalars": {"ESV": 60.0, "EF": 0.55, "HR": 75.0},
    }
    data = load_csv(_write(tmp_path, text, sidecar=side))
    assert data.noise["P_lv"] == pytest.approx(0.2 * 7.500616827)
    assert data.noise["Q_mt"] == pytest.approx(10.0)
    assert data.weights == {"P_lv": 2.0}
    assert data.scalars == {"ESV": 60.0, "EF": 0.55, "HR": 75.0}


def test_explicit_sidecar_path(tmp_path):
    path = _write(tmp_path, _rows(3))
    side = tmp_path / "other.json"
    side.write_text(json.dumps({"scalars": {"EDV": 120.0}}))
    assert load_csv(path, sidecar=side).scalars == {"EDV": 120.0}


def test_truth_json_is_not_a_sidecar(tmp_path):
    path = _write(tmp_path, _rows(3))
    (tmp_path / "rec.truth.json").write_text(json.dumps({"R_sys": 1.0, "noise": "x"}))
    data = load_csv(path)
    assert data.noise == {} and data.scalars == {}
    # a CSV named FILE.truth.csv: its default sidecar would be a .truth.json, also ignored
    path = _write(tmp_path, _rows(3), name="rec.truth.csv")
    assert load_csv(path).scalars == {}


@pytest.mark.parametrize("given", [True, False], ids=["hr-given", "hr-estimated"])
def test_split_beats(tmp_path, given):
    t, sig = _beats()
    path = tmp_path / "beats.csv"
    write_csv(path, t, sig)
    data = load_csv(path)
    if not given:
        assert estimate_heart_rate(data) == pytest.approx(HR, rel=0.01)
    beats = split_beats(data, hr=HR if given else None)
    assert len(beats) == 3
    for b in beats:
        # time from the beat start t0 + k T: the first sample is at 0 (within one sample
        # interval when HR is estimated and T is not a whole number of samples)
        assert 0.0 <= b.t[0] < (1e-12 if given else 1.0 / FS)
        assert b.n == pytest.approx(FS * 60.0 / HR, abs=1)
        assert b.duration < 60.0 / b.scalars["HR"]
        assert b.scalars["HR"] == pytest.approx(HR, rel=0.01)
        assert b.path == data.path and b.names == data.names
    if given:  # periodic signal, beats of whole samples: all beats alike
        np.testing.assert_allclose(beats[2].signals["P_lv"], beats[0].signals["P_lv"], atol=1e-6)


def test_split_beats_hr_from_sidecar_and_average(tmp_path):
    t, sig = _beats(offsets=(0.0, 3.0, 6.0))
    path = tmp_path / "avg.csv"
    write_csv(path, t, sig)
    (tmp_path / "avg.json").write_text(json.dumps({"scalars": {"HR": HR}, "noise": {"P_lv": 1.0}}))
    data = load_csv(path)
    beats = split_beats(data)
    assert len(beats) == 3
    mean = split_beats(data, average=True)
    assert mean.t[0] == 0.0 and mean.n == beats[0].n
    assert mean.noise == {"P_lv": 1.0} and mean.scalars["HR"] == HR
    for name in data.names:
        expected = np.mean([b.signals[name] for b in beats], axis=0)
        np.testing.assert_allclose(mean.signals[name], expected, atol=1e-9)
    np.testing.assert_allclose(mean.signals["P_lv"], beats[0].signals["P_lv"] + 3.0, atol=1e-6)


def test_split_beats_drops_short_tail_and_keeps_nearly_full_record(tmp_path):
    t, sig = _beats(n_beats=3)
    keep = t < 2.0 * 60.0 / HR + 0.3  # two beats and 0.3 s of a third
    path = tmp_path / "tail.csv"
    write_csv(path, t[keep], {n: x[keep] for n, x in sig.items()})
    assert len(split_beats(load_csv(path), hr=HR)) == 2
    keep = t < 0.96 * 60.0 / HR  # 96 % of one beat: kept whole
    write_csv(path, t[keep], {n: x[keep] for n, x in sig.items()})
    (beat,) = split_beats(load_csv(path), hr=HR)
    assert beat.n == keep.sum()


# ---- errors: (id, csv text | bytes | None, sidecar, action, fragments of the message) ----
_OK = "t [s],P_lv [mmHg],V_lv [ml]\n0,80,100\n0.002,81,101\n0.004,82,102\n"
_SHORT = _rows(40, t_step=0.002)  # 0.08 s of samples at 500 Hz
_CYCLES_1_2 = "t [s],P_lv [mmHg]\n" + "".join(
    f"{i / FS:.6g},{80 + 30 * math.sin(2 * math.pi * HR / 60 * i / FS):.6g}\n"
    for i in range(int(1.2 * 60 / HR * FS))
)  # 1.2 cycles: too short for the autocorrelation
ERRORS = [
    ("missing-file", None, None, "load", ["does not exist"]),
    ("empty-file", "", None, "load", ["empty"]),
    ("whitespace-only", "  \n\n \t\n", None, "load", ["empty"]),
    ("header-only", "t [s],P_lv [mmHg]\n", None, "load", ["no data rows"]),
    ("binary", b"\x89PNG\r\n\x1a\n\x00\xff\xfe\x00", None, "load", ["not a CSV", "UTF-8"]),
    ("nul-bytes", "t [s],P_lv [mmHg]\n0,\x0080\n", None, "load", ["not a CSV", "NUL"]),
    (
        "field-count",
        "t [s],P_lv [mmHg]\n0,80\n0.1,81,5\n",
        None,
        "load",
        ["not a CSV", "line 3", "3 fields"],
    ),
    ("missing-t", "P_lv [mmHg],V_lv [ml]\n80,100\n", None, "load", ["missing time column"]),
    ("t-unit-unknown", "t [min],P_lv [mmHg]\n0,80\n", None, "load", ["'t'", "'min'", "s, ms"]),
    ("no-unit", "t [s],P_lv\n0,80\n", None, "load", ["'P_lv'", "no unit"]),
    ("unknown-name", "t [s],P-lv [mmHg]\n0,80\n", None, "load", ["'P-lv'", "did you mean 'P_lv'"]),
    (
        "semicolons",
        "t [s];P_lv [mmHg]\n0;80\n",
        None,
        "load",
        ["unknown column name", "separated by commas"],
    ),
    (
        "unknown-unit",
        "t [s],P_lv [psi]\n0,80\n",
        None,
        "load",
        ["'P_lv'", "'psi'", "mmHg, kPa, Pa"],
    ),
    (
        "unit-wrong-kind",
        "t [s],P_lv [ml]\n0,80\n",
        None,
        "load",
        ["'P_lv'", "'ml'", "volume unit, not a pressure", "mmHg"],
    ),
    (
        "duplicated-column",
        "t [s],P_lv [mmHg],P_lv [kPa]\n0,80,10\n",
        None,
        "load",
        ["duplicated column 'P_lv'"],
    ),
    ("no-signals", "t [s]\n0\n0.1\n", None, "load", ["no signal columns"]),
    (
        "not-a-number",
        _OK.replace("0.002,81,101", "0.002,abc,101"),
        None,
        "load",
        ["'P_lv'", "line 3", "'abc'", "not a number"],
    ),
    (
        "empty-time",
        _OK.replace("0.004,82,102", ",82,102"),
        None,
        "load",
        ["'t'", "line 4", "''", "times may not be missing"],
    ),
    (
        "empty-column",
        "t [s],P_lv [mmHg],V_lv [ml]\n0,80,\n0.002,81,\n",
        None,
        "load",
        ["'V_lv'", "no value", "all 2 cells empty"],
    ),
    (
        "nan-typed-out",
        _OK.replace("0.004,82,102", "0.004,82,nan"),
        None,
        "load",
        ["'V_lv'", "line 4", "'nan'", "is NaN"],
    ),
    (
        "ecg-wrong-unit",
        "t [s],P_lv [mmHg],ECG [mmHg]\n0,80,1\n",
        None,
        "load",
        ["'ECG'", "'mmHg'", "a pressure unit, not a voltage one", "mV, uV"],
    ),
    (
        "ecg-only",
        "t [s],ECG [mV]\n0,1\n0.1,2\n",
        None,
        "load",
        ["no signal columns besides 't' and 'ECG'"],
    ),
    ("rename-not-in-header", _OK, None, "load-renamed", ["'LVP'", "not in the header"]),
    (
        "nan",
        _OK.replace("0.002,81,101", "0.002,81,NaN"),
        None,
        "load",
        ["'V_lv'", "line 3", "'NaN'", "is NaN"],
    ),
    (
        "infinite",
        _OK.replace("0.004,82", "0.004,-inf"),
        None,
        "load",
        ["'P_lv'", "line 4", "'-inf'", "infinite"],
    ),
    (
        "time-decreasing",
        _OK.replace("0.004,", "0.001,"),
        None,
        "load",
        ["line 4", "t = 0.001 after t = 0.002", "strictly increasing"],
    ),
    (
        "time-duplicated",
        _OK.replace("0.004,", "0.002,"),
        None,
        "load",
        ["duplicated time", "line 4", "0.002"],
    ),
    (
        "pressure-too-high",
        "t [s],P_ao [kPa]\n0,10\n0.01,60\n",
        None,
        "load",
        ["'P_ao'", "line 3", "60 kPa", "450", "400 mmHg"],
    ),
    (
        "pressure-too-low",
        _OK.replace("0.004,82", "0.004,-60"),
        None,
        "load",
        ["'P_lv'", "line 4", "-60", "-50"],
    ),
    (
        "negative-volume",
        _OK.replace("0.002,81,101", "0.002,81,-0.5"),
        None,
        "load",
        ["'V_lv'", "line 3", "-0.5"],
    ),
    (
        "negative-area",
        "t [s],A_mt [mm^2]\n0,300\n0.01,-20\n",
        None,
        "load",
        ["'A_mt'", "line 3", "-20"],
    ),
    (
        "few-samples-sidecar-hr",
        _rows(10, t_step=0.1),
        {"scalars": {"HR": 75}},
        "load",
        ["8 samples per beat", "HR 75"],
    ),
    ("few-samples-split", _rows(10, t_step=0.1), None, "split", ["8 samples per beat", "HR 75"]),
    ("shorter-than-a-beat", _SHORT, None, "split", ["less than one beat", "HR 75"]),
    ("hr-not-estimable", _CYCLES_1_2, None, "estimate", ["cannot estimate the heart rate"]),
    ("sidecar-not-json", _OK, "{noise: 1", "load", ["rec.json", "not valid JSON"]),
    ("sidecar-unknown-key", _OK, {"sigma": {}}, "load", ["rec.json", "'sigma'"]),
    (
        "sidecar-unknown-signal",
        _OK,
        {"noise": {"P_vl": 1.0}},
        "load",
        ["rec.json", "'noise'", "'P_vl'", "unknown signal"],
    ),
    (
        "sidecar-signal-not-a-column",
        _OK,
        {"weights": {"Q_mt": 1.0}},
        "load",
        ["rec.json", "'weights'", "'Q_mt'", "not a column"],
    ),
    (
        "sidecar-std-not-numeric",
        _OK,
        {"noise": {"P_lv": "2"}},
        "load",
        ["rec.json", "'P_lv'", "'2'", "positive"],
    ),
    (
        "sidecar-std-zero",
        _OK,
        {"noise": {"P_lv": 0}},
        "load",
        ["rec.json", "'noise'", "'P_lv'", "value 0"],
    ),
    (
        "sidecar-weight-negative",
        _OK,
        {"weights": {"V_lv": -1.0}},
        "load",
        ["rec.json", "'weights'", "'V_lv'", "-1.0"],
    ),
    (
        "sidecar-unknown-scalar",
        _OK,
        {"scalars": {"CO": 5.0}},
        "load",
        ["rec.json", "'scalars'", "'CO'", "unknown scalar"],
    ),
    (
        "sidecar-scalar-not-finite",
        _OK,
        '{"scalars": {"ESV": NaN}}',
        "load",
        ["rec.json", "'ESV'", "nan", "finite"],
    ),
    (
        "sidecar-ef-percent",
        _OK,
        {"scalars": {"EF": 60}},
        "load",
        ["rec.json", "'EF'", "fraction"],
    ),
]


@pytest.mark.parametrize(
    "text, sidecar, action, fragments", [c[1:] for c in ERRORS], ids=[c[0] for c in ERRORS]
)
def test_errors(tmp_path, text, sidecar, action, fragments):
    path = tmp_path / "rec.csv" if text is None else _write(tmp_path, text, sidecar=sidecar)
    with pytest.raises(DataError) as info:
        if action == "load":
            load_csv(path)
        elif action == "load-renamed":
            load_csv(path, columns={"LVP": "P_lv"})
        else:
            data = load_csv(path)
            split_beats(data, hr=HR) if action == "split" else estimate_heart_rate(data)
    message = str(info.value)
    assert "rec.csv" in message or "rec.json" in message, message
    for fragment in fragments:
        assert fragment in message, message


def test_error_explicit_sidecar_missing_or_truth(tmp_path):
    path = _write(tmp_path, _OK)
    with pytest.raises(DataError, match="nope.json"):
        load_csv(path, sidecar=tmp_path / "nope.json")
    (tmp_path / "rec.truth.json").write_text("{}")
    with pytest.raises(DataError, match=r"rec\.truth\.json.*true parameters"):
        load_csv(path, sidecar=tmp_path / "rec.truth.json")


def test_estimated_hr_other_rates(tmp_path):
    for hr in (50.0, 72.0, 130.0):
        t = np.arange(0, 6.0, 1 / FS)
        p = 80 + 40 * np.maximum(np.sin(2 * np.pi * hr / 60 * t), 0) ** 3  # pulse-like
        path = tmp_path / "hr.csv"
        write_csv(path, t, {"P_ao": p, "V_lv": 100 + 0 * t})
        assert math.isclose(estimate_heart_rate(load_csv(path)), hr, rel_tol=0.01)


# ---- missing samples (empty cells) and the ECG column ----


def test_empty_cells_are_missing_samples(tmp_path):
    t = np.arange(20) / 150.0  # echo: v_mt at 150 Hz, A_mt at 30 frames/s (every 5th row)
    v = 50.0 + np.arange(20.0)
    lines = ["t [s],v_mt [m/s],A_mt [cm^2],ECG [uV]"]
    for i in range(20):
        area = f"{1.0 + 0.1 * i:g}" if i % 5 == 0 else ""
        ecg = "" if i == 7 else f"{100 * i}"
        lines.append(f"{t[i]:.10g},{v[i] / 100:.10g},{area},{ecg}")
    data = load_csv(_write(tmp_path, "\n".join(lines) + "\n"))
    assert data.names == ("v_mt", "A_mt")  # the ECG is not a model signal
    np.testing.assert_allclose(data.signals["v_mt"], v, rtol=1e-12)  # m/s -> cm/s
    a = data.signals["A_mt"]
    filled = np.arange(20) % 5 == 0
    assert np.all(np.isnan(a[~filled]))
    np.testing.assert_allclose(a[filled], 1.0 + 0.1 * np.flatnonzero(filled), rtol=1e-12)
    expected_ecg = 0.1 * np.arange(20.0)  # uV -> mV
    expected_ecg[7] = np.nan
    np.testing.assert_allclose(data.ecg, expected_ecg, rtol=1e-12)
    assert data.units == {"v_mt": "m/s", "A_mt": "cm^2"}


def test_round_trip_with_missing_samples_and_ecg(tmp_path):
    t, sig = _beats(n_beats=1)
    sig["A_mt"] = np.where(np.arange(len(t)) % 5 == 0, 2.0 + np.sin(t), np.nan)
    ecg = np.cos(7 * t)
    ecg[3] = np.nan
    path = tmp_path / "echo.csv"
    write_csv(path, t, sig, units={"A_mt": "mm^2", "ECG": "uV"}, ecg=ecg)
    rows = path.read_text().splitlines()
    assert rows[0] == "t [s],P_lv [mmHg],V_lv [ml],A_mt [mm^2],ECG [uV]"
    assert rows[2].split(",")[3] == "" and rows[1].split(",")[3] != ""  # NaN -> empty cell
    assert rows[4].split(",")[4] == ""
    data = load_csv(path)
    for name, x in sig.items():
        np.testing.assert_array_equal(np.isnan(data.signals[name]), np.isnan(x))
        np.testing.assert_allclose(data.signals[name], x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(data.ecg, ecg, rtol=1e-9, atol=1e-9)
    sig["P_lv"] = sig["P_lv"].copy()
    sig["P_lv"][5] = np.inf
    with pytest.raises(DataError, match="not all finite"):
        write_csv(tmp_path / "bad.csv", t, sig)
    assert not (tmp_path / "bad.csv").exists()


def test_average_of_beats_skips_missing_samples(tmp_path):
    t, sig = _beats(n_beats=3, offsets=(0.0, 6.0, 12.0))  # 400 samples a beat at HR 75, 500 Hz
    p = sig["P_lv"].copy()
    p[400 + 10 : 400 + 20] = np.nan  # beat 2 misses samples 10..19
    p[[30, 430, 830]] = np.nan  # every beat misses sample 30
    a = np.where(np.arange(len(t)) % 5 == 0, 3.0 + t, np.nan)  # A_mt on every 5th row
    path = tmp_path / "holes.csv"
    write_csv(path, t, {"P_lv": p, "A_mt": a})
    data = load_csv(path)
    mean = split_beats(data, hr=HR, average=True)
    beats = split_beats(data, hr=HR)
    assert [b.n for b in beats] == [400, 400, 400]
    raw = sig["P_lv"].reshape(3, 400)
    np.testing.assert_allclose(mean.signals["P_lv"][15], (raw[0, 15] + raw[2, 15]) / 2, rtol=1e-9)
    np.testing.assert_allclose(mean.signals["P_lv"][50], raw[:, 50].mean(), rtol=1e-9)
    assert np.isnan(mean.signals["P_lv"][30])  # missing in every beat: missing
    rows = (3.0 + t).reshape(3, 400)
    np.testing.assert_allclose(mean.signals["A_mt"][::5], rows[:, ::5].mean(axis=0), rtol=1e-9)
    assert np.all(np.isnan(mean.signals["A_mt"][1::5]))


def test_heart_rate_from_the_finite_samples(tmp_path):
    t = np.arange(0, 6.0, 1 / FS)
    p = 80 + 40 * np.maximum(np.sin(2 * np.pi * 72.0 / 60 * t), 0) ** 3
    p[np.random.default_rng(0).random(t.size) < 0.2] = np.nan  # 20 % of samples missing
    p[:100] = np.nan
    path = tmp_path / "hr.csv"
    write_csv(path, t, {"P_ao": p})
    assert math.isclose(estimate_heart_rate(load_csv(path)), 72.0, rel_tol=0.01)


def test_split_beats_keeps_the_ecg(tmp_path):
    t, sig = _beats(n_beats=2)
    path = tmp_path / "ecg.csv"
    write_csv(path, t, sig, ecg=np.sin(t))
    beats = split_beats(load_csv(path), hr=HR)
    np.testing.assert_allclose(beats[1].ecg, np.sin(t[400:800]), rtol=1e-9, atol=1e-12)
