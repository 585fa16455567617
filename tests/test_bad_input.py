# ruff: noqa: E501  (a table of cases: one case per line reads best)
"""A catalogue of bad input: parameter files, data CSVs and sidecars, sweep configs and
command-line arguments. Each case asserts the error type and that the message names the
offending item (file, line, column, key, parameter) and its value or what was expected.

`python tests/test_bad_input.py` prints the table of docs/bad_input.md; a test checks
that the table lists every case, so it cannot fall behind.
"""

import os

import numpy as np
import pytest

import cvsjax
from cvsjax.io.data import DataError, load_csv
from cvsjax.io.patient import load_patient
from identification.bayes.posterior import build, load_priors
from identification.studies.cohort import ConfigError, load_sweep_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "bad_input.md")
CSV_OK = "t [s],P_lv [mmHg],Q_mt [ml/s]\n0,5,0\n0.002,6,1\n0.004,7,2\n"
TOML_OK = (
    'preset = "imi"\nn = 4\n[parameters]\nKs = { dist = "uniform", low = 0.04, high = 0.06 }\n'
)

# (id, what, file name, file text (or a dict of name -> text), call, error, must appear)
PARAMS = [
    ("params-not-json", "parameter file that is not JSON", "p.json", "{Ks: 1}", ValueError,
     ["p.json", "not valid JSON"]),
    ("params-not-object", "parameter file holding a list", "p.json", "[1, 2]", ValueError,
     ["p.json", "JSON object"]),
    ("params-unknown-name", "unknown parameter name", "p.json", '{"Kss": 0.05}', ValueError,
     ["Kss", "did you mean 'Ks'"]),
    ("params-not-number", "parameter value that is text", "p.json", '{"Ks": "high"}',
     ValueError, ["p.json", "Ks", "'high'", "expected a number"]),
    ("params-bool", "parameter value true/false", "p.json", '{"dc": true}', ValueError,
     ["p.json", "dc", "True"]),
    ("params-negative", "negative value of a positive parameter", "p.json", '{"Ks": -0.05}',
     ValueError, ["Ks", "-0.05"]),
    ("params-nan", "NaN parameter value", "p.json", '{"omega": NaN}', ValueError,
     ["omega", "nan"]),
    ("params-missing-file", "parameter file that does not exist", None, None, (ValueError, OSError),
     ["missing.json"]),
    ("params-option-unknown", "an option's value that is not one of its values", "p.json", '{"atria": "yes"}',
     ValueError, ["atria", "'yes'", "none", "active"]),
    ("params-option-number", "an option given as a number", "p.json", '{"aortic": 1}',
     ValueError, ["p.json", "aortic", "heaviside", "aperture"]),
    ("params-dc-av-above-amax", "a non-mitral closure defect above its Amax", "p.json", '{"dc_av": 5.0}',
     ValueError, ["dc_av", "5.0", "Amax_av"]),
]  # fmt: skip

DATA = [
    ("csv-not-number", "data value that is not a number", {"d.csv": CSV_OK.replace("0.002,6", "0.002,abc")},
     DataError, ["d.csv", "P_lv", "line 3", "'abc'"]),
    ("csv-empty-time", "empty time cell (an empty signal cell is a missing sample)", {"d.csv": CSV_OK.replace("0.002,6,1", ",6,1")},
     DataError, ["d.csv", "'t'", "line 3", "may not be missing"]),
    ("csv-empty-column", "column with no value at all", {"d.csv": "t [s],P_lv [mmHg],Q_mt [ml/s]\n0,5,\n0.002,6,\n"},
     DataError, ["d.csv", "'Q_mt'", "no value"]),
    ("csv-ecg-unit", "ECG column in a pressure unit", {"d.csv": CSV_OK.replace("Q_mt [ml/s]", "ECG [mmHg]")},
     DataError, ["d.csv", "'ECG'", "'mmHg'", "mV, uV"]),
    ("csv-nan", "NaN in the data", {"d.csv": CSV_OK.replace("0.002,6", "0.002,nan")},
     DataError, ["d.csv", "P_lv", "line 3"]),
    ("csv-unknown-signal", "column that is not a signal", {"d.csv": CSV_OK.replace("Q_mt [ml/s]", "Q_xx [ml/s]")},
     DataError, ["d.csv", "Q_xx"]),
    ("csv-no-unit", "column without a unit", {"d.csv": CSV_OK.replace("P_lv [mmHg]", "P_lv")},
     DataError, ["d.csv", "P_lv", "unit"]),
    ("csv-wrong-unit", "unit that does not fit the signal", {"d.csv": CSV_OK.replace("P_lv [mmHg]", "P_lv [ml]")},
     DataError, ["d.csv", "P_lv", "'ml'", "mmHg"]),
    ("csv-no-time", "no time column", {"d.csv": "P_lv [mmHg]\n5\n6\n"},
     DataError, ["d.csv", "t"]),
    ("csv-time-not-increasing", "time that goes back", {"d.csv": CSV_OK.replace("0.004,7", "0.001,7")},
     DataError, ["d.csv", "line 4"]),
    ("csv-empty", "empty file", {"d.csv": ""}, DataError, ["d.csv"]),
    ("csv-ragged", "row with too few fields", {"d.csv": CSV_OK.replace("0.002,6,1", "0.002,6")},
     DataError, ["d.csv", "line 3"]),
    ("csv-duplicate-column", "a signal twice", {"d.csv": "t [s],P_lv [mmHg],P_lv [mmHg]\n0,1,1\n0.002,2,2\n"},
     DataError, ["d.csv", "P_lv"]),
    ("csv-missing-file", "data file that does not exist", {}, DataError, ["d.csv"]),
    ("sidecar-not-json", "sidecar that is not JSON", {"d.csv": CSV_OK, "d.json": "{noise"},
     DataError, ["d.json"]),
    ("sidecar-unknown-signal", "noise for a signal not in the CSV", {"d.csv": CSV_OK, "d.json": '{"noise": {"P_ao": 1}}'},
     DataError, ["d.json", "P_ao"]),
    ("sidecar-negative-noise", "negative noise std", {"d.csv": CSV_OK, "d.json": '{"noise": {"P_lv": -1}}'},
     DataError, ["d.json", "P_lv", "-1"]),
    ("sidecar-bad-hr", "heart rate that is text", {"d.csv": CSV_OK, "d.json": '{"scalars": {"HR": "fast"}}'},
     DataError, ["d.json", "HR", "fast"]),
]  # fmt: skip

CONFIGS = [
    ("sweep-not-toml", "sweep config that is not TOML", "preset = imi\n", ConfigError,
     ["s.toml", "not valid TOML"]),
    ("sweep-unknown-key", "unknown top-level key", "sead = 1\n" + TOML_OK, ConfigError,
     ["s.toml", "'sead'", "did you mean 'seed'"]),
    ("sweep-unknown-preset", "preset that does not exist", TOML_OK.replace('"imi"', '"imx"'),
     ConfigError, ["s.toml", "'imx'", "imi"]),
    ("sweep-no-n", "no sample size", TOML_OK.replace("n = 4\n", ""), ConfigError,
     ["s.toml", "n "]),
    ("sweep-unknown-parameter", "parameter that does not exist",
     TOML_OK.replace("Ks = {", "Kss = {"), ConfigError, ["s.toml", "Kss", "did you mean 'Ks'"]),
    ("sweep-unknown-dist", "unknown distribution", TOML_OK.replace('"uniform"', '"gauss"'),
     ConfigError, ["s.toml", "Ks", "gauss"]),
    ("sweep-low-above-high", "uniform with low > high",
     TOML_OK.replace("low = 0.04, high = 0.06", "low = 0.06, high = 0.04"), ConfigError,
     ["s.toml", "Ks", "low"]),
    ("sweep-bad-tol", "tolerance out of (0, 1)", "tol = 2\n" + TOML_OK, ConfigError,
     ["s.toml", "tol", "2"]),
    ("sweep-set-option-number", "[set] of an option to a number", TOML_OK + "[set]\natria = 1\n",
     ConfigError, ["s.toml", "[set] atria = 1", "none, active"]),
    ("sweep-unknown-integrator", "integrator that does not exist",
     'integrator = "lsoda"\n' + TOML_OK, ConfigError, ["s.toml", "integrator", "lsoda",
                                                       "rodas4, native"]),
]  # fmt: skip

PRIOR_OK = '[priors]\nKs = { dist = "lognormal", median = 0.05, sigma = 0.5 }\n'

PRIORS = [
    ("priors-not-toml", "priors file that is not TOML", "[priors]\nKs = lognormal\n", ConfigError,
     ["p.toml", "not valid TOML"]),
    ("priors-unknown-table", "a table other than [priors] and [noise]", "[prior]\nKs = 1\n", ConfigError,
     ["p.toml", "[prior]", "did you mean 'priors'"]),
    ("priors-unknown-dist", "a distribution that does not exist", PRIOR_OK.replace('"lognormal"', '"lognorm"'), ConfigError,
     ["p.toml", "[priors] Ks", "'lognorm'", "did you mean 'lognormal'"]),
    ("priors-missing-key", "a distribution without its parameters", '[priors]\nKs = { dist = "normal", mean = 0.05 }\n', ConfigError,
     ["p.toml", "[priors] Ks", "needs std"]),
    ("priors-not-fitted", "a prior for a parameter that is not fitted", PRIOR_OK.replace("Ks =", "omega ="), ConfigError,
     ["p.toml", "'omega', which is not fitted", "Ks"]),
    ("priors-negative-support", "a normal prior below 0 on a positive parameter", '[priors]\nKs = { dist = "normal", mean = 0.05, std = 0.1 }\n', ConfigError,
     ["p.toml", "prior of Ks", "mean = 0.05", "below 0", "low >= 0"]),
    ("priors-noise-unknown-signal", "a noise prior for a signal that is not fitted", '[noise]\nP_ra = { dist = "lognormal", median = 1, sigma = 1 }\n', ConfigError,
     ["p.toml", "noise of 'P_ra'", "not a fitted signal", "P_lv"]),
]  # fmt: skip
"""Priors files given to `cvsjax posterior --fit Ks` on data/imi_a_noisy.csv: (id, what,
file text, error, must appear)."""

CATH = "t [s],P_lv [mmHg],P_ao [mmHg]\n0,5,80\n0.002,6,81\n0.004,7,82\n"
ECHO = "t [s],v_mt [cm/s],A_mt [cm^2]\n0,10,2\n0.002,11,\n0.004,12,2.1\n"


def _manifest(head="", cath="", echo="", cath_file="c.csv"):
    """A two-source manifest (catheter c.csv, echo e.csv) with extra lines per table."""
    return (
        f'[patient]\n{head}\n[[source]]\nname = "cath"\nfile = "{cath_file}"\n{cath}\n'
        f'[[source]]\nname = "echo"\nfile = "e.csv"\n{echo}\n'
    )


def _files(head="", cath="", echo="", **more):
    return {"p.toml": _manifest(head, cath, echo), "c.csv": CATH, "e.csv": ECHO, **more}


def _record(names, units):
    """A WFDB record r.hea / r.dat written by wfdb itself (two channels, 250 Hz)."""

    def write(folder):
        wfdb = pytest.importorskip("wfdb")
        p = [[5.0, 80.0], [6.0, 81.0], [7.0, 82.0]]
        wfdb.wrsamp(
            "r",
            fs=250,
            units=list(units),
            sig_name=list(names),
            p_signal=np.array(p),
            fmt=["16", "16"],
            adc_gain=[100.0, 100.0],
            baseline=[0, 0],
            write_dir=str(folder),
        )

    return write


# (id, what, files: name -> text (or a writer of the folder), path to load, error, must appear)
PATIENTS = [
    ("manifest-not-toml", "patient manifest that is not TOML", {"p.toml": "[[source]\nfile = 1\n"}, "p.toml",
     DataError, ["p.toml", "not valid TOML", "line 1"]),
    ("manifest-unknown-key", "unknown top-level key", {**_files(), "p.toml": "sorce = 1\n" + _manifest()}, "p.toml",
     DataError, ["p.toml", "'sorce'", "did you mean 'source'"]),
    ("manifest-unknown-patient-key", "unknown [patient] key", _files(head="beat = 'each'"), "p.toml",
     DataError, ["p.toml", "[patient]", "'beat'", "did you mean 'beats'"]),
    ("source-unknown-key", "unknown [[source]] key", _files(echo="flow_aera = 'A_mt'"), "p.toml",
     DataError, ["p.toml", "source 'echo'", "'flow_aera'", "did you mean 'flow_area'"]),
    ("source-no-file", "source without a file", {"p.toml": "[[source]]\nname = \"cath\"\n"}, "p.toml",
     DataError, ["p.toml", "source 'cath'", "file is missing"]),
    ("source-file-missing", "source file that does not exist", {"p.toml": _manifest(), "e.csv": ECHO}, "p.toml",
     DataError, ["p.toml", "source 'cath'", "'c.csv'", "c.csv does not exist"]),
    ("source-no-time", "source file without a time column", _files(**{"c.csv": "P_lv [mmHg]\n5\n6\n"}), "p.toml",
     DataError, ["c.csv", "missing time column"]),
    ("source-duplicate-name", "two sources of one name", {**_files(), "p.toml": _manifest().replace('"echo"', '"cath"')}, "p.toml",
     DataError, ["p.toml", "source 2", "'cath'", "also that of source 1"]),
    ("source-signal-twice", "a signal in two sources", _files(**{"e.csv": ECHO.replace("A_mt [cm^2]", "P_ao [mmHg]").replace(",\n", ",80\n")}), "p.toml",
     DataError, ["p.toml", "'P_ao'", "source 'cath'", "source 'echo'"]),
    ("baseline-unknown-signal", "baseline of a signal not in the source", _files(cath="baseline = { P_pu = 'offset' }"), "p.toml",
     DataError, ["p.toml", "source 'cath'", "baseline", "'P_pu'", "not a signal of the source"]),
    ("baseline-bad-kind", "baseline neither offset nor drift", _files(cath="baseline = { P_lv = 'linear' }"), "p.toml",
     DataError, ["p.toml", "source 'cath'", "'P_lv'", "'linear'", "'offset' or 'drift'"]),
    ("baseline-area", "baseline of an area", _files(echo="baseline = { A_mt = 'offset' }"), "p.toml",
     DataError, ["p.toml", "source 'echo'", "'A_mt'", "not a cm^2 signal"]),
    ("scalar-unknown", "unknown patient scalar", _files(head="scalars = { EFF = 0.5 }"), "p.toml",
     DataError, ["p.toml", "[patient.scalars] EFF", "unknown scalar", "E_over_A"]),
    ("scalar-ef-percent", "EF in percent", _files(head="scalars = { EF = 55 }"), "p.toml",
     DataError, ["p.toml", "[patient.scalars] EF", "55", "fraction"]),
    ("beats-unknown", "beats not one of the five words", _files(head="beats = 'all'"), "p.toml",
     DataError, ["p.toml", "beats = 'all'", "auto, chain, record, ensemble, each"]),
    ("fit-beats-unknown", "fit_beats neither accepted nor all", _files(head="fit_beats = 'some'"), "p.toml",
     DataError, ["p.toml", "fit_beats = 'some'", "accepted, all"]),
    ("exclude-not-indices", "exclude not a list of beat indices", _files(head="exclude = [2.5]"), "p.toml",
     DataError, ["p.toml", "exclude = [2.5]", "beat indices"]),
    ("reference-unknown", "reference that is not a source", _files(head="reference = 'cathh'"), "p.toml",
     DataError, ["p.toml", "reference = 'cathh'", "'cath', 'echo'"]),
    ("flow-area-no-velocity", "flow_area on a source without v_mt", _files(cath="flow_area = 'A_mt'"), "p.toml",
     DataError, ["p.toml", "source 'cath'", "flow_area", "no v_mt column"]),
    ("flow-area-no-area", "flow_area = 'A_mt' without an A_mt column", _files(echo="flow_area = 'A_mt'", **{"e.csv": "t [s],v_mt [cm/s]\n0,10\n0.002,11\n"}), "p.toml",
     DataError, ["p.toml", "source 'echo'", "flow_area = 'A_mt'", "no A_mt column"]),
    ("flow-area-negative", "negative flow_area", _files(echo="flow_area = -3.0"), "p.toml",
     DataError, ["p.toml", "source 'echo'", "flow_area = -3.0", "area > 0 [cm^2]"]),
    ("flow-area-text", "flow_area text other than A_mt", _files(echo="flow_area = 'annulus'"), "p.toml",
     DataError, ["p.toml", "source 'echo'", "'annulus'", "\"A_mt\""]),
    ("clock-offset-text", "clock_offset that is not a number", _files(echo="clock_offset = '2 s'"), "p.toml",
     DataError, ["p.toml", "source 'echo'", "clock_offset = '2 s'", "number of seconds"]),
    ("annotations-missing", "annotations file that does not exist", _files(cath="annotations = 'c.atr'"), "p.toml",
     DataError, ["p.toml", "source 'cath'", "annotations = 'c.atr'", "does not exist"]),
    ("wfdb-no-units", "WFDB channel without units", {"r": _record(("LVP", "ABP"), ("NU", "mmHg"))}, "r.hea",
     DataError, ["r: signal 'LVP' (channel 1) has no units", "mmHg, kPa, Pa"]),
    ("wfdb-unknown-unit", "WFDB channel in an unknown unit", {"r": _record(("LVP", "ABP"), ("mmHg", "cmH2O"))}, "r.hea",
     DataError, ["r: signal 'ABP' (channel 2)", "'cmH2O'", "mmHg, kPa, Pa"]),
    ("wfdb-nothing-mapped", "WFDB record with no channel cvsjax knows", {"r": _record(("FOO", "BAR"), ("mmHg", "mmHg"))}, "r.hea",
     DataError, ["r: no channel maps", "FOO, BAR", "LVP->P_lv"]),
    ("wfdb-missing-file", "WFDB record that does not exist", {}, "r.hea",
     DataError, ["r.hea", "does not exist"]),
    ("wfdb-in-manifest-missing", "manifest source naming a missing WFDB record", {"p.toml": _manifest(cath_file="cat.hea"), "e.csv": ECHO}, "p.toml",
     DataError, ["p.toml", "source 'cath'", "'cat.hea'", "does not exist"]),
]  # fmt: skip

CLI = [
    ("cli-unknown-preset", "--preset that does not exist", ["simulate", "--preset", "imx"],
     ["imx", "did you mean 'imi'", "healthy"]),
    ("cli-set-no-equals", "--set without NAME=VALUE", ["simulate", "--preset", "imi", "--set", "Ks"],
     ["Ks", "NAME=VALUE"]),
    ("cli-set-unknown", "--set of an unknown parameter", ["simulate", "--preset", "imi", "--set", "Kss=1"],
     ["Kss", "did you mean 'Ks'"]),
    ("cli-set-not-number", "--set value that is not a number", ["simulate", "--preset", "imi", "--set", "Ks=high"],
     ["Ks", "high"]),
    ("cli-fit-unknown", "--fit of an unknown parameter",
     ["fit", "data/imi_a_clean.csv", "--preset", "imi", "--fit", "Ks,omga"], ["omga", "omega"]),
    ("cli-method-unknown", "sensitivity --method that does not exist",
     ["sensitivity", "--preset", "imi", "--names", "Ks", "--method", "sobl"], ["sobl"]),
    ("cli-metric-unknown", "sensitivity --metrics that does not exist",
     ["sensitivity", "--preset", "imi", "--names", "Ks", "--metrics", "ESVV"], ["ESVV", "ESV"]),
    ("cli-signal-unknown", "identifiability --signals that is not a signal",
     ["identifiability", "--preset", "imi", "--signals", "P_lvv", "--names", "Ks"], ["P_lvv", "P_lv"]),
    ("cli-set-option-unknown", "--set of an option to a value it does not have", ["simulate", "--preset", "imi", "--set", "atria=both"],
     ["atria", "'both'", "none", "active"]),
    ("cli-signal-needs-atria", "a data signal the configuration lacks (P_la without atria)",
     ["fit", "data/imi_atria_noisy.csv", "--preset", "imi", "--fit", "Ks"], ["imi_atria_noisy.csv", "'P_la'", "active atria", "--set atria=active"]),
    ("cli-no-a-wave-without-atria", "identifiability --without-a-wave of a model without atria",
     ["identifiability", "--preset", "imi", "--signals", "P_lv,Q_mt", "--names", "Ks", "--without-a-wave"], ["without_a_wave", "active atria"]),
    ("cli-posterior-priors-missing", "posterior --priors naming a file that does not exist",
     ["posterior", "data/imi_a_noisy.csv", "--preset", "imi", "--fit", "Ks", "--priors", "missing.toml"], ["missing.toml", "cannot read"]),
    ("cli-posterior-noise-unknown", "posterior --noise-unknown of a signal the data has not",
     ["posterior", "data/imi_a_noisy.csv", "--preset", "imi", "--fit", "Ks", "--noise-unknown", "P_ra"], ["--noise-unknown P_ra", "not a signal of the data", "P_lv"]),
    ("cli-posterior-along-unfitted", "posterior --along a parameter that is not fitted",
     ["posterior", "data/imi_a_noisy.csv", "--preset", "imi", "--fit", "Ks,dc", "--along", "Amax"], ["--along Amax", "not fitted", "Ks, dc, shift"]),
    ("cli-native-exact-law", "the native integrator asked for the exact law",
     ["simulate", "--preset", "imi", "--valve-law", "exact", "--integrator", "native"], ["NativeRodas4", "smooth valve law only", "cvsjax.Rodas4"]),
]  # fmt: skip


def _recording(ecg=True, hz=250.0, seconds=4.0):
    """A catheter CSV (P_lv, and an ECG with beats, or a flat one) as text."""
    t = np.arange(int(seconds * hz)) / hz
    beats = np.cumsum(0.8 + 0.05 * np.sin(np.arange(12)))
    spikes = sum(np.exp(-0.5 * ((t - b) / 0.012) ** 2) for b in beats)
    p = 10 + 80 * sum(np.exp(-0.5 * ((t - b - 0.15) / 0.08) ** 2) for b in beats)
    e = spikes if ecg else np.zeros_like(t)
    rows = "".join(f"{a:.5f},{b:.4f},{c:.4f}\n" for a, b, c in zip(t, p, e))
    return "t [s],P_lv [mmHg],ECG [mV]\n" + rows


RECORDINGS = [
    ("fit-ecg-no-beats", "fit of a recording whose ECG has no beat", {"c.csv": _recording(ecg=False)},
     ["c.csv"], ["c.csv: ECG", "no R peaks"]),
    ("fit-one-beat-chained", "a record of one beat fitted with --beats chain", {"c.csv": _recording(seconds=1.2)},
     ["c.csv", "--beats", "chain"], ["c.csv: ECG", "beats = 'chain' needs at least two beats", "--beats record", "--set HR="]),
    ("fit-source-not-timed", "a source with neither beats of its own nor a clock_offset",
     {"c.csv": _recording(), "e.csv": "t [s],v_mt [cm/s]\n" + "".join(f"{i / 150:.5f},{i % 7}\n" for i in range(600)),
      "p.toml": '[[source]]\nname = "cath"\nfile = "c.csv"\n[[source]]\nname = "echo"\nfile = "e.csv"\n'},
     ["p.toml"], ["p.toml", "source 'echo'", "no ECG, annotations or pressure", "clock_offset"]),
    ("fit-too-coarse", "a record sampled at 30 Hz (24 samples per beat)", {"c.csv": _recording(hz=30.0), "c.json": '{"scalars": {"HR": 75}}'},
     ["c.csv"], ["c.csv", "'P_lv' is sampled at 30 Hz (24 samples per beat at 75 beats/min)", "valve events", "at least 40 Hz"]),
    ("fit-baseline-unknown", "--baseline of a signal the data has not", {"c.csv": _recording()},
     ["c.csv", "--baseline", "P_ao=drift"], ["--baseline P_ao", "not a signal of the data", "P_lv"]),
    ("fit-baseline-kind", "--baseline that is neither offset nor drift", {"c.csv": _recording()},
     ["c.csv", "--baseline", "P_lv=linear"], ["--baseline 'P_lv=linear'", "SIGNAL=drift"]),
]  # fmt: skip
"""Recordings given to `cvsjax fit`: (id, what, files, fit arguments, must appear)."""

CASES = [c[0] for c in PARAMS + DATA + CONFIGS + PRIORS + PATIENTS + CLI + RECORDINGS]


@pytest.mark.parametrize("case", PARAMS, ids=[c[0] for c in PARAMS])
def test_parameter_files(case, tmp_path):
    _, _, name, text, error, needles = case
    path = tmp_path / (name or "missing.json")
    if text is not None:
        path.write_text(text)
    with pytest.raises(error) as info:
        cvsjax.load_json(path, cvsjax.preset("imi"))
    _names_all(str(info.value), needles)


@pytest.mark.parametrize("case", DATA, ids=[c[0] for c in DATA])
def test_data_files(case, tmp_path):
    _, _, files, error, needles = case
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    with pytest.raises(error) as info:
        load_csv(tmp_path / "d.csv")
    _names_all(str(info.value), needles)


def _write_patient_files(case, folder):
    for name, text in case[2].items():
        text(folder) if callable(text) else (folder / name).write_text(text)


@pytest.mark.parametrize("case", PATIENTS, ids=[c[0] for c in PATIENTS])
def test_patient_files(case, tmp_path):
    _, _, files, entry, error, needles = case
    _write_patient_files(case, tmp_path)
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(error) as info:
        load_patient(tmp_path / entry)
    _names_all(str(info.value), needles)
    assert sorted(os.listdir(tmp_path)) == before  # nothing written


@pytest.mark.parametrize("case", CONFIGS, ids=[c[0] for c in CONFIGS])
def test_sweep_configs(case, tmp_path):
    _, _, text, error, needles = case
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(error) as info:
        load_sweep_config(tmp_path / "s.toml")
    _names_all(str(info.value), needles)


@pytest.mark.parametrize("case", PRIORS, ids=[c[0] for c in PRIORS])
def test_priors_files(case, tmp_path):
    _, _, text, error, needles = case
    (tmp_path / "p.toml").write_text(text)
    with pytest.raises(error) as info:
        _posterior_of_priors(tmp_path / "p.toml")
    _names_all(str(info.value), needles)


def _posterior_of_priors(path):
    """What `cvsjax posterior data/imi_a_noisy.csv --fit Ks --priors PATH` checks first."""
    priors, noise = load_priors(path)
    data = load_csv(os.path.join(ROOT, "data", "imi_a_noisy.csv"))
    build(data, cvsjax.preset("imi"), ("Ks",), priors=priors, noise=noise,
          where=f"posterior: {path}")  # fmt: skip


def _run_cli(argv, out):
    """`cvsjax ARGV --out OUT` in this process (as the console script runs it): (status,
    stderr)."""
    import contextlib
    import io

    from cvsjax.cli import main

    err = io.StringIO()
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                status = main([*argv, "--out", str(out)])
            except SystemExit as exc:  # argparse's usage errors
                status = exc.code
    finally:
        os.chdir(cwd)
    return status, err.getvalue()


@pytest.mark.parametrize("case", CLI, ids=[c[0] for c in CLI])
def test_command_line(case, tmp_path):
    _, _, argv, needles = case
    status, stderr = _run_cli(argv, tmp_path / "out")
    assert status == 2, stderr[-2000:]  # a usage error, not a traceback
    assert "Traceback" not in stderr
    _names_all(stderr, needles)
    assert not (tmp_path / "out").exists() or not os.listdir(tmp_path / "out")  # no partial output


@pytest.mark.parametrize("case", RECORDINGS, ids=[c[0] for c in RECORDINGS])
def test_recordings_given_to_fit(case, tmp_path):
    _, _, files, args, needles = case
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    argv = ["fit", *[str(tmp_path / a) if a in files else a for a in args], "--preset", "imi",
            "--fit", "Ks"]  # fmt: skip
    status, stderr = _run_cli(argv, tmp_path / "out")
    assert status == 2, stderr[-2000:]
    assert "Traceback" not in stderr
    _names_all(stderr, needles)
    assert not (tmp_path / "out").exists()  # nothing written


def _names_all(message, needles):
    for needle in needles:
        assert needle in message, f"{needle!r} not in: {message}"


def test_the_catalogue_is_big_and_documented():
    assert len(CASES) >= 30 and len(set(CASES)) == len(CASES)
    doc = open(DOC).read()
    missing = [c for c in CASES if f"`{c}`" not in doc]
    assert not missing, f"docs/bad_input.md lacks {missing}: run python tests/test_bad_input.py"


def _table():
    import tempfile

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for case in PARAMS + DATA + CONFIGS + PRIORS + PATIENTS + CLI + RECORDINGS:
            cid, what = case[0], case[1]
            try:
                if case in PARAMS:
                    test_parameter_files(case, _fresh(tmp, cid))
                elif case in DATA:
                    test_data_files(case, _fresh(tmp, cid))
                elif case in CONFIGS:
                    test_sweep_configs(case, _fresh(tmp, cid))
                elif case in PRIORS:
                    test_priors_files(case, _fresh(tmp, cid))
                elif case in PATIENTS:
                    test_patient_files(case, _fresh(tmp, cid))
                message = _message(case, _fresh(tmp, cid + "-m"))
            except AssertionError as err:
                message = f"FAILS: {err}"
            rows.append(f"| `{cid}` | {what} | {message.replace('|', '/')} |")
    return "\n".join(rows)


def _fresh(tmp, name):
    import pathlib

    path = pathlib.Path(tmp) / name
    path.mkdir()
    return path


def _message(case, tmp_path):
    """The message a user sees for `case` (paths shortened to their file name)."""
    try:
        if case in PARAMS:
            _, _, name, text, *_ = case
            path = tmp_path / (name or "missing.json")
            if text is not None:
                path.write_text(text)
            cvsjax.load_json(path, cvsjax.preset("imi"))
        elif case in DATA:
            for name, text in case[2].items():
                (tmp_path / name).write_text(text)
            load_csv(tmp_path / "d.csv")
        elif case in CONFIGS:
            (tmp_path / "s.toml").write_text(case[2])
            load_sweep_config(tmp_path / "s.toml")
        elif case in PRIORS:
            (tmp_path / "p.toml").write_text(case[2])
            _posterior_of_priors(tmp_path / "p.toml")
        elif case in PATIENTS:
            _write_patient_files(case, tmp_path)
            load_patient(tmp_path / case[3])
        elif case in RECORDINGS:
            _, _, files, args, _ = case
            for name, text in files.items():
                (tmp_path / name).write_text(text)
            argv = ["fit", *[str(tmp_path / a) if a in files else a for a in args], "--preset",
                    "imi", "--fit", "Ks"]  # fmt: skip
            line = _run_cli(argv, tmp_path / "out")[1].strip().splitlines()[-1]
            return line.replace(str(tmp_path) + os.sep, "")
        else:
            return _run_cli(case[2], tmp_path / "out")[1].strip().splitlines()[-1]
    except Exception as err:  # noqa: BLE001 - shown as the user would see it
        return f"{type(err).__name__}: {err}".replace(str(tmp_path) + os.sep, "")
    return "no error"


DOC_HEAD = """# Bad input: what cvsjax says

Every case below is a test (`tests/test_bad_input.py`): the error type is asserted and
the message must name the offending file, line, column, key or parameter. Regenerate
this table with `python tests/test_bad_input.py > docs/bad_input.md` after adding a case.
Priors files (`cvsjax posterior --priors`) are checked by `identification.bayes.posterior`.
Command-line errors exit with status 2 and write no output files. Patient files (manifests,
their sources, WFDB records) are checked through `cvsjax.io.patient.load_patient`, recordings
given to a fit (beats, clocks, sampling) through `cvsjax fit`; the tests assert that nothing
is written.

| case | input | message |
|---|---|---|"""

if __name__ == "__main__":
    print(DOC_HEAD)
    print(_table())
