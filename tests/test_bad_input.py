# ruff: noqa: E501  (a table of cases: one case per line reads best)
"""A catalogue of bad input: parameter files, data CSVs and sidecars, sweep configs and
command-line arguments. Each case asserts the error type and that the message names the
offending item (file, line, column, key, parameter) and its value or what was expected.

`python tests/test_bad_input.py` prints the table of docs/bad_input.md; a test checks
that the table lists every case, so it cannot fall behind.
"""

import os

import pytest

import cvsjax
from cvsjax.data import DataError, load_csv
from identification.cohort import ConfigError, load_sweep_config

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
]  # fmt: skip

DATA = [
    ("csv-not-number", "data value that is not a number", {"d.csv": CSV_OK.replace("0.002,6", "0.002,abc")},
     DataError, ["d.csv", "P_lv", "line 3", "'abc'"]),
    ("csv-empty-cell", "empty data cell", {"d.csv": CSV_OK.replace("0.002,6,1", "0.002,,1")},
     DataError, ["d.csv", "P_lv", "line 3"]),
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
]  # fmt: skip

CASES = [c[0] for c in PARAMS + DATA + CONFIGS + CLI]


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


@pytest.mark.parametrize("case", CONFIGS, ids=[c[0] for c in CONFIGS])
def test_sweep_configs(case, tmp_path):
    _, _, text, error, needles = case
    (tmp_path / "s.toml").write_text(text)
    with pytest.raises(error) as info:
        load_sweep_config(tmp_path / "s.toml")
    _names_all(str(info.value), needles)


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
        for case in PARAMS + DATA + CONFIGS + CLI:
            cid, what = case[0], case[1]
            try:
                if case in PARAMS:
                    test_parameter_files(case, _fresh(tmp, cid))
                elif case in DATA:
                    test_data_files(case, _fresh(tmp, cid))
                elif case in CONFIGS:
                    test_sweep_configs(case, _fresh(tmp, cid))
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
        else:
            return _run_cli(case[2], tmp_path / "out")[1].strip().splitlines()[-1]
    except Exception as err:  # noqa: BLE001 - shown as the user would see it
        return f"{type(err).__name__}: {err}".replace(str(tmp_path) + os.sep, "")
    return "no error"


DOC_HEAD = """# Bad input: what cvsjax says

Every case below is a test (`tests/test_bad_input.py`): the error type is asserted and
the message must name the offending file, line, column, key or parameter. Regenerate
this table with `python tests/test_bad_input.py > docs/bad_input.md` after adding a case.
Command-line errors exit with status 2 and write no output files.

| case | input | message |
|---|---|---|"""

if __name__ == "__main__":
    print(DOC_HEAD)
    print(_table())
