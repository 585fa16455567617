"""WFDB records (PhysioNet's format: a `.hea` header and its signal files) in, as a Dataset in
model units; WFDB beat annotations in, as `cvsjax.io.beats.Annotations`.

Needs the optional `wfdb` package (`pip install -e ".[wfdb]"`). Channels are named by the
record (`LVP`, `ABP`, `II`, ...) and mapped to cvsjax names by `columns` or `WFDB_ALIASES`;
channels that map to nothing are ignored. Every problem raises `cvsjax.io.data.DataError`
naming the record and, where it applies, the channel, the sample and the value.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .beats import Annotations
from .data import (
    ECG,
    SIGNAL_UNITS,
    DataError,
    Dataset,
    accepted_units,
    check_values,
    data_error,
    sidecar_of,
    unit_factor,
)

WFDB_ALIASES = {
    "LVP": "P_lv", "ABP": "P_ao", "ART": "P_ao", "AOP": "P_ao", "PAP": "P_pa", "CVP": "P_vc",
    "PCWP": "P_pu", "PAWP": "P_pu",
    **{lead: ECG for lead in ("ECG", "I", "II", "III", "V", "MLII", "V1", "V2", "V3", "V4",
                              "V5", "V6")},
}  # fmt: skip
"""WFDB channel name -> cvsjax name (`ECG`: the ECG, the first such channel of a record is
kept). A channel named exactly as a cvsjax signal (`P_lv`, `Q_mt`, ...) maps to itself."""

_NO_UNITS = ("", "NU")


def _wfdb(path):
    try:
        import wfdb
    except ImportError:
        msg = 'reading WFDB records needs the wfdb package: pip install -e ".[wfdb]"'
        raise data_error(path, msg) from None
    return wfdb


def _record_name(path) -> str:
    """The record path without `.hea`; DataError naming the header if it does not exist."""
    path = os.fspath(path)
    record = path[: -len(".hea")] if path.endswith(".hea") else path
    header = record + ".hea"
    if not Path(header).is_file():
        raise data_error(header, "WFDB header does not exist" if not Path(header).exists()
                     else "WFDB header is not a file")  # fmt: skip
    return record


def _target(name: str, columns: dict) -> str | None:
    """The cvsjax name of WFDB channel `name`: `columns`, else WFDB_ALIASES, else itself if a
    cvsjax name, else None (ignored)."""
    if name in columns:
        return columns[name]
    if name in WFDB_ALIASES:
        return WFDB_ALIASES[name]
    return name if name in SIGNAL_UNITS or name == ECG else None


def load_wfdb(path, columns: dict[str, str] | None = None, sidecar=None) -> Dataset:
    """Read the WFDB record at `path` (with or without `.hea`) into a Dataset in model units.

    Physical values (gains and baselines applied), t = arange(n) / fs [s]; WFDB's missing
    samples stay NaN. `columns`: WFDB channel name -> cvsjax name, tried before
    WFDB_ALIASES. Units converted as CSV columns' (`UNIT_FACTORS`). `sidecar`: a JSON as a
    CSV's; by default `RECORD.json` beside the record, if it exists.
    """
    wfdb = _wfdb(path)
    record = _record_name(path)
    columns = dict(columns or {})
    try:
        rec = wfdb.rdrecord(record)
    except Exception as exc:  # noqa: BLE001 - wfdb raises many kinds; all mean unreadable
        raise data_error(
            record, f"not a readable WFDB record ({type(exc).__name__}: {exc})"
        ) from None
    names = list(rec.sig_name or [])
    for key, value in columns.items():
        if key not in names:
            raise data_error(record, f"columns entry {key!r}: no such channel; the record has "
                                 f"{', '.join(names)}")  # fmt: skip
        if value not in SIGNAL_UNITS and value != ECG:
            raise data_error(record, f"columns entry {key!r}: {value!r} is not a signal; expected "
                                 f"one of {', '.join((*SIGNAL_UNITS, ECG))}")  # fmt: skip
    p = rec.p_signal if rec.p_signal is not None else np.zeros((0, len(names)))
    p = np.asarray(p, dtype=np.float64)
    if p.shape[0] == 0:
        raise data_error(record, "record has no samples; expected at least one")
    t = np.arange(p.shape[0], dtype=np.float64) / float(rec.fs)
    channel_of, mapped = {}, []  # the mapping and the units first, then the values
    for j, name in enumerate(names):
        target = _target(name, columns)
        if target is None or (target == ECG and ECG in channel_of):
            continue
        where = f"signal '{name}' (channel {j + 1})"
        if target in channel_of:
            raise data_error(record, f"{where} and signal '{names[channel_of[target]]}' (channel "
                                 f"{channel_of[target] + 1}) both map to '{target}'; give "
                                 "columns= to choose one")  # fmt: skip
        unit = (rec.units[j] or "").strip()
        if unit in _NO_UNITS:
            raise data_error(record, f"{where} has no units; expected one of "
                                 f"{', '.join(accepted_units(target))}")  # fmt: skip
        channel_of[target] = j
        mapped.append((j, name, target, where, unit, unit_factor(record, where, target, unit)))
    signals, units, factors, ecg = {}, {}, {}, None
    for j, name, target, where, unit, factor in mapped:
        x = p[:, j] * factor
        if np.all(np.isnan(x)):
            raise data_error(record, f"{where} has no value (all {len(x)} samples missing); "
                                 "expected at least one number")  # fmt: skip
        if target == ECG:
            ecg = x
            continue

        def at(i, where=where, x=x, factor=factor):
            return f"{where} sample {i} (t = {t[i]:.6g} s)", f"{x[i] / factor:.6g}"

        check_values(record, target, unit, x, at)
        signals[target], units[target], factors[target] = x, unit, factor
    if not signals:
        known = ", ".join(f"{k}->{v}" for k, v in WFDB_ALIASES.items())
        raise data_error(record, f"no channel maps to a cvsjax signal (channels: {', '.join(names)}"
                             f"{'; the ECG alone is not enough' if ecg is not None else ''}); "
                             f"give columns= or name them as WFDB_ALIASES: {known}, or as a "
                             "cvsjax signal")  # fmt: skip
    noise, weights, scalars = sidecar_of(record + ".hea", sidecar, t, signals, factors)
    return Dataset(record, t, signals, units, noise, weights, scalars, ecg)


def load_wfdb_annotations(path, extension: str = "atr") -> Annotations:
    """Beat annotations `RECORD.EXTENSION` of the WFDB record at `path`: times = sample / fs
    [s] (fs of the annotation file, else of the record's header) and their symbols."""
    wfdb = _wfdb(path)
    path = os.fspath(path)
    record = path[: -len(".hea")] if path.endswith(".hea") else path
    file = f"{record}.{extension}"
    if not Path(file).is_file():
        raise data_error(file, "WFDB annotation file does not exist")
    try:
        ann = wfdb.rdann(record, extension)
        fs = ann.fs or wfdb.rdheader(_record_name(record)).fs
    except DataError:
        raise
    except Exception as exc:  # noqa: BLE001 - wfdb raises many kinds; all mean unreadable
        msg = f"not a readable WFDB annotation file ({type(exc).__name__}: {exc})"
        raise data_error(file, msg) from None
    times = np.asarray(ann.sample, dtype=np.float64) / float(fs)
    return Annotations(times, tuple(ann.symbol or ()), file)


__all__ = ["WFDB_ALIASES", "load_wfdb", "load_wfdb_annotations"]
