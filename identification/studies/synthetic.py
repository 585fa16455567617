"""Synthetic patients: model curves with known parameters, sampled like a measurement."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cvsjax.files import atomic_write_text
from cvsjax.io.data import write_csv
from cvsjax.model.equations import SIGNAL_UNITS, signal_names, signals_on_grid
from cvsjax.model.parameters import Parameters, suggest, with_values
from cvsjax.model.smoothing import Smoothing
from cvsjax.solve.chain import beat_params, chain
from cvsjax.solve.integrate import beat
from cvsjax.solve.jitcache import cached_jit
from cvsjax.solve.solver import Solver, resolve
from cvsjax.solve.steady import steady_state

DEFAULT_SIGNALS = ("P_lv", "P_ao", "P_pu", "Q_mt")


SYNTH_TOL = 1e-8
"""Steady-state tolerance of synthetic data (below any fit's noise floor)."""


@cached_jit(name="synth_curves", packages=("identification",))
def _curves(params, smoothing, ts, solver, tol):
    steady = steady_state(params, smoothing=smoothing, solver=solver, tol=tol, max_beats=60)
    tau = jnp.mod(ts, params.period)
    trace = beat(params, steady.y_start, smoothing=smoothing, solver=solver, ts=tau).trace
    return signals_on_grid(params, tau, trace), steady.converged


def synthesize(
    params: Parameters,
    *,
    signals=DEFAULT_SIGNALS,
    noise: float = 0.0,
    rate: float = 500.0,
    beats: int = 1,
    seed: int = 0,
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    tol: float = SYNTH_TOL,
):
    """Steady-state curves of `params` (smooth law) sampled at `rate` [Hz] over `beats`
    beats, with Gaussian noise of std `noise` x (max - min) of each clean signal.
    `solver`: the integrator (default Rodas4 at 1e-6); `tol`: steady-state tolerance.

    **Returns:** `(t, values, noise_std)`: times [s], signal -> values in model units, and
    signal -> the noise std used [model unit].
    """
    valid = signal_names(params)
    for s in signals:
        if s not in valid:
            raise ValueError(f"synth: unknown signal {s!r}{suggest(s, valid)}; the signals of "
                             f"this configuration: {', '.join(valid)}")  # fmt: skip
    if not rate > 0 or beats < 1 or noise < 0:
        raise ValueError(
            f"synth: rate = {rate}, beats = {beats}, noise = {noise}: expected rate > 0, "
            "beats >= 1, noise >= 0"
        )
    smoothing = Smoothing.or_default(smoothing)
    period = float(params.period)
    t = np.arange(int(round(beats * period * rate))) / rate
    curves, ok = _curves(params, smoothing, jnp.asarray(t), resolve(solver, "smooth"), tol)
    if not bool(ok):
        raise RuntimeError("synth: the model did not reach a periodic steady state")
    rng = np.random.default_rng(seed)
    values, std = {}, {}
    for s in signals:
        clean = np.asarray(curves[s])
        std[s] = float(noise * np.ptp(clean))
        values[s] = clean + std[s] * rng.standard_normal(clean.shape)
    return t, values, std


def write_synthetic(path, params: Parameters, *, how: str = "", **kwargs) -> dict:
    """Write `path` (CSV), its sidecar (`.json`: noise std and HR) and `.truth.json` (every
    parameter value, and `how` it was made). Returns the paths written."""
    t, values, std = synthesize(params, **kwargs)
    stem = os.path.splitext(path)[0]
    sidecar = {
        "noise": {s: v for s, v in std.items() if v > 0},
        "scalars": {"HR": float(params.HR)},
    }
    truth = {
        "parameters": params.to_dict(),
        "made_by": how,
        **{k: _plain(v) for k, v in kwargs.items()},
    }
    write_csv(path, t, values)
    atomic_write_text(stem + ".json", json.dumps(sidecar, indent=2) + "\n")
    atomic_write_text(stem + ".truth.json", json.dumps(truth, indent=2) + "\n")
    return {"data": path, "sidecar": stem + ".json", "truth": stem + ".truth.json"}


def _plain(v):
    if isinstance(v, tuple | list):
        return list(v)
    if isinstance(v, Smoothing):
        return {k: float(getattr(v, k)) for k in ("pressure", "flow", "area", "offset", "relax")}
    return v


# --- a measured patient: several devices, clocks, irregular beats, drift ----------------

ECG_LAG = 0.05
"""The R peak of a synthetic ECG lies this long [s] after the model beat's start (tau = 0,
where the driver's activation begins to rise; it peaks 0.27 s later)."""
PREMATURE = 0.65
"""An ectopic beat comes after this fraction of the mean RR interval, and the pause after
it makes the two intervals add up to two mean RRs (a fully compensatory pause)."""


@dataclasses.dataclass(frozen=True)
class SourceSpec:
    """One device of a synthetic recording: `signals` name -> rate [Hz] (the first one's
    rate is the file's; a slower signal fills every k-th row, the others are empty cells);
    "ECG" among them adds an ECG column. Its clock reads true time - `clock_offset` [s]
    (so reference time = its time + clock_offset), and it records the true times
    `window` = (start, end) [s] (None: the whole recording)."""

    name: str
    signals: dict[str, float]
    clock_offset: float = 0.0
    window: tuple[float, float] | None = None
    dropout: float = 0.0
    """Fraction of the fitted signals' samples left empty at random."""
    stated_clock: float | None = None
    """The clock offset the manifest states for a device without an ECG [s] (None: the true
    one): a clock known only roughly, which the fit refines."""


def parse_source(text: str) -> SourceSpec:
    """`NAME:SIG@RATE,SIG[@RATE],...[:clock=OFFSET][:stated=OFFSET][:window=START-END]
    [:dropout=F]`, e.g. `echo:v_mt@150,ECG,A_mt@30:clock=-104.5:window=1.3-11.2` (a signal
    without a rate takes the first one's; `stated`: the clock offset the manifest gives a
    device without an ECG, default the true one)."""
    parts = text.split(":")
    if len(parts) < 2 or not parts[0] or not parts[1]:
        raise ValueError(f"synth: --source {text!r}: expected NAME:SIG@RATE,SIG,...[:clock=S]")
    signals, rate = {}, None
    for item in parts[1].split(","):
        name, _, r = item.partition("@")
        if name != "ECG" and name not in SIGNAL_UNITS:
            raise ValueError(f"synth: --source {text!r}: unknown signal {name!r}"
                             f"{suggest(name, (*SIGNAL_UNITS, 'ECG'))}")  # fmt: skip
        try:
            value = float(r) if r else rate
        except ValueError:
            raise ValueError(f"synth: --source {text!r}: rate {r!r} is not a number") from None
        if value is None or not value > 0:
            raise ValueError(f"synth: --source {text!r}: give the first signal a rate > 0 "
                             "(SIG@RATE)")  # fmt: skip
        rate = rate or value
        signals[name] = value
    options = {}
    for opt in parts[2:]:
        key, _, value = opt.partition("=")
        if key not in ("clock", "stated", "window", "dropout"):
            raise ValueError(f"synth: --source {text!r}: unknown option {key!r}; expected "
                             "clock=, stated=, window= or dropout=")  # fmt: skip
        try:
            if key == "window":
                lo, hi = (float(x) for x in value.split("-", 1) if x)
                options["window"] = (lo, hi)
            else:
                names = {"clock": "clock_offset", "stated": "stated_clock"}
                options[names.get(key, key)] = float(value)
        except ValueError:
            raise ValueError(f"synth: --source {text!r}: {key}={value!r} is not a number"
                             + (" pair START-END" if key == "window" else ""))  # fmt: skip
    return SourceSpec(parts[0], signals, **options)


def beat_times(duration: float, heart_rate: float, variability: float, ectopic, rng,
               lead: float = 1.5) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Model beat starts [s] covering [-lead, duration + lead] and which are premature
    (bool): RR intervals of mean 60 / heart_rate with relative std `variability`; a
    premature beat at each index of `ectopic` (counted from the first beat at t >= 0)."""
    mean = 60.0 / heart_rate
    n = int(math.ceil((duration + 2 * lead) / mean)) + 4
    rr = mean * (1.0 + variability * rng.standard_normal(n))
    first = int(math.ceil(lead / mean))  # beats before t = 0
    onsets = -first * mean + np.concatenate([[0.0], np.cumsum(rr)])
    first = int(np.searchsorted(onsets, 0.0))
    premature = np.zeros(onsets.size, bool)
    for k in ectopic or ():
        j = first + int(k)
        if not 1 <= j < n - 1:
            raise ValueError(f"synth: ectopic beat {k} is outside the recording")
        rr[j - 1] = PREMATURE * mean
        rr[j] = (2.0 - PREMATURE) * mean
        premature[j] = True
    onsets = onsets[0] + np.concatenate([[0.0], np.cumsum(rr)])
    keep = onsets <= duration + lead
    return onsets[keep], premature[keep]


def synthetic_ecg(t: np.ndarray, r_times: np.ndarray, ectopic: np.ndarray, rng,
                  noise: float = 0.02) -> np.ndarray:  # fmt: skip
    """An ECG [mV] at times `t` [s] with R peaks at `r_times`: Gaussian P, Q, R, S, T waves
    (an ectopic beat: a wide QRS with no P wave and an inverted T), baseline wander and
    white noise of std `noise` [mV]."""
    x = 0.1 * np.sin(2 * np.pi * 0.23 * t) + noise * rng.standard_normal(t.shape)
    normal = ((-0.16, 0.12, 0.025), (-0.03, -0.12, 0.01), (0.0, 1.2, 0.012),
              (0.03, -0.25, 0.01), (0.26, 0.3, 0.045))  # fmt: skip
    wide = ((0.0, 1.5, 0.035), (0.08, -0.4, 0.03), (0.3, -0.35, 0.06))
    for r, bad in zip(r_times, ectopic):
        for dt, amp, width in wide if bad else normal:
            x += amp * np.exp(-0.5 * ((t - r - dt) / width) ** 2)
    return x


@cached_jit(name="synth_beats_curves", packages=("identification",))
def _beats_curves(params, hrs, taus, smoothing, solver, tol):
    """Per heart rate: the steady-state beat's signals at model times `taus` (beats, n)."""

    def one(hr, tau):
        p = with_values(params, HR=hr)
        steady = steady_state(p, smoothing=smoothing, solver=solver, tol=tol, max_beats=80)
        trace = beat(p, steady.y_start, smoothing=smoothing, solver=solver, ts=tau).trace
        return signals_on_grid(p, tau, trace), steady.converged

    return jax.vmap(one)(hrs, taus)


CHAIN_LEAD = 10.0
"""A chained synthetic record's beats start this long [s] before the recording, from the
periodic steady state at the first RR interval: the recording begins in the middle of a
rhythm, as a heart's does."""


@cached_jit(name="synth_chained_curves", packages=("identification",))
def _chained_curves(params, rr, taus, smoothing, solver, tol, valve_law):
    """The beats of RR intervals `rr` chained (`cvsjax.solve.chain`) from the periodic steady state
    at rr[0]: each beat's signals at times `taus` (beats, n) from its onset."""
    first = beat_params(params, rr[0])
    steady = steady_state(first, valve_law=valve_law, smoothing=smoothing, solver=solver,
                          tol=tol, max_beats=80)  # fmt: skip
    beats = chain(params, steady.y_start, rr, taus, valve_law=valve_law, smoothing=smoothing,
                  solver=solver)  # fmt: skip
    return beats.signals(params), steady.converged & jnp.all(beats.ok)


def write_synthetic_patient(
    out_dir,
    params: Parameters,
    sources: Sequence[SourceSpec],
    *,
    duration: float = 12.0,
    variability: float = 0.04,
    ectopic: Sequence[int] = (),
    noise: float = 0.02,
    drift: dict | None = None,
    offset: dict | None = None,
    beats: str = "auto",
    seed: int = 0,
    how: str = "",
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    tol: float = SYNTH_TOL,
    chained: bool = True,
    valve_law: str = "smooth",
) -> dict:
    """Write a synthetic measured patient to `out_dir`: one CSV per device of `sources`,
    a manifest `patient.toml` and `truth.json`.

    Each beat k starts (tau = 0) at a model beat time (`beat_times`: HR `params.HR` with
    relative RR std `variability`, premature beats at `ectopic`). With `chained` (default)
    the beats are integrated one after another as a heart beats them (`cvsjax.solve.chain`),
    from the periodic steady state at the first RR interval `CHAIN_LEAD` before the
    recording; else each beat is the periodic steady state of its own RR interval (what
    beats = "each" fits). `valve_law` "smooth" (default) or "exact", by `solver` (default
    the law's) at steady-state tolerance `tol`. Each device samples it on its own clock
    (`SourceSpec`), with Gaussian noise of std `noise` x each signal's range (stated in
    the manifest), an ECG (`synthetic_ecg`, R peaks `ECG_LAG` after each beat's start),
    and for the pressures of `drift` / `offset` (signal -> [unit/s] / [unit]) a transducer
    baseline offset + drift x t (t on the device's clock; fitted as "drift" or "offset" in
    the manifest). `truth.json` holds the parameters, beat starts, RR intervals, ectopic
    beats, each device's clock offset and baselines, and the shifts a fit should find.
    """
    from cvsjax.io.patient import write_manifest

    if not sources:
        raise ValueError("synth: a patient needs at least one source")
    drift, offset = dict(drift or {}), dict(offset or {})
    smoothing = Smoothing.or_default(smoothing)
    rng = np.random.default_rng(seed)
    lead = CHAIN_LEAD if chained else 1.5
    onsets, is_ectopic = beat_times(duration, float(params.HR), variability, ectopic, rng, lead)
    rr = np.diff(onsets)
    # every sample of every device, on the true time axis
    times = {}
    for spec in sources:
        lo, hi = spec.window or (0.0, duration)
        rate = next(iter(spec.signals.values()))
        times[spec.name] = lo + np.arange(int(round((hi - lo) * rate))) / rate
    every = np.concatenate(list(times.values()))
    k_of = np.searchsorted(onsets, every, side="right") - 1
    if k_of.min() < 0 or k_of.max() >= rr.size:
        raise ValueError("synth: a sample lies outside the simulated beats")
    n_max = int(np.bincount(k_of).max())
    taus = np.zeros((rr.size, n_max))
    slot = np.zeros(every.size, int)
    for k in np.unique(k_of):
        idx = np.flatnonzero(k_of == k)
        taus[k, : idx.size] = every[idx] - onsets[k]
        slot[idx] = np.arange(idx.size)
    solver = resolve(solver, valve_law)
    if chained:
        curves, ok = _chained_curves(params, jnp.asarray(rr), jnp.asarray(taus), smoothing,
                                     solver, tol, valve_law)  # fmt: skip
    elif valve_law == "smooth":
        curves, ok = _beats_curves(params, jnp.asarray(60.0 / rr), jnp.asarray(taus),
                                   smoothing, solver, tol)  # fmt: skip
    else:
        raise ValueError("synth: steady-state-per-RR records (chained=False) use the smooth "
                         "law; the exact law makes chained records")  # fmt: skip
    if not bool(np.all(ok)):
        raise RuntimeError("synth: the model did not reach its periodic steady state (run-in "
                           "or every RR) or a beat failed")  # fmt: skip
    start = 0
    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    manifest = {"patient": {"beats": beats, "reference": sources[0].name}, "source": []}
    truth_sources = {}
    for spec in sources:
        t_true = times[spec.name]
        take = slice(start, start + t_true.size)
        start += t_true.size
        rate = next(iter(spec.signals.values()))
        values, std = {}, {}
        for s, r in spec.signals.items():
            if s == "ECG":
                continue
            clean = np.asarray(curves[s])[k_of[take], slot[take]]
            std[s] = float(noise * np.ptp(clean))
            x = clean + std[s] * rng.standard_normal(clean.shape)
            t_dev = t_true - spec.clock_offset
            x = x + offset.get(s, 0.0) + drift.get(s, 0.0) * t_dev
            step = max(1, int(round(rate / r)))
            keep = (np.arange(x.size) % step == 0) & (rng.uniform(size=x.size) >= spec.dropout)
            values[s] = np.where(keep, x, np.nan)
        ecg = None
        if "ECG" in spec.signals:
            r_true = onsets + ECG_LAG
            ecg = synthetic_ecg(t_true, r_true, is_ectopic, rng)
        file = f"{spec.name}.csv"
        write_csv(os.path.join(out_dir, file), t_true - spec.clock_offset, values, ecg=ecg)
        entry = {"name": spec.name, "file": file,
                 "noise": {s: v for s, v in std.items() if v > 0}}  # fmt: skip
        if (spec.clock_offset or spec.stated_clock is not None) and "ECG" not in spec.signals:
            entry["clock_offset"] = (spec.clock_offset if spec.stated_clock is None
                                     else spec.stated_clock)  # fmt: skip
        base = {s: "drift" if s in drift else "offset" for s in values if s in drift or s in offset}
        if base:
            entry["baseline"] = base
        manifest["source"].append(entry)
        truth_sources[spec.name] = {
            "clock_offset": spec.clock_offset, "window": list(spec.window or (0.0, duration)),
            "signals": spec.signals, "noise": std,
            "baselines": {s: {"offset_at_t0": offset.get(s, 0.0), "slope": drift.get(s, 0.0)}
                          for s in base},
        }  # fmt: skip
    r_peaks = onsets + ECG_LAG
    inside = (r_peaks >= 0) & (r_peaks <= duration)
    truth = {
        "parameters": params.to_dict(), "made_by": how, "seed": seed,
        "beat_starts": onsets.tolist(), "rr": rr.tolist(),
        "ectopic_beat_starts": onsets[is_ectopic].tolist(),
        "r_peaks": r_peaks[inside].tolist(), "ecg_lag": ECG_LAG,
        "shift": 0.0, "sources": truth_sources,
        "note": "beat k starts (tau = 0) at beat_starts[k] on the true (reference) clock; a "
                "device's clock reads true time - clock_offset; a beat timed by its R peak "
                "starts ecg_lag before it, as identification.fitting.recording.LEADS assumes, so a "
                "fit's shift is 0; baselines add offset_at_t0 + slope x t (t on the device's "
                "clock) to the signal; " + (
                    "the beats are chained, each from the state the previous one ended in "
                    f"(the first from the steady state at rr[0], {CHAIN_LEAD:g} s before the "
                    f"recording), {valve_law} valve law" if chained else
                    "every beat is the steady-state beat at its own RR interval (what beats "
                    "= 'each' fits)"),
        "chained": chained, "valve_law": valve_law,
    }  # fmt: skip
    write_manifest(os.path.join(out_dir, "patient.toml"), manifest)
    atomic_write_text(os.path.join(out_dir, "truth.json"), json.dumps(truth, indent=2) + "\n")
    return {"manifest": os.path.join(out_dir, "patient.toml"),
            "truth": os.path.join(out_dir, "truth.json"),
            "data": [os.path.join(out_dir, f"{s.name}.csv") for s in sources]}  # fmt: skip


__all__ = [
    "DEFAULT_SIGNALS", "SYNTH_TOL", "synthesize", "write_synthetic", "ECG_LAG", "PREMATURE",
    "SourceSpec", "parse_source", "beat_times", "synthetic_ecg", "CHAIN_LEAD",
    "write_synthetic_patient",
]  # fmt: skip
