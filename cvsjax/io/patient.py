"""A measured patient: one or more sources (a catheter record, an echo file, ...), each a
Dataset on its own clock, plus scalar observations; read from a TOML manifest, a CSV or a
WFDB record (data/README.md, "Patients: manifests").

Every problem of a manifest raises `cvsjax.io.data.DataError` naming the manifest, the source
(by name or number) and the key, the value and what was expected, before any data is used.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..files import atomic_write_text
from ..model.chambers import CHAMBER_GROUP_TYPES
from .beats import Annotations, load_annotations
from .data import (
    SCALAR_NAMES,
    SIGNAL_UNITS,
    UNIT_FACTORS,
    DataError,
    Dataset,
    check_scalar,
    data_error,
    is_number,
    load_csv,
    per_signal,
)
from .records import load_wfdb, load_wfdb_annotations

MANIFEST_KEYS = ("patient", "source")
PATIENT_KEYS = ("beats", "reference", "scalars", "scalar_sigma", "fit_beats", "exclude",
                "fit_run_in", "fit_start")  # fmt: skip
SOURCE_KEYS = (
    "name", "file", "columns", "noise", "weights", "baseline", "clock_offset", "fit_offset",
    "annotations", "beat_signal", "flow_area",
)  # fmt: skip
BEAT_MODES = ("auto", "chain", "record", "ensemble", "each")
"""How beats are used: chosen by the fit ("auto"), the beats chained as the heart beat them,
the whole record at one heart rate, one ensemble-averaged beat, or each beat as the steady
state of its own RR interval (`identification.fitting.recording`)."""
FIT_BEATS = ("accepted", "all")
"""Which chained beats' samples enter the residuals: those the RR rule accepts, or all."""
BASELINES = ("offset", "drift")
"""An additive baseline fitted to a signal: a constant, or a constant plus a slope in time."""
BASELINE_UNITS = ("mmHg", "ml", "ml/s", "cm/s")
"""Model units of the signals that may have a baseline: pressures (zeroing), volumes
(conductance's parallel volume), flows and velocities; not areas, area rates or `e`."""
PATIENT_SCALARS = (
    *SCALAR_NAMES,
    *(n for g in CHAMBER_GROUP_TYPES.values() for n in g.echo_scalars),
)
"""Names of [patient.scalars]: the sidecar scalars and the chamber groups' echo scalars
(`ChamberGroup.echo_scalars`: E/A, LA volumes [ml], LA EF)."""


@dataclass(frozen=True, eq=False)
class Source:
    """One device's record of a patient, on its own clock.

    `data` in model units (NaN = missing; `data.ecg` its ECG [mV] if any); `annotations`
    beat times on this source's clock; `clock_offset` [s]: time on the reference clock =
    this source's time + clock_offset, approximate, None = unknown (found from the beats; 0
    for a single source); `fit_offset` whether the fit refines it; `baseline` signal ->
    "offset" | "drift" (an additive baseline fitted); `beat_signal` the pressure whose
    upstroke times the beats when there is no ECG or annotations.
    """

    name: str
    data: Dataset
    annotations: Annotations | None = None
    clock_offset: float | None = None
    fit_offset: bool = True
    baseline: dict[str, str] = field(default_factory=dict)
    beat_signal: str | None = None


@dataclass(frozen=True, eq=False)
class Patient:
    """Sources and scalar observations of one patient.

    `scalars` name -> value in model units (ml, mmHg, s; HR beats/min; EF, LA_EF fractions);
    `scalar_sigma` name -> std [same unit]; `beats` one of BEAT_MODES; `reference` the name
    of the source whose beats time the others (None: the fit chooses); `fit_beats` one of
    FIT_BEATS (mode "chain": which beats' samples are fitted; every beat is integrated);
    `exclude` reference beats (their indices, as a fit reports them) whose samples are not
    fitted; `fit_run_in` fits the chain's run-in RR interval (`identification.fitting.problem.
    RUN_IN`); `fit_start` (default) the chain's start volumes, as departures from the
    run-in's steady state (`identification.fitting.problem.START`): the rhythm before a record is
    unknown and the model relaxes over many beats.
    """

    path: str
    sources: tuple[Source, ...]
    scalars: dict[str, float] = field(default_factory=dict)
    scalar_sigma: dict[str, float] = field(default_factory=dict)
    beats: str = "auto"
    reference: str | None = None
    fit_beats: str = "accepted"
    exclude: tuple[int, ...] = ()
    fit_run_in: bool = False
    fit_start: bool = True

    @property
    def signal_names(self) -> tuple[str, ...]:
        """The signals of all sources, in source order (each in one source only)."""
        return tuple(n for s in self.sources for n in s.data.names)


def _is_record(path: str) -> bool:
    return path.endswith(".hea") or (not Path(path).suffix and Path(path + ".hea").is_file())


def _load_data(path: str, columns=None) -> Dataset:
    """A CSV or a WFDB record (by its name) as a Dataset."""
    if _is_record(path):
        return load_wfdb(path, columns)
    return load_csv(path, columns=columns)


def load_patient(path) -> Patient:
    """The patient of a `.toml` manifest, a `.csv` (one source, its sidecar as load_csv's)
    or a WFDB record (`.hea`, one source)."""
    path = os.fspath(path)
    if path.endswith(".toml"):
        return _load_manifest(path)
    if path.endswith(".csv") or _is_record(path):
        return patient_from_files([path])
    if not Path(path).exists():
        raise data_error(path, "file does not exist")
    raise data_error(path, "expected a .toml manifest, a .csv or a WFDB record (.hea)")


def patient_from_files(paths) -> Patient:
    """One source per CSV or WFDB record of `paths`, named by the file's stem; the sidecars'
    scalars are the patient's (the same scalar in two sidecars must agree)."""
    paths = [os.fspath(p) for p in paths]
    if not paths:
        raise DataError("no data files given; expected at least one CSV or WFDB record")
    sources, where = [], {}
    for path in paths:
        name = Path(path[:-4] if path.endswith(".hea") else path).stem
        if name in where:
            raise data_error(path, f"source name '{name}' (the file stem) is also that of "
                               f"{where[name]}; rename one file")  # fmt: skip
        where[name] = path
        sources.append(Source(name, _load_data(path)))
    label = ", ".join(paths)
    _check_one_source_each(label, sources)
    return Patient(label, tuple(sources), _sidecar_scalars(label, sources))


def _check_one_source_each(label, sources) -> None:
    seen = {}
    for s in sources:
        for n in s.data.names:
            if n in seen:
                msg = f"signal '{n}' is in source '{seen[n]}' and in source '{s.name}'"
                raise data_error(label, f"{msg}; a signal may come from one source only")
            seen[n] = s.name


def _sidecar_scalars(label, sources) -> dict[str, float]:
    scalars, of = {}, {}
    for s in sources:
        for n, v in s.data.scalars.items():
            if n in scalars and scalars[n] != v:
                raise data_error(label, f"scalar '{n}' is {scalars[n]:g} in the sidecar of source "
                                    f"'{of[n]}' and {v:g} in that of '{s.name}'")  # fmt: skip
            scalars[n], of[n] = v, s.name
    return scalars


# ---- manifests ----


def _suggest(key, valid) -> str:
    close = difflib.get_close_matches(key, valid, n=1)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _check_keys(path, where: str, table: dict, valid) -> None:
    for key in table:
        if key not in valid:
            raise data_error(path, f"{where}unknown key '{key}'{_suggest(key, valid)}; expected "
                               f"{', '.join(valid)}")  # fmt: skip


def _table(path, where: str, value, what: str) -> dict:
    if not isinstance(value, dict):
        raise data_error(path, f"{where} = {value!r}: expected a table {{{what}}}")
    return value


def _load_manifest(path: str) -> Patient:
    p = Path(path)
    if not p.is_file():
        raise data_error(path, "manifest does not exist" if not p.exists() else "not a file")
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise data_error(path, "not UTF-8 text; expected a TOML manifest") from None
    except tomllib.TOMLDecodeError as exc:
        raise data_error(path, f"not valid TOML ({exc})") from None
    _check_keys(path, "", doc, MANIFEST_KEYS)
    head = _table(path, "[patient]", doc.get("patient", {}), "key = value")
    _check_keys(path, "[patient] ", head, PATIENT_KEYS)
    beats = head.get("beats", "auto")
    if beats not in BEAT_MODES:
        raise data_error(
            path, f"[patient] beats = {beats!r}: expected one of {', '.join(BEAT_MODES)}"
        )
    fit_beats = head.get("fit_beats", "accepted")
    if fit_beats not in FIT_BEATS:
        raise data_error(path, f"[patient] fit_beats = {fit_beats!r}: expected one of "
                               f"{', '.join(FIT_BEATS)}")  # fmt: skip
    exclude = head.get("exclude", [])
    if not isinstance(exclude, list) or not all(isinstance(k, int) and not isinstance(k, bool)
                                                and k >= 0 for k in exclude):  # fmt: skip
        raise data_error(path, f"[patient] exclude = {exclude!r}: expected a list of beat "
                               "indices (integers >= 0, as a fit reports them)")  # fmt: skip
    switches = {}
    for key, default in (("fit_run_in", False), ("fit_start", True)):
        switches[key] = head.get(key, default)
        if not isinstance(switches[key], bool):
            raise data_error(path, f"[patient] {key} = {switches[key]!r}: expected true or false")
    given = _table(path, "[patient.scalars]", head.get("scalars", {}), "name = value")
    scalars = {n: check_scalar(path, f"[patient.scalars] {n}", n, v, PATIENT_SCALARS)
               for n, v in given.items()}  # fmt: skip
    sigma = _table(path, "[patient.scalar_sigma]", head.get("scalar_sigma", {}), "name = std")
    for n, v in sigma.items():
        where = f"[patient.scalar_sigma] {n}"
        if n not in PATIENT_SCALARS:
            raise data_error(path, f"{where}: unknown scalar{_suggest(n, PATIENT_SCALARS)}; "
                               f"expected one of {', '.join(PATIENT_SCALARS)}")  # fmt: skip
        if not is_number(v) or not math.isfinite(v) or v <= 0:
            raise data_error(path, f"{where} = {v!r}: expected a positive finite std")
    raw = doc.get("source")
    if not raw:
        raise data_error(path, "no [[source]]; expected at least one [[source]] with a file")
    if not isinstance(raw, list) or not all(isinstance(s, dict) for s in raw):
        raise data_error(path, "source must be an array of tables ([[source]] ... [[source]])")
    specs = [_source_spec(path, i, s) for i, s in enumerate(raw, start=1)]
    names = [s["name"] for s in specs]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise data_error(path, f"source {i + 1}: name = {name!r} is also that of source "
                               f"{names.index(name) + 1}; expected distinct names")  # fmt: skip
    reference = head.get("reference")
    if reference is not None and reference not in names:
        raise data_error(path, f"[patient] reference = {reference!r}: not a source name; expected "
                           f"one of {', '.join(map(repr, names))}")  # fmt: skip
    sources = [_load_source(path, spec) for spec in specs]
    _check_one_source_each(path, sources)
    for n in sigma:
        if n not in scalars and not any(n in s.data.scalars for s in sources):
            raise data_error(  # fmt: skip
                path, f"[patient.scalar_sigma] {n}: no such scalar in [patient.scalars] "
                               "or the sources' sidecars")  # fmt: skip
    scalars = {**_sidecar_scalars(path, sources), **scalars}  # the manifest overrides
    sigma = {n: float(v) for n, v in sigma.items()}
    return Patient(path, tuple(sources), scalars, sigma, beats, reference, fit_beats,
                   tuple(exclude), **switches)  # fmt: skip


def _source_spec(path: str, i: int, s: dict) -> dict:
    """The checked keys of [[source]] number `i` that need no data: name, resolved file..."""
    name = s.get("name")
    label = f"source {i}" if not isinstance(name, str) else f"source '{name}'"
    _check_keys(path, f"{label}: ", s, SOURCE_KEYS)
    if "file" not in s:
        raise data_error(path, f"{label}: file is missing; expected file = \"NAME.csv\" or a WFDB "
                           "record \"NAME.hea\"")  # fmt: skip
    file = s["file"]
    if not isinstance(file, str) or not file:
        raise data_error(path, f"{label}: file = {file!r}: expected a path (a string)")
    if name is None:
        name = Path(file[:-4] if file.endswith(".hea") else file).stem
    if not isinstance(name, str) or not name:
        raise data_error(path, f"{label}: name = {name!r}: expected a non-empty string")
    label = f"source '{name}'"
    folder = Path(path).parent
    resolved = os.fspath(folder / file)
    bare_record = not Path(resolved).suffix and Path(resolved + ".hea").is_file()
    if not (Path(resolved).is_file() or bare_record):
        raise data_error(path, f"{label}: file = {file!r}: {resolved} does not exist")
    if not (resolved.endswith(".csv") or _is_record(resolved)):
        raise data_error(path, f"{label}: file = {file!r}: expected a .csv or a WFDB record (.hea)")
    spec = {"name": name, "label": label, "file": resolved, "i": i}
    for key in ("columns", "noise", "weights", "baseline"):
        spec[key] = _table(path, f"{label}: {key}", s.get(key, {}), "name = value")
    for old, new in spec["columns"].items():
        if not isinstance(new, str):
            raise data_error(path, f"{label}: columns entry '{old}' = {new!r}: expected a name")
    for signal, kind in spec["baseline"].items():
        if kind not in BASELINES:
            raise data_error(path, f"{label}: baseline entry '{signal}' = {kind!r}: expected "
                               f"{' or '.join(map(repr, BASELINES))}")  # fmt: skip
    offset = s.get("clock_offset")
    if offset is not None and (not is_number(offset) or not math.isfinite(offset)):
        raise data_error(path, f"{label}: clock_offset = {offset!r}: expected a number of seconds")
    spec["clock_offset"] = None if offset is None else float(offset)
    fit_offset = s.get("fit_offset", True)
    if not isinstance(fit_offset, bool):
        raise data_error(path, f"{label}: fit_offset = {fit_offset!r}: expected true or false")
    spec["fit_offset"] = fit_offset
    beat_signal = s.get("beat_signal")
    if beat_signal is not None and not isinstance(beat_signal, str):
        raise data_error(path, f"{label}: beat_signal = {beat_signal!r}: expected a signal name")
    spec["beat_signal"] = beat_signal
    annotations = s.get("annotations")
    if annotations is not None:
        if not isinstance(annotations, str) or not annotations:
            raise data_error(path, f"{label}: annotations = {annotations!r}: expected a path")
        if not (folder / annotations).is_file():
            raise data_error(path, f"{label}: annotations = {annotations!r}: "
                               f"{folder / annotations} does not exist")  # fmt: skip
        annotations = os.fspath(folder / annotations)
    spec["annotations"] = annotations
    area = s.get("flow_area")
    if (
        area is not None
        and area != "A_mt"
        and (not is_number(area) or not math.isfinite(area) or area <= 0)
    ):
        raise data_error(path, f"{label}: flow_area = {area!r}: expected \"A_mt\" (this source's "
                           "measured area) or an area > 0 [cm^2]")  # fmt: skip
    spec["flow_area"] = area
    return spec


def _load_source(path: str, spec: dict) -> Source:
    """Read the source's file and check the keys that name its signals."""
    label = spec["label"]
    data = _load_data(spec["file"], spec["columns"])
    factors = {n: UNIT_FACTORS[SIGNAL_UNITS[n]][u] for n, u in data.units.items()}
    of = f"a signal of {label} ({os.path.basename(data.path)})"
    noise = {**data.noise, **per_signal(path, f"{label}: noise", "noise", spec["noise"],
                                         data.names, factors, of)}  # fmt: skip
    weights = {**data.weights, **per_signal(path, f"{label}: weights", "weights",
                                             spec["weights"], data.names, factors, of)}  # fmt: skip
    data = replace(data, noise=noise, weights=weights)
    area = spec["flow_area"]
    if area is not None:
        data = _flow_from_velocity(path, label, data, area)
    for signal in spec["baseline"]:
        where = f"{label}: baseline entry '{signal}'"
        if signal not in data.names:
            raise data_error(path, f"{where}: not a signal of the source ({', '.join(data.names)})")
        if SIGNAL_UNITS[signal] not in BASELINE_UNITS:
            raise data_error(path, f"{where}: a baseline is for pressures, volumes, flows and "
                               f"velocities, not a {SIGNAL_UNITS[signal]} signal")  # fmt: skip
    beat_signal = spec["beat_signal"]
    if beat_signal is not None and (
        beat_signal not in data.names or SIGNAL_UNITS[beat_signal] != "mmHg"
    ):
        pressures = [n for n in data.names if SIGNAL_UNITS[n] == "mmHg"]
        raise data_error(  # fmt: skip
            path, f"{label}: beat_signal = {beat_signal!r}: expected a pressure of the "
                           f"source ({', '.join(pressures) or 'it has none'})")  # fmt: skip
    annotations = None
    if spec["annotations"] is not None:
        file = spec["annotations"]
        if file.endswith(".csv"):
            annotations = load_annotations(file)
        else:
            record, _, extension = file.rpartition(".")
            annotations = load_wfdb_annotations(record, extension)
    return Source(spec["name"], data, annotations, spec["clock_offset"], spec["fit_offset"],
                  dict(spec["baseline"]), beat_signal)  # fmt: skip


def _flow_from_velocity(path, label, data: Dataset, area) -> Dataset:
    """`data` with v_mt [cm/s] replaced by Q_mt = v_mt x area [ml/s]: area the source's A_mt
    (linear over its missing samples; NaN outside its samples' span) or a number [cm^2].
    A noise of v_mt becomes v_mt's noise x the median area."""
    where = f"{label}: flow_area = {area!r}"
    if "v_mt" not in data.names:
        raise data_error(path, f"{where}: the source has no v_mt column ({', '.join(data.names)})")
    if "Q_mt" in data.names:
        raise data_error(path, f"{where}: the source has a Q_mt column already")
    t, v = data.t, data.signals["v_mt"]
    if area == "A_mt":
        if "A_mt" not in data.names:
            raise data_error(
                path, f"{where}: the source has no A_mt column ({', '.join(data.names)})"
            )
        a = data.signals["A_mt"]
        ok = np.isfinite(a)
        at = np.interp(t, t[ok], a[ok])
        at[(t < t[ok][0]) | (t > t[ok][-1])] = np.nan
        typical = float(np.median(a[ok]))
    else:
        at, typical = np.full(t.shape, float(area)), float(area)
    q = v * at
    if not np.any(np.isfinite(q)):
        raise data_error(path, f"{where}: no v_mt sample lies within the span of the A_mt samples")
    signals = {("Q_mt" if n == "v_mt" else n): (q if n == "v_mt" else x)
               for n, x in data.signals.items()}  # fmt: skip
    units = {("Q_mt" if n == "v_mt" else n): ("ml/s" if n == "v_mt" else u)
             for n, u in data.units.items()}  # fmt: skip
    noise = {("Q_mt" if n == "v_mt" else n): (s * typical if n == "v_mt" else s)
             for n, s in data.noise.items()}  # fmt: skip
    weights = {("Q_mt" if n == "v_mt" else n): w for n, w in data.weights.items()}
    return replace(data, signals=signals, units=units, noise=noise, weights=weights)


# ---- writing manifests ----

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k) -> str:
    if not isinstance(k, str):
        raise TypeError(f"key {k!r}: expected a string")
    return k if _BARE.match(k) else _string(k)


def _string(s: str) -> str:
    out = []
    for c in s:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 0x20 or ord(c) == 0x7F:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _value(v, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{where} = {v!r}: expected a finite number")
        return repr(v)
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x, f"{where}[{i}]") for i, x in enumerate(v)) + "]"
    if isinstance(v, dict):
        items = ", ".join(f"{_key(k)} = {_value(x, f'{where}.{k}')}" for k, x in v.items())
        return "{ " + items + " }" if items else "{}"
    raise TypeError(f"{where} = {v!r}: expected a string, number, bool, list or table")


def _tables(lines: list, prefix: str, table: dict, inline: bool) -> None:
    """Key = value lines of `table`, then its sub-tables ([prefix.key]) and arrays of tables
    ([[prefix.key]]); with `inline`, sub-tables are written inline."""

    def is_array_of_tables(v):
        return isinstance(v, (list, tuple)) and v and all(isinstance(x, dict) for x in v)

    later = []
    for k, v in table.items():
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        if is_array_of_tables(v):
            later.append((name, v, True))
        elif isinstance(v, dict) and not inline:
            later.append((name, v, False))
        else:
            lines.append(f"{_key(k)} = {_value(v, name)}")
    for name, v, array in later:
        for entry in v if array else [v]:
            lines += ["", f"[[{name}]]" if array else f"[{name}]"]
            _tables(lines, name, entry, inline=array)


def write_manifest(path, doc: dict) -> None:
    """Write the manifest `doc` ({"patient": {...}, "source": [{...}, ...]}) as TOML that
    `load_patient` reads back, atomically (cvsjax.files.atomic_write_text). Tables become
    [tables], lists of tables [[arrays of tables]] (their tables inline); strings, numbers,
    bools and lists of them are values. An unsupported value raises before anything is
    written."""
    path = os.fspath(path)
    try:
        lines: list[str] = []
        _tables(lines, "", doc, inline=False)
        text = "\n".join(lines).lstrip("\n") + "\n"
        if tomllib.loads(text) != _plain(doc):
            raise ValueError("the TOML written would not read back as the document")
    except (TypeError, ValueError) as exc:
        raise data_error(path, f"cannot write the manifest: {exc}") from None
    atomic_write_text(path, text)


def _plain(v):
    """`v` with tuples as lists (what TOML reads back)."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


__all__ = ["Patient", "Source", "load_patient", "patient_from_files", "write_manifest"]
