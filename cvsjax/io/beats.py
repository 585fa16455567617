"""Beats of measured recordings: onsets from an ECG, an annotation file or a pressure upstroke;
the documented rule that accepts or rejects each beat; clock alignment of two devices.

Pure numpy/scipy (no JAX). Times are seconds on the clock of the source they came from.

Onsets: `r_peaks` (R peaks of an ECG, Pan-Tompkins style), `load_annotations` (a CSV of
beat times and WFDB symbols) or `upstrokes` (maximum dP/dt of a pressure curve when there is
no ECG). Beat k spans [onsets[k], onsets[k+1]); its RR interval is RR_k = onsets[k+1] -
onsets[k].

The documented rule (`select_beats`, tolerance `RR_TOLERANCE` = 0.2 unless given): with M the
median of all RR intervals of the record, beat k is rejected when

1. |RR_k - M| > tolerance * M (its own interval is premature or a pause), or
2. k > 0 and |RR_{k-1} - M| > tolerance * M (it follows a premature beat or a pause:
   post-extrasystolic potentiation changes its filling and contraction), or
3. symbols are given and its symbol (the annotation at onsets[k]) is not one of
   `NORMAL_SYMBOLS` (WFDB N, L, R, e, j).

Every other beat is accepted. The first beat has no interval before it and is judged by 1
and 3 only. A premature (ectopic) beat at onset k thus rejects beat k-1 (cut short), beat k
(the compensatory pause) and beat k+1 (after the pause). A rejected beat's reason lists
each rule it breaks, joined by "; ", e.g. "RR 0.5 s is 40 % below the median 0.83 s",
"follows an RR interval outside +-20 % of the median", "annotated ectopic ('V')".

`r_peaks` finds the beats wfdb's XQRS finds, within 3.5 ms of each other and of the truth on
synthetic ECGs (tests/test_against_xqrs.py). It is kept because the core does not depend on
wfdb (an optional extra), its times are refined between samples (XQRS returns sample indices),
and a record without a QRS raises BeatError saying why (XQRS returns no beats for a flat
record and dozens for white noise).

`match_clocks` aligns two devices (catheter and Doppler) through their RR sequences.
Every problem raises `BeatError` naming the source (label or file) and what was expected.
"""

from __future__ import annotations

import csv
import difflib
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import signal as _signal
from scipy import stats as _stats

__all__ = [
    "NORMAL_SYMBOLS",
    "RR_TOLERANCE",
    "Annotations",
    "BeatError",
    "Beats",
    "load_annotations",
    "match_clocks",
    "r_peaks",
    "select_beats",
    "upstrokes",
]

RR_TOLERANCE = 0.2
"""Largest accepted relative difference of an RR interval from the median RR [-]."""
NORMAL_SYMBOLS = ("N", "L", "R", "e", "j")
"""WFDB annotation codes of normal beats (normal, bundle branch blocks, escapes)."""
ECTOPIC_SYMBOLS = ("A", "a", "J", "S", "V", "E", "F", "r")
"""WFDB codes of premature / ectopic beats (named "ectopic" in a rejection reason)."""

REFRACTORY = 0.25
"""Shortest interval between two detected beats [s] (180 beats/min is 0.33 s)."""
MAX_GAP = 0.05
"""Longest run of missing samples (NaN) that is interpolated [s]: the time between the
valid samples either side. A longer gap raises BeatError (split the recording there);
NaN at the start or the end is trimmed."""
REFINE_WINDOW = 0.05
"""Half width of the window in which a detection is refined to the signal's extremum [s]."""
MWI_WINDOW = 0.15
"""Moving-window integration length of the R-peak detector [s]."""
MIN_SNR = 10.0
"""Least ratio of the QRS energy (integrated signal at the R peaks) to its level halfway
between beats; pure noise gives about 2 to 4, an ECG with a visible QRS tens to thousands."""
MIN_UPSTROKE_SNR = 5.0
"""Least ratio of the peak dP/dt of the upstrokes to the robust spread of dP/dt."""
MIN_MATCHED = 4
"""Fewest matched RR intervals for `match_clocks`."""
MATCH_ALPHA = 1e-3
"""Largest chance (over all shifts) that unrelated RR sequences match as well as the accepted
shift does; a second shift this good makes the match ambiguous."""


class BeatError(ValueError):
    """Beats could not be found or selected; the message names the source/file and what was
    expected."""


@dataclass(frozen=True, eq=False)
class Annotations:
    """Beat annotations of one source: `times` [s] on its clock (increasing) and one WFDB
    symbol per time ("N" when the file has none)."""

    times: np.ndarray
    symbols: tuple[str, ...]
    path: str = ""


@dataclass(frozen=True, eq=False)
class Beats:
    """Beat onsets [s] (n), and for each of the n-1 beats [onsets[k], onsets[k+1]) whether it
    is accepted and, if not, why ("" when accepted); `method` says how onsets were found."""

    onsets: np.ndarray
    accepted: np.ndarray
    reasons: tuple[str, ...]
    method: str

    def __post_init__(self):
        onsets = np.asarray(self.onsets, dtype=np.float64)
        accepted = np.asarray(self.accepted, dtype=bool)
        if onsets.ndim != 1 or onsets.size < 2:
            raise BeatError(f"Beats: expected at least 2 onsets, got shape {onsets.shape}")
        if accepted.shape != (onsets.size - 1,) or len(self.reasons) != onsets.size - 1:
            raise BeatError(
                f"Beats: {onsets.size} onsets need {onsets.size - 1} accepted flags and "
                f"reasons, got {accepted.shape} and {len(self.reasons)}"
            )
        object.__setattr__(self, "onsets", onsets)
        object.__setattr__(self, "accepted", accepted)
        object.__setattr__(self, "reasons", tuple(str(r) for r in self.reasons))

    @property
    def rr(self) -> np.ndarray:
        """RR interval of each beat [s], (n-1,)."""
        return np.diff(self.onsets)

    @property
    def heart_rate(self) -> float:
        """60 / mean RR of the accepted beats [beats/min] (NaN when none is accepted)."""
        if not self.accepted.any():
            return math.nan
        return float(60.0 / np.mean(self.rr[self.accepted]))

    @property
    def n_accepted(self) -> int:
        """Number of accepted beats."""
        return int(np.count_nonzero(self.accepted))

    def to_dict(self) -> dict:
        """JSON-able: method, onsets [s], rr [s], accepted, reasons, heart_rate [beats/min]."""
        return {
            "method": self.method,
            "onsets": [float(x) for x in self.onsets],
            "rr": [float(x) for x in self.rr],
            "accepted": [bool(a) for a in self.accepted],
            "reasons": list(self.reasons),
            "heart_rate": self.heart_rate,
        }

    def summary(self) -> str:
        """A few lines for a terminal: counts, heart rate, each rejected beat with its time and
        reason."""
        rr = self.rr
        n = rr.size
        head = f"{self.n_accepted} of {n} beats accepted"
        if self.method:
            head += f" ({self.method})"
        lines = [
            f"{head}: heart rate {self.heart_rate:.1f} beats/min, median RR "
            f"{np.median(rr):.3f} s, {self.onsets[0]:.3f} to {self.onsets[-1]:.3f} s"
        ]
        for k in np.flatnonzero(~self.accepted):
            lines.append(
                f"  beat {k} at t = {self.onsets[k]:.3f} s (RR {rr[k]:.3f} s) rejected: "
                f"{self.reasons[k]}"
            )
        return "\n".join(lines)


# --- signals ------------------------------------------------------------------------------


def _prepare(t, x, label: str, what: str) -> tuple[np.ndarray, np.ndarray, float]:
    """Checked float64 samples on a uniform grid: (grid [s], values, fs [Hz]). Short NaN
    gaps are interpolated (MAX_GAP), NaN at either end trimmed; irregular sampling (a step
    more than 1 % off the median step) is linearly resampled at the median step."""
    t = np.asarray(t, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    if t.ndim != 1 or x.ndim != 1 or t.shape != x.shape:
        raise BeatError(
            f"{label}: expected 1-D times and {what} of the same length, got shapes "
            f"{t.shape} and {x.shape}"
        )
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise BeatError(f"{label}: time {i} is {t[i]}; expected finite times [s]")
    valid = np.isfinite(x)
    if np.any(np.isinf(x)):
        i = int(np.flatnonzero(np.isinf(x))[0])
        raise BeatError(f"{label}: sample {i} (t = {t[i]:.6g} s) is infinite")
    if not valid.any():
        raise BeatError(f"{label}: every sample is missing (NaN); expected {what}")
    first, last = np.flatnonzero(valid)[[0, -1]]
    t, x, valid = t[first : last + 1], x[first : last + 1], valid[first : last + 1]
    if t.size < 16:
        raise BeatError(f"{label}: only {t.size} samples; expected a recording of beats")
    steps = np.diff(t)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise BeatError(
            f"{label}: time {i} (t = {t[i]:.6g} s) is not after t = {t[i - 1]:.6g} s; "
            "expected strictly increasing times [s]"
        )
    if not valid.all():
        edges = np.flatnonzero(np.diff(valid.astype(np.int8)))
        starts, ends = edges[::2] + 1, edges[1::2] + 1  # NaN runs [start, end)
        gaps = t[ends] - t[starts - 1]
        if np.any(gaps > MAX_GAP):
            j = int(np.argmax(gaps > MAX_GAP))
            raise BeatError(
                f"{label}: {ends[j] - starts[j]} missing samples (NaN) from t = "
                f"{t[starts[j]]:.6g} s to {t[ends[j] - 1]:.6g} s, a gap of "
                f"{gaps[j] * 1e3:.0f} ms; gaps up to {MAX_GAP * 1e3:.0f} ms are interpolated, "
                "split the recording at longer ones"
            )
        x = x.copy()
        x[~valid] = np.interp(t[~valid], t[valid], x[valid])
    step = float(np.median(steps))
    if np.max(np.abs(steps - step)) > 0.01 * step:
        grid = t[0] + step * np.arange(int(math.floor((t[-1] - t[0]) / step + 1e-9)) + 1)
        x, t = np.interp(grid, t, x), grid
    return t, x, 1.0 / step


def _refine(y: np.ndarray, i: int) -> float:
    """Sub-sample position of the maximum of `y` at index i (a parabola through 3 samples)."""
    if i <= 0 or i >= y.size - 1:
        return float(i)
    a, b, c = y[i - 1], y[i], y[i + 1]
    curvature = a - 2.0 * b + c
    if curvature >= 0:
        return float(i)
    return i + float(np.clip(0.5 * (a - c) / curvature, -0.5, 0.5))


def _filter(x: np.ndarray, fs: float, low: float | None, high: float | None, order=2):
    """Zero-phase Butterworth band-, low- or high-pass (cut-offs [Hz], None: open)."""
    nyq = 0.5 * fs
    if high is not None and high >= 0.9 * nyq:
        high = None
    if low is None and high is None:
        return x
    if low is None:
        sos = _signal.butter(order, high / nyq, "lowpass", output="sos")
    elif high is None:
        sos = _signal.butter(order, low / nyq, "highpass", output="sos")
    else:
        sos = _signal.butter(order, [low / nyq, high / nyq], "bandpass", output="sos")
    return _signal.sosfiltfilt(sos, x, padlen=min(x.size - 1, 3 * int(fs)))


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over n samples (n odd)."""
    return np.convolve(x, np.ones(n) / n, mode="same")


def _no_peaks(label: str, why: str) -> BeatError:
    return BeatError(f"{label}: no R peaks found ({why}); expected an ECG in mV with a visible QRS")


def r_peaks(t, ecg, *, label: str = "ECG") -> np.ndarray:
    """Times [s] of the R peaks of an ECG [mV] sampled at times t [s] (at least 50 Hz).

    Pan-Tompkins style: band-pass 5-15 Hz, derivative, squaring, 150 ms moving-window
    integration, adaptive signal/noise thresholds with search-back and a T-wave check,
    refractory `REFRACTORY`; each detection is then refined to the extremum of the
    baseline-free ECG (0.5-40 Hz) within +-`REFINE_WINDOW` of the QRS, with a parabolic
    sub-sample refinement. The polarity (R up or inverted) is that of the larger QRS deflection
    over the record. Irregular sampling is resampled; NaN gaps up to `MAX_GAP` are
    interpolated, longer ones raise BeatError. A flat or noise-only ECG, or fewer than 2
    peaks, raises BeatError naming `label`.
    """
    t, x, fs = _prepare(t, ecg, label, "an ECG [mV]")
    if fs < 50.0:
        raise BeatError(f"{label}: sampled at {fs:.3g} Hz; expected an ECG sampled at >= 50 Hz")
    if np.ptp(x) <= 1e-12 * max(1.0, float(np.max(np.abs(x)))):
        raise _no_peaks(label, "the signal is flat")
    band = _filter(x, fs, 5.0, 15.0)
    energy = (np.gradient(band) * fs) ** 2
    half = int(round(0.5 * MWI_WINDOW * fs))
    mwi = _moving_average(energy, 2 * half + 1)
    slope = np.abs(np.gradient(band))
    refractory = int(round(REFRACTORY * fs))
    cand, _ = _signal.find_peaks(mwi, distance=refractory)
    if cand.size < 2:
        raise _no_peaks(label, f"{cand.size} candidate peak(s)")
    heights = mwi[cand]
    duration = t[-1] - t[0]
    k = max(2, int(duration / 1.5))  # beats there are at least, at 40 beats/min
    spki = float(np.median(np.sort(heights)[-k:]))
    npki = float(np.median(mwi))

    def qrs_slope(i):
        return float(np.max(slope[max(0, i - half) : i + half + 1]))

    beats: list[int] = []
    noise: list[int] = []
    for c, h in zip(cand, heights):
        thr = npki + 0.25 * (spki - npki)
        if len(beats) >= 2:  # search back over a missed beat
            rr_avg = float(np.mean(np.diff(beats[-9:])))
            if c - beats[-1] > 1.66 * rr_avg:
                back = [n for n in noise if n > beats[-1] + refractory and mwi[n] > 0.5 * thr]
                if back:
                    b = max(back, key=lambda n: mwi[n])
                    if c - b >= refractory:
                        beats.append(b)
                        spki = 0.25 * mwi[b] + 0.75 * spki
        if h > thr:
            if beats and c - beats[-1] < 0.36 * fs and qrs_slope(c) < 0.5 * qrs_slope(beats[-1]):
                noise.append(c)  # a T wave
                npki = 0.125 * h + 0.875 * npki
                continue
            beats.append(c)
            spki = 0.125 * h + 0.875 * spki
        else:
            noise.append(c)
            npki = 0.125 * h + 0.875 * npki
    if len(beats) < 2:
        raise _no_peaks(label, f"{len(beats)} peak(s) above the adaptive threshold")
    beats_a = np.asarray(beats)
    between = mwi[(beats_a[:-1] + beats_a[1:]) // 2]
    level = float(np.median(between))
    snr = float(np.median(mwi[beats_a])) / level if level > 0 else math.inf
    if not snr >= MIN_SNR:
        raise _no_peaks(
            label,
            f"the {beats_a.size} candidate QRS have {snr:.3g} times the energy halfway between "
            f"them, noise-like; expected at least {MIN_SNR:g}",
        )
    ecg_f = _filter(x, fs, 0.5, 40.0)
    w = int(round(REFINE_WINDOW * fs))
    centres = []
    for b in beats_a:
        lo, hi = max(0, b - half), min(x.size, b + half + 1)
        centres.append(lo + int(np.argmax(np.abs(band[lo:hi]))))
    windows = [(max(0, c - w), min(x.size, c + w + 1)) for c in centres]
    deflection = [ecg_f[lo:hi].max() + ecg_f[lo:hi].min() for lo, hi in windows]
    y = ecg_f if np.median(deflection) >= 0 else -ecg_f
    idx = np.array([lo + int(np.argmax(y[lo:hi])) for lo, hi in windows])
    keep = []  # the refractory period again, after refinement: keep the larger
    for i in idx:
        if keep and i - keep[-1] < refractory:
            if y[i] > y[keep[-1]]:
                keep[-1] = i
            continue
        keep.append(i)
    frac = np.array([_refine(y, int(i)) for i in keep])
    return np.interp(frac, np.arange(t.size), t)


def upstrokes(t, pressure, *, label: str = "P_lv") -> np.ndarray:
    """Times [s] of the maximum dP/dt of each beat of a pressure curve [mmHg] sampled at t [s]:
    the fiducial point of the pressure upstroke when there is no ECG.

    Low-pass 20 Hz (zero phase), derivative, peaks of dP/dt at least `REFRACTORY` apart and
    above half the typical upstroke (the median of the largest peaks, one per 1.5 s), each
    refined by a parabola. NaN and irregular sampling as `r_peaks`. A flat or noise-only
    curve, or fewer than 2 upstrokes, raises BeatError naming `label`.
    """
    t, p, fs = _prepare(t, pressure, label, "a pressure [mmHg]")
    if fs < 20.0:
        raise BeatError(f"{label}: sampled at {fs:.3g} Hz; expected a pressure at >= 20 Hz")

    def none(why):
        return BeatError(
            f"{label}: no upstrokes found ({why}); expected a pressure curve in mmHg with beats"
        )

    if np.ptp(p) <= 1e-12 * max(1.0, float(np.max(np.abs(p)))):
        raise none("the curve is flat")
    dp = np.gradient(_filter(p, fs, None, 20.0)) * fs
    cand, _ = _signal.find_peaks(dp, distance=int(round(REFRACTORY * fs)))
    cand = cand[dp[cand] > 0]
    if cand.size < 2:
        raise none(f"{cand.size} rising peak(s) of dP/dt")
    k = max(2, int((t[-1] - t[0]) / 1.5))
    typical = float(np.median(np.sort(dp[cand])[-k:]))
    peaks = cand[dp[cand] >= 0.5 * typical]
    spread = 1.4826 * float(np.median(np.abs(dp - np.median(dp))))
    snr = float(np.median(dp[peaks])) / spread if spread > 0 else math.inf
    if not snr >= MIN_UPSTROKE_SNR:
        raise none(
            f"peak dP/dt is {snr:.3g} times the spread of dP/dt, noise-like; expected at "
            f"least {MIN_UPSTROKE_SNR:g}"
        )
    if peaks.size < 2:
        raise none(f"{peaks.size} upstroke(s)")
    frac = np.array([_refine(dp, int(i)) for i in peaks])
    return np.interp(frac, np.arange(t.size), t)


# --- annotations --------------------------------------------------------------------------

_TIME_HEADERS = {"t [s]": 1.0, "t [ms]": 1e-3}


def load_annotations(path) -> Annotations:
    """Beat times of a CSV: a header 't [s]' (or 't [ms]') and optionally a 'symbol' column
    (WFDB codes, e.g. N, V); "N" for every beat without one. Times must be finite and strictly
    increasing. Bad content raises BeatError naming the file, line and value."""
    name = str(path)
    p = Path(path)

    def error(msg):
        return BeatError(f"{name}: {msg}")

    if not p.is_file():
        raise error("file does not exist" if not p.exists() else "not a file")
    try:
        text = p.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise error(f"not a CSV: not UTF-8 text (byte {exc.start})") from None
    if "\x00" in text:
        raise error("not a CSV: contains NUL bytes (binary file?)")
    reader = csv.reader(io.StringIO(text, newline=""))
    header, rows = None, []
    try:
        for row in reader:
            if not row or all(not c.strip() for c in row):
                continue
            if header is None:
                header = [" ".join(c.split()) for c in row]
            elif len(row) != len(header):
                raise error(
                    f"line {reader.line_num} has {len(row)} fields, the header has "
                    f"{len(header)}; expected {len(header)} comma-separated values"
                )
            else:
                rows.append((reader.line_num, row))
    except csv.Error as exc:
        raise error(f"not a CSV: line {reader.line_num}: {exc}") from None
    if header is None:
        raise error("file is empty; expected a header 't [s]' (and 'symbol') and beat times")
    norm = [h.replace("[ ", "[").replace(" ]", "]") for h in header]
    for j, h in enumerate(norm):
        if h not in _TIME_HEADERS and h != "symbol":
            close = difflib.get_close_matches(h, [*_TIME_HEADERS, "symbol"], n=1)
            hint = f"did you mean '{close[0]}'?" if close else "expected 't [s]' or 't [ms]'"
            hint += " and optionally 'symbol'" if not close else ""
            raise error(f"unknown column '{header[j]}' (column {j + 1}); {hint}")
    times = [h for h in norm if h in _TIME_HEADERS]
    if not times:
        raise error("missing time column; expected a 't [s]' or 't [ms]' column")
    if len(times) > 1 or norm.count("symbol") > 1:
        raise error(f"duplicated column in the header {', '.join(header)}")
    it, factor = norm.index(times[0]), _TIME_HEADERS[times[0]]
    isym = norm.index("symbol") if "symbol" in norm else None
    if not rows:
        raise error("no beat times below the header")
    out, symbols = np.empty(len(rows)), []
    for i, (line, row) in enumerate(rows):
        cell = row[it].strip()
        try:
            v = float(cell)
        except ValueError:
            raise error(f"line {line}: time {cell!r} is not a number") from None
        if not math.isfinite(v):
            raise error(f"line {line}: time {cell!r} is not finite")
        out[i] = v * factor
        if i and out[i] <= out[i - 1]:
            raise error(
                f"line {line}: time {cell} is not after {rows[i - 1][1][it].strip()}; "
                "expected strictly increasing beat times"
            )
        if isym is not None:
            s = row[isym].strip()
            if not s:
                raise error(f"line {line}: empty symbol; expected a WFDB code such as N or V")
            symbols.append(s)
        else:
            symbols.append("N")
    return Annotations(times=out, symbols=tuple(symbols), path=name)


# --- the rule -----------------------------------------------------------------------------


def select_beats(onsets, *, symbols=None, tolerance=RR_TOLERANCE, method: str = "") -> Beats:
    """Accept or reject each beat between consecutive `onsets` [s] by the documented rule (the
    module docstring): its RR off the median by more than `tolerance` (a fraction), the RR
    before it off, or its symbol (one per onset, if given) not in NORMAL_SYMBOLS. Fewer than 2
    onsets or no accepted beat raises BeatError."""
    where = method or "onsets"
    onsets = np.asarray(onsets, dtype=np.float64)
    if onsets.ndim != 1 or onsets.size < 2:
        raise BeatError(f"{where}: {onsets.size} onset(s); expected at least 2 beat onsets [s]")
    if not np.all(np.isfinite(onsets)):
        raise BeatError(f"{where}: onsets must be finite times [s]")
    rr = np.diff(onsets)
    if np.any(rr <= 0):
        k = int(np.flatnonzero(rr <= 0)[0]) + 1
        raise BeatError(
            f"{where}: onset {k} ({onsets[k]:.6g} s) is not after {onsets[k - 1]:.6g} s; "
            "expected increasing onsets"
        )
    if not (0 < tolerance < 1):
        raise BeatError(f"{where}: tolerance {tolerance!r}; expected a fraction in (0, 1)")
    if symbols is not None:
        symbols = tuple(str(s) for s in symbols)
        if len(symbols) != onsets.size:
            raise BeatError(
                f"{where}: {len(symbols)} symbols for {onsets.size} onsets; expected one each"
            )
    median = float(np.median(rr))
    off = np.abs(rr - median) > tolerance * median
    pct = f"+-{tolerance * 100:g} %"
    reasons = []
    for k in range(rr.size):
        why = []
        if off[k]:
            side = "below" if rr[k] < median else "above"
            why.append(
                f"RR {rr[k]:.3g} s is {abs(rr[k] - median) / median * 100:.0f} % {side} the "
                f"median {median:.3g} s"
            )
        if k > 0 and off[k - 1]:
            why.append(f"follows an RR interval outside {pct} of the median")
        if symbols is not None and symbols[k] not in NORMAL_SYMBOLS:
            kind = "ectopic" if symbols[k] in ECTOPIC_SYMBOLS else "not a normal beat"
            why.append(f"annotated {kind} ({symbols[k]!r})")
        reasons.append("; ".join(why))
    accepted = np.array([not r for r in reasons])
    if not accepted.any():
        raise BeatError(
            f"{where}: no beat accepted of {rr.size} (median RR {median:.3g} s, tolerance "
            f"{pct}); expected a recording with regular normal beats"
        )
    return Beats(onsets=onsets, accepted=accepted, reasons=tuple(reasons), method=method)


# --- two clocks ---------------------------------------------------------------------------


def match_clocks(reference, other, *, label: str = "") -> tuple[float, int]:
    """Align the beat onsets [s] of two devices with unsynchronised clocks by their RR
    sequences: (offset [s], shift) with other[i] + offset ~= reference[i + shift] for the
    matched beats, offset the mean difference over them.

    Each shift with m >= `MIN_MATCHED` overlapping RR intervals is scored by the sum of the
    squared differences of those intervals, S (each capped at 9 sigma^2, sigma^2 the robust
    variance of the difference of two unrelated intervals: the median of all of them / 0.455).
    Unrelated sequences give S / sigma^2 ~ chi^2(m); the best shift is the least probable
    under that, and it must be clear: its probability times the number of shifts below
    `MATCH_ALPHA`, and every other shift's not. Else BeatError naming `label` (a regular
    rhythm has no fingerprint; two equally good shifts are no match). Both records must hold
    the same beats (no missed or extra detection inside the overlap) and the clocks must not
    drift apart by more than a few ms over it."""
    where = label or "match_clocks"
    ref = np.asarray(reference, dtype=np.float64)
    oth = np.asarray(other, dtype=np.float64)
    for name, x in (("reference", ref), ("other", oth)):
        if x.ndim != 1 or not np.all(np.isfinite(x)) or np.any(np.diff(x) <= 0):
            raise BeatError(f"{where}: {name} onsets must be finite, increasing times [s]")
        if x.size < MIN_MATCHED + 1:
            raise BeatError(
                f"{where}: {x.size} {name} onsets; expected at least {MIN_MATCHED + 1} "
                f"({MIN_MATCHED} RR intervals) to match"
            )
    rr_r, rr_o = np.diff(ref), np.diff(oth)
    nr, no = rr_r.size, rr_o.size
    shifts = np.arange(-(no - MIN_MATCHED), nr - MIN_MATCHED + 1)
    diffs = []
    for s in shifts:
        i0, i1 = max(0, -s), min(no, nr - s)
        diffs.append((rr_o[i0:i1] - rr_r[i0 + s : i1 + s]) ** 2)
    sigma2 = float(np.median(np.concatenate(diffs))) / 0.455  # median of chi^2(1) = 0.455
    if not sigma2 > 0:
        raise BeatError(
            f"{where}: no clear match: the RR intervals do not vary (a regular rhythm has no "
            "fingerprint); expected recordings with beat-to-beat variability"
        )
    m = np.array([d.size for d in diffs])
    ss = np.array([np.sum(np.minimum(d, 9.0 * sigma2)) for d in diffs])
    rms = np.sqrt(ss / m)
    # chi^2 matched in mean and variance to neighbouring intervals sharing a jittered onset
    # (correlation -0.5): a conservative 2m/3 degrees of freedom
    log_p = _stats.chi2.logcdf(ss / (1.5 * sigma2), 2.0 * m / 3.0) + math.log(shifts.size)
    order = np.argsort(log_p)
    best, runner = order[0], order[1] if order.size > 1 else None
    shift = int(shifts[best])
    log_alpha = math.log(MATCH_ALPHA)
    if not (log_p[best] < log_alpha and (runner is None or log_p[runner] >= log_alpha)):
        typical = math.sqrt(sigma2)
        if log_p[best] >= log_alpha:
            why = (
                f"the best shift {shift} ({m[best]} intervals) has an RMS RR difference of "
                f"{rms[best] * 1e3:.3g} ms, not clearly below the {typical * 1e3:.3g} ms of "
                "unrelated intervals"
            )
        else:
            why = (
                f"shifts {shift} and {int(shifts[runner])} match equally well (RMS RR "
                f"differences {rms[best] * 1e3:.3g} and {rms[runner] * 1e3:.3g} ms)"
            )
        raise BeatError(
            f"{where}: no clear match of the RR sequences: {why}; expected recordings of the "
            f"same overlapping beats (at least {MIN_MATCHED} intervals in common) with a "
            "variable rhythm"
        )
    i0, i1 = max(0, -shift), min(no, nr - shift)  # matched intervals -> onsets i0..i1
    offset = float(np.mean(ref[i0 + shift : i1 + shift + 1] - oth[i0 : i1 + 1]))
    return offset, shift
