"""Measured pressure/flow/volume curves: CSV in (converted to model units), beats, CSV out.

CSV: a header row `t [s]` (or `t [ms]`) and `NAME [unit]` columns, NAME from
`cvsjax.model.equations.SIGNAL_UNITS` or `ECG` (`[mV]`, `[uV]`), any order. An empty cell is a
missing sample (NaN in the Dataset; NaN = missing, never compared); `t` has no missing cells. An
optional sidecar `FILE.json` beside `FILE.csv`
gives per-signal noise std (in the column's unit), weights and scalar observations (model
units). `FILE.truth.json` (true parameters of synthetic data) is never a sidecar.
Every problem raises `DataError` naming the file and, where it applies, column, line, value.
"""

from __future__ import annotations

import csv
import difflib
import io
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..files import atomic_write_text
from ..model.equations import SIGNAL_UNITS

TIME_UNITS = {"s": 1.0, "ms": 1e-3}
"""Accepted units of the `t` column -> factor to seconds."""

UNIT_FACTORS = {
    "mmHg": {"mmHg": 1.0, "kPa": 7.500616827, "Pa": 0.007500616827},
    "ml": {"ml": 1.0, "mL": 1.0, "l": 1000.0, "L": 1000.0},
    "ml/s": {"ml/s": 1.0, "mL/s": 1.0, "l/min": 1000.0 / 60.0, "L/min": 1000.0 / 60.0},
    "cm^2": {"cm^2": 1.0, "mm^2": 0.01},
    "cm^2/s": {"cm^2/s": 1.0},
    "cm/s": {"cm/s": 1.0, "m/s": 100.0, "mm/s": 0.1},
    "-": {"-": 1.0},
    "mV": {"mV": 1.0, "uV": 1e-3},
}
"""Model unit -> {accepted CSV unit: factor to the model unit} (`mV`: the ECG's unit)."""

ECG = "ECG"
"""Name of the ECG column [mV]: not a model signal, kept in `Dataset.ecg`."""

SCALAR_NAMES = (
    "EDV", "ESV", "SV", "SV_forward", "EF", "regurgitant_volume", "regurgitant_fraction",
    "Q_mt_peak", "P_ao_sys", "P_ao_dia", "P_lv_max", "EDP", "t_Q_mt_peak", "t_mv_open",
    "t_mv_close", "t_A_max", "HR",
)  # fmt: skip
"""Sidecar scalars, in model units: ml, mmHg, ml/s, s, HR in beats/min, EF as a fraction."""

SIDECAR_KEYS = ("noise", "weights", "scalars")
P_RANGE = (-50.0, 400.0)
"""Pressures a heart can produce [mmHg]."""
MIN_SAMPLES_PER_BEAT = 20
FULL_BEAT = 0.95
"""A trailing part spanning at least this fraction of a period counts as a whole beat."""

_HEADER = re.compile(r"^\s*([^\[\]]*?)\s*\[\s*([^\[\]]*?)\s*\]\s*$")


class DataError(ValueError):
    """Bad measured data; the message names the file and, where it applies, column, row, value."""


@dataclass(frozen=True, eq=False)
class Dataset:
    """Sampled curves of one record, in model units.

    `t` [s] strictly increasing, never missing; `signals` name -> values [mmHg, ml, ml/s,
    cm^2, cm^2/s, cm/s, -], NaN = a missing sample (an empty CSV cell), never compared;
    `units` name -> unit written in the CSV header (or the record); `noise` name -> std
    [model unit]; `weights` name -> weight; `scalars` name -> value [ml, mmHg, ml/s, s,
    beats/min, -]; `ecg` the ECG on the same times [mV] (NaN = missing), None without one.
    """

    path: str
    t: np.ndarray
    signals: dict[str, np.ndarray]
    units: dict[str, str]
    noise: dict[str, float] = field(default_factory=dict)
    weights: dict[str, float] = field(default_factory=dict)
    scalars: dict[str, float] = field(default_factory=dict)
    ecg: np.ndarray | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """Signal names in file order."""
        return tuple(self.signals)

    @property
    def n(self) -> int:
        """Number of samples."""
        return len(self.t)

    @property
    def duration(self) -> float:
        """t[-1] - t[0] [s]."""
        return float(self.t[-1] - self.t[0])


def data_error(path, msg: str) -> DataError:
    """A `DataError` whose message starts with `path` (shared by the readers of data files)."""
    return DataError(f"{path}: {msg}")


_KINDS = {
    "s": "time", "mmHg": "pressure", "ml": "volume", "ml/s": "flow", "cm^2": "area",
    "cm^2/s": "area rate", "cm/s": "velocity", "-": "dimensionless", "mV": "voltage",
}  # fmt: skip


def _accepted_of(model: str) -> dict[str, float]:
    return TIME_UNITS if model == "s" else UNIT_FACTORS[model]


def _model_unit(name: str) -> str:
    """The model unit of a column name: `t` [s], `ECG` [mV] or a signal's."""
    return {"t": "s", ECG: "mV"}.get(name) or SIGNAL_UNITS[name]


def accepted_units(name: str) -> dict[str, float]:
    """The units a file may give signal `name` (or "t") in -> factor to the model unit."""
    return _accepted_of(_model_unit(name))


def unit_factor(path, where: str, name: str, unit: str) -> float:
    """Factor from `unit` to the model unit of `name`; an unknown or wrong-kind unit raises
    DataError naming `where` (e.g. "column 'P_lv'")."""
    accepted = accepted_units(name)
    if unit not in accepted:
        model = _model_unit(name)
        kind = next((k for m, k in _KINDS.items() if unit in _accepted_of(m)), None)
        what = f"a {kind} unit, not a {_KINDS[model]} one" if kind else "an unknown unit"
        raise data_error(path, f"{where}: '{unit}' is {what}; accepted: {', '.join(accepted)}")
    return accepted[unit]


def _parse_header(path, header: list[str], columns=None) -> tuple[list[str], list[str]]:
    """Column names and units of the header row (names renamed by `columns`, header name ->
    cvsjax name); every header problem raises DataError."""
    names, units, seen = [], [], set()
    valid = ("t", *SIGNAL_UNITS, ECG)
    columns = dict(columns or {})
    for j, cell in enumerate(header, start=1):
        m = _HEADER.match(cell)
        name, unit = (m.group(1), m.group(2)) if m else (cell.strip(), None)
        seen.add(name)
        name = columns.get(name, name)
        if name not in valid:
            if not name:
                raise data_error(path, f"column {j} of the header has no name")
            close = difflib.get_close_matches(name, valid, n=1)
            hint = f"did you mean '{close[0]}'?" if close else f"expected one of {', '.join(valid)}"
            if ";" in cell or "\t" in cell:
                hint = "columns must be separated by commas"
            raise data_error(
                path, f"unknown column name '{name}' (header cell {cell.strip()!r}); {hint}"
            )
        model = _model_unit(name)
        if unit is None:
            raise data_error(
                path, f"column '{name}' has no unit; expected e.g. '{name} [{model}]' in the header"
            )
        unit_factor(path, f"column '{name}'", name, unit)
        if name in names:
            raise data_error(
                path, f"duplicated column '{name}' (columns {names.index(name) + 1} and {j})"
            )
        names.append(name)
        units.append(unit)
    for key in columns:
        if key not in seen:
            raise data_error(path, f"column {key!r} to rename is not in the header "
                               f"({', '.join(c.strip() for c in header)})")  # fmt: skip
    if "t" not in names:
        raise data_error(path, "missing time column; expected a 't [s]' or 't [ms]' column")
    if not set(names) - {"t", ECG}:
        extra = " and 'ECG'" if ECG in names else ""
        raise data_error(path, f"no signal columns besides 't'{extra}; expected e.g. 'P_lv [mmHg]'")
    return names, units


def _read_rows(path) -> tuple[list[str], list[list[str]], list[int]]:
    """Header, data rows and their 1-based line numbers of the CSV at `path`."""
    p = Path(path)
    if not p.is_file():
        raise data_error(path, "file does not exist" if not p.exists() else "not a file")
    raw = p.read_bytes()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise data_error(
            path, f"not a CSV: not UTF-8 text (byte {exc.start}); expected comma-separated text"
        ) from None
    if "\x00" in text:
        raise data_error(path, "not a CSV: contains NUL bytes (binary file?)")
    if not text.strip():
        raise data_error(path, "file is empty; expected a header 't [s],...' and data rows")
    reader = csv.reader(io.StringIO(text, newline=""))
    header, rows, lines = None, [], []
    try:
        for row in reader:
            if not row or (len(row) == 1 and not row[0].strip()):
                continue  # blank line
            if header is None:
                header = row
            elif len(row) != len(header):
                raise data_error(
                    path,
                    f"not a CSV: line {reader.line_num} has {len(row)} fields, the header "
                    f"has {len(header)}; expected {len(header)} comma-separated values",
                )
            else:
                rows.append(row)
                lines.append(reader.line_num)
    except csv.Error as exc:
        raise data_error(path, f"not a CSV: line {reader.line_num}: {exc}") from None
    return header, rows, lines


def _column(path, name: str, col: int, rows, lines) -> np.ndarray:
    """Column `col` of `rows` as float64, empty cells NaN (missing; not in `t`); non-numbers,
    'nan' typed out, infinities and a column without any value raise DataError."""
    out = np.empty(len(rows))
    for i, row in enumerate(rows):
        text = row[col].strip()
        if not text and name != "t":
            out[i] = math.nan  # a missing sample
            continue
        where = f"column '{name}' line {lines[i]}: value {text!r}"
        if not text:
            raise data_error(path, f"{where} is empty; times may not be missing; expected a number")
        try:
            v = float(text)
        except ValueError:
            raise data_error(path, f"{where} is not a number; expected a decimal number") from None
        if math.isnan(v):
            raise data_error(path, f"{where} is NaN; expected a finite number")
        if math.isinf(v):
            raise data_error(path, f"{where} is infinite; expected a finite number")
        out[i] = v
    if np.all(np.isnan(out)):
        raise data_error(path, f"column '{name}' has no value (all {len(out)} cells empty); "
                           "expected at least one number")  # fmt: skip
    return out


def _check_time(path, t: np.ndarray, col: int, rows, lines) -> None:
    """Strictly increasing time, else DataError with the line and the two times."""
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        now, before = rows[i][col].strip(), rows[i - 1][col].strip()
        if t[i] == t[i - 1]:
            msg = f"duplicated time t = {now} at line {lines[i]} (also at line {lines[i - 1]})"
        else:
            msg = f"time not increasing at line {lines[i]}: t = {now} after t = {before}"
        raise data_error(path, f"{msg}; expected strictly increasing times")


def _check_range(path, name: str, unit: str, x: np.ndarray, col: int, rows, lines) -> None:
    """Pressures within P_RANGE [mmHg]; volumes (but the septal V_spt) and A_mt >= 0; NaN
    (missing) passes."""

    def where(i):
        return f"column '{name}' line {lines[i]}", rows[i][col].strip()

    check_values(path, name, unit, x, where)


def check_values(path, name: str, unit: str, x: np.ndarray, where) -> None:
    """The range check of `_check_range`; `where(i)` -> (item of sample i, its raw text)."""
    if name not in SIGNAL_UNITS:
        return
    model = SIGNAL_UNITS[name]
    if model == "mmHg":
        lo, hi = P_RANGE
        bad, what = np.flatnonzero((x < lo) | (x > hi)), f"between {lo:g} and {hi:g} mmHg"
    elif (model == "ml" and name != "V_spt") or model == "cm^2":
        bad, what = np.flatnonzero(x < 0), f">= 0 {model}"
    else:
        return
    if bad.size:
        i = int(bad[0])
        item, text = where(i)
        raise data_error(
            path,
            f"{item}: value {text} {unit}"
            + (f" (= {x[i]:.6g} {model})" if unit != model else "")
            + f" is not one a heart produces; expected {what}",
        )


def is_number(x) -> bool:
    """A JSON/TOML number (not a bool)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _load_sidecar(path, names: list[str], factors: dict[str, float]):
    """noise [model units], weights and scalars of the sidecar JSON at `path`."""
    p = Path(path)
    if not p.is_file():
        raise data_error(path, "sidecar file does not exist")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise data_error(path, "sidecar is not UTF-8 text; expected a JSON object") from None
    except json.JSONDecodeError as exc:
        raise data_error(
            path, f"sidecar is not valid JSON (line {exc.lineno}): {exc.msg}"
        ) from None
    if not isinstance(doc, dict):
        raise data_error(path, f"sidecar must be a JSON object with keys {', '.join(SIDECAR_KEYS)}")
    for key in doc:
        if key not in SIDECAR_KEYS:
            raise data_error(
                path, f"unknown sidecar key '{key}'; expected only {', '.join(SIDECAR_KEYS)}"
            )
        if not isinstance(doc[key], dict):
            raise data_error(path, f"sidecar key '{key}' must be an object {{name: number}}")
    entries = {
        key: per_signal(path, f"sidecar '{key}'", key, doc.get(key, {}), names, factors)
        for key in ("noise", "weights")
    }
    scalars = {
        name: check_scalar(path, f"sidecar 'scalars' entry '{name}'", name, v)
        for name, v in doc.get("scalars", {}).items()
    }
    return entries["noise"], entries["weights"], scalars


FRACTIONS = ("EF", "regurgitant_fraction", "LA_EF")
"""Scalars given as a fraction between 0 and 1 (not in percent)."""


def check_scalar(path, where: str, name: str, v, names=SCALAR_NAMES) -> float:
    """A checked scalar observation (a name of `names`; finite; HR > 0; FRACTIONS in [0, 1])."""
    if name not in names:
        raise data_error(path, f"{where}: unknown scalar; expected one of {', '.join(names)}")
    if not is_number(v) or not math.isfinite(v):
        raise data_error(path, f"{where}: value {v!r}; expected a finite number")
    if name == "HR" and v <= 0:
        raise data_error(path, f"{where}: value {v!r}; expected a heart rate > 0 beats/min")
    if name in FRACTIONS and not 0 <= v <= 1:
        raise data_error(path, f"{where}: value {v!r}; expected a fraction between 0 and 1")
    return float(v)


def per_signal(path, label, key, entries: dict, names, factors, of="a column of the CSV"):
    """Checked `noise` (std in the column's unit -> model unit, by `factors`) or `weights`
    entries: name -> positive finite number, name among `names`; else DataError."""
    out = {}
    for name, v in entries.items():
        where = f"{label} entry '{name}'"
        if name not in SIGNAL_UNITS:
            close = difflib.get_close_matches(name, SIGNAL_UNITS, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            raise data_error(path, f"{where}: unknown signal{hint}")
        if name not in names:
            raise data_error(path, f"{where}: not {of} ({', '.join(names)})")
        if not is_number(v) or not math.isfinite(v) or v <= 0:
            raise data_error(path, f"{where}: value {v!r}; expected a positive finite number")
        out[name] = float(v) * (factors[name] if key == "noise" else 1.0)
    return out


def _default_sidecar(path) -> Path | None:
    """`FILE.json` beside `FILE.csv` if it exists and is not a `.truth.json`."""
    p = Path(path).with_suffix(".json")
    if p.name.endswith(".truth.json") or not p.is_file():
        return None
    return p


def load_csv(path, sidecar=None, columns: dict[str, str] | None = None) -> Dataset:
    """Read the CSV at `path` (and its sidecar JSON) into a Dataset in model units.

    `sidecar`: path of the JSON; by default `FILE.json` beside `FILE.csv`, if it exists.
    `columns`: header name -> cvsjax name, to rename columns (e.g. {"LVP": "P_lv"}).
    Empty cells are missing samples (NaN); an `ECG` column goes to `Dataset.ecg` [mV].
    """
    path = os.fspath(path)
    header, rows, lines = _read_rows(path)
    if not rows:
        raise data_error(path, "header but no data rows; expected at least one line of values")
    names, units = _parse_header(path, header, columns)
    values = {n: _column(path, n, j, rows, lines) for j, n in enumerate(names)}
    jt = names.index("t")
    t = values.pop("t") * TIME_UNITS[units[jt]]
    _check_time(path, t, jt, rows, lines)
    signals, sig_units, factors, ecg = {}, {}, {}, None
    for j, (name, unit) in enumerate(zip(names, units)):
        if name == "t":
            continue
        if name == ECG:
            ecg = values[name] * UNIT_FACTORS["mV"][unit]
            continue
        factors[name] = UNIT_FACTORS[SIGNAL_UNITS[name]][unit]
        signals[name] = values[name] * factors[name]
        sig_units[name] = unit
        _check_range(path, name, unit, signals[name], j, rows, lines)
    noise, weights, scalars = sidecar_of(path, sidecar, t, signals, factors)
    return Dataset(path, t, signals, sig_units, noise, weights, scalars, ecg)


def sidecar_of(path, sidecar, t, signals, factors):
    """noise [model units], weights and scalars of the sidecar of the data file `path`:
    `sidecar` if given, else `FILE.json` beside it; ({}, {}, {}) without one."""
    noise, weights, scalars = {}, {}, {}
    if sidecar is not None and Path(sidecar).name.endswith(".truth.json"):
        raise data_error(sidecar, "a .truth.json holds true parameters, not a data sidecar")
    side = Path(sidecar) if sidecar is not None else _default_sidecar(path)
    if side is not None:
        noise, weights, scalars = _load_sidecar(os.fspath(side), list(signals), factors)
        if "HR" in scalars:
            _check_samples_per_beat(path, t, scalars["HR"])
    return noise, weights, scalars


def _check_samples_per_beat(path, t: np.ndarray, hr: float) -> None:
    """At least MIN_SAMPLES_PER_BEAT samples with t in the first period 60/hr [s]."""
    count = int(np.sum(t < t[0] + 60.0 / hr))
    if count < MIN_SAMPLES_PER_BEAT:
        raise data_error(
            path,
            f"only {count} samples per beat at HR {hr:g} beats/min; "
            f"expected at least {MIN_SAMPLES_PER_BEAT} (sample faster or check HR)",
        )


def estimate_heart_rate(data: Dataset) -> float:
    """Heart rate [beats/min] from the autocorrelation of the first pressure (else first) signal.

    The peak is chosen on the biased autocorrelation (which favours the period over its
    multiples) among lags leaving 1.5 cycles in the record, after its first zero crossing,
    then located on the correlation coefficient of the overlapping parts (exactly 1 at the
    period of a periodic signal) with a parabola. Only the finite samples of the signal are
    used (missing ones are interpolated over, within the span of the finite ones).
    """
    name = next((n for n in data.names if n.startswith("P_")), data.names[0])
    ok = np.isfinite(data.signals[name])
    t, x = data.t[ok], data.signals[name][ok]
    duration = float(t[-1] - t[0]) if t.size else 0.0
    dt = float(np.median(np.diff(data.t))) if data.n > 1 else 0.0
    n = int(math.floor(duration / dt + 1e-9)) + 1 if dt > 0 else t.size
    x = np.interp(t[0] + dt * np.arange(n), t, x) if t.size else x
    x = x - x.mean() if x.size else x
    spectrum = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(spectrum * np.conj(spectrum), 2 * n)[:n]
    cannot = (
        f"cannot estimate the heart rate from '{name}' ({duration:.3g} s, shorter than "
        "1.5 cycles or not periodic); give HR [beats/min] in the sidecar scalars"
    )
    if n < 4 or ac[0] <= 0:
        raise data_error(data.path, cannot)
    biased = ac / ac[0]
    energy = np.concatenate([[0.0], np.cumsum(x * x)])  # energy[i] = sum of x[:i] ** 2
    lags = np.arange(n)
    with np.errstate(invalid="ignore", divide="ignore"):
        pearson = ac / np.sqrt(energy[n - lags] * (energy[n] - energy[lags]))
    max_lag = int((n - 1) / 1.5)
    below = np.flatnonzero(biased[: max_lag + 1] <= 0)
    if not below.size:
        raise data_error(data.path, cannot)
    k = np.arange(max(int(below[0]), 1), max_lag)
    k = k[(biased[k] > biased[k - 1]) & (biased[k] >= biased[k + 1]) & (biased[k] > 0)]
    if not k.size:
        raise data_error(data.path, cannot)
    lag = int(k[np.argmax(biased[k])])
    w = max(2, lag // 10)
    lo, hi = max(1, lag - w), min(n - 2, lag + w)
    lag = lo + int(np.argmax(pearson[lo : hi + 1]))
    a, b, c = pearson[lag - 1], pearson[lag], pearson[lag + 1]
    shift = 0.5 * (a - c) / (a - 2 * b + c) if a - 2 * b + c < 0 else 0.0
    return float(60.0 / ((lag + shift) * dt))


def split_beats(data: Dataset, hr: float | None = None, average: bool = False):
    """Beats of period T = 60/hr [s] from t[0], each with time from 0 [s]: list of Dataset.

    `hr` [beats/min]: the argument, else `data.scalars["HR"]`, else `estimate_heart_rate`.
    Only complete beats are kept (a trailing part spanning >= 0.95 T counts as one).
    `average=True`: a single Dataset, the beats resampled on the first beat's times and
    averaged sample-wise over the beats not missing there (NaN where all are): a beat's
    value at a grid time is interpolated over its finite samples where its nearest sample
    is not missing, else missing.
    """
    if hr is None:
        hr = data.scalars.get("HR")
    if hr is None:
        hr = estimate_heart_rate(data)
    hr = float(hr)
    if not math.isfinite(hr) or hr <= 0:
        raise data_error(data.path, f"heart rate {hr!r}; expected a positive number of beats/min")
    period = 60.0 / hr
    t = data.t
    _check_samples_per_beat(data.path, t, hr)
    dt = float(np.median(np.diff(t))) if data.n > 1 else 0.0
    index = np.floor((t - t[0]) / period + 1e-9).astype(int)
    beats = []
    for k in range(int(index[-1]) + 1):
        idx = np.flatnonzero(index == k)
        start = t[0] + k * period
        if k == index[-1] and t[-1] - start + dt < FULL_BEAT * period:
            break
        if not idx.size:
            continue
        tk = np.maximum(t[idx] - start, 0.0)
        signals = {n: v[idx].copy() for n, v in data.signals.items()}
        ecg = None if data.ecg is None else data.ecg[idx].copy()
        beats.append(_like(data, tk, signals, hr, ecg))
    if not beats:
        raise data_error(
            data.path,
            f"record spans {data.duration + dt:.4g} s, less than one beat of {period:.4g} s "
            f"at HR {hr:g} beats/min; expected at least {FULL_BEAT:g} of a beat",
        )
    if not average:
        return beats
    grid = beats[0].t
    mean = {n: _nan_mean([_resample(grid, b.t, b.signals[n]) for b in beats]) for n in data.names}
    ecg = None if data.ecg is None else _nan_mean([_resample(grid, b.t, b.ecg) for b in beats])
    return _like(data, grid.copy(), mean, hr, ecg)


def _resample(grid: np.ndarray, t: np.ndarray, x: np.ndarray) -> np.ndarray:
    """`x` (at times `t`) at `grid`: linear over its finite samples where the nearest sample
    is finite, NaN where it is missing (np.interp itself when nothing is missing)."""
    ok = np.isfinite(x)
    if ok.all():
        return np.interp(grid, t, x)
    if not ok.any():
        return np.full(grid.shape, np.nan)
    out = np.interp(grid, t[ok], x[ok])
    j = np.clip(np.searchsorted(t, grid), 1, max(len(t) - 1, 1))
    nearest = np.where(np.abs(grid - t[j - 1]) <= np.abs(t[np.minimum(j, len(t) - 1)] - grid),
                       j - 1, np.minimum(j, len(t) - 1))  # fmt: skip
    return np.where(ok[nearest], out, np.nan)


def _nan_mean(stack) -> np.ndarray:
    """Sample-wise mean over the rows of `stack` that are not NaN; NaN where all are."""
    stack = np.asarray(stack)
    if np.isfinite(stack).all():
        return np.mean(stack, axis=0)
    count = np.sum(np.isfinite(stack), axis=0)
    total = np.sum(np.where(np.isfinite(stack), stack, 0.0), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _like(data: Dataset, t: np.ndarray, signals: dict, hr: float, ecg=None) -> Dataset:
    return Dataset(
        data.path, t, signals, dict(data.units), dict(data.noise), dict(data.weights),
        {**data.scalars, "HR": hr}, ecg,
    )  # fmt: skip


def write_csv(
    path, t, signals: dict[str, np.ndarray], units: dict[str, str] | None = None, ecg=None
):
    """Write `t` [s] and `signals` (model units) to a CSV that `load_csv` reads back.

    `units`: signal name (or "ECG") -> CSV unit (converted from the model unit); default the
    model unit. `ecg` [mV]: an `ECG` column. NaN (missing) is written as an empty cell;
    infinities are refused. 10 significant digits; written to a temporary file beside
    `path`, then renamed over it.
    """
    units = dict(units or {})
    t = np.asarray(t, dtype=np.float64)
    if t.ndim != 1:
        raise data_error(path, f"t must be 1-D, got shape {t.shape}")
    t_unit = units.pop("t", "s")
    if t_unit not in TIME_UNITS:
        raise data_error(
            path, f"unknown unit '{t_unit}' for 't'; accepted: {', '.join(TIME_UNITS)}"
        )
    header = [f"t [{t_unit}]"]
    columns = [t / TIME_UNITS[t_unit]]
    if not np.all(np.isfinite(t)):
        raise data_error(path, "times to write are not all finite")
    columns_out = dict(signals)
    if ecg is not None:
        columns_out[ECG] = ecg
    for name in units:
        if name not in columns_out:
            raise data_error(path, f"unit given for '{name}', which is not among the signals")
    for name, values in columns_out.items():
        if name not in SIGNAL_UNITS and name != ECG:
            raise data_error(path, f"unknown signal '{name}'; expected a name of SIGNAL_UNITS")
        accepted = accepted_units(name)
        unit = units.get(name, _model_unit(name))
        if unit not in accepted:
            raise data_error(
                path, f"unknown unit '{unit}' for '{name}'; accepted: {', '.join(accepted)}"
            )
        x = np.asarray(values, dtype=np.float64)
        if x.shape != t.shape:
            raise data_error(path, f"signal '{name}' has shape {x.shape}, t has {t.shape}")
        if np.all(np.isnan(x)):
            raise data_error(path, f"signal '{name}' has no value (all NaN); load_csv refuses it")
        header.append(f"{name} [{unit}]")
        columns.append(x / accepted[unit])
    table = np.column_stack(columns)
    if np.any(np.isinf(table)):
        raise data_error(path, "values to write are not all finite (or NaN for missing)")
    lines = [",".join(header)] + [
        ",".join("" if math.isnan(v) else f"{v:.10g}" for v in row) for row in table
    ]
    atomic_write_text(path, "\n".join(lines) + "\n")


def scalar_dataset(scalars: dict, label: str = "scalar observations") -> Dataset:
    """A Dataset of scalar observations alone (no curves), e.g. a paper's reported ESV and
    SV: name -> value in model units (ml, mmHg, ml/s, beats/min; EF as a fraction)."""
    for name, value in scalars.items():
        if name not in SCALAR_NAMES:
            raise DataError(f"{label}: unknown scalar {name!r}; expected one of "
                            f"{', '.join(SCALAR_NAMES)}")  # fmt: skip
        if not math.isfinite(float(value)):
            raise DataError(f"{label}: scalar {name} = {value!r}: expected a finite number")
    return Dataset(path=label, t=np.zeros(0), signals={}, units={}, noise={}, weights={},
                   scalars={k: float(v) for k, v in scalars.items()})  # fmt: skip


__all__ = [
    "TIME_UNITS", "UNIT_FACTORS", "ECG", "SCALAR_NAMES", "SIDECAR_KEYS", "P_RANGE",
    "MIN_SAMPLES_PER_BEAT", "FULL_BEAT", "DataError", "Dataset", "data_error", "accepted_units",
    "unit_factor", "check_values", "is_number", "FRACTIONS", "check_scalar", "per_signal",
    "load_csv", "sidecar_of", "estimate_heart_rate", "split_beats", "write_csv",
    "scalar_dataset",
]  # fmt: skip
