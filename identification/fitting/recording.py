"""A measured patient made ready to fit: its beats found, its devices' clocks aligned, its
samples grouped by beat (`arrange`), and what a fit found in it reported (`report`).

A patient (`cvsjax.io.patient.Patient`) is one or more sources, each a device with its own
clock, rate and signals. Each source's beats come from its annotations, else its ECG (R
peaks), else the upstroke of a pressure (`cvsjax.io.beats`); the beats are selected by the
documented RR rule of `cvsjax.io.beats.select_beats`. One source is the reference (the
manifest's `reference`, else the first with beats of its own, an ECG or annotations first):
the others are aligned to it by matching their RR intervals (`cvsjax.io.beats.match_clocks`),
or by the `clock_offset` the manifest gives. Every sample then has a time from the onset of
its beat on its own clock, and a fit compares it with the model's beat shifted by the
source's fitted time shift (the delay from the beat's fiducial point, R peak or upstroke,
to the model's activation at tau = 0). The modes (`MODES`):

- "record": the samples on their record's own time axis (sources mapped onto the
  reference's clock), the model's beat repeated at one heart rate (the sidecar's HR, else
  the detected beats' mean): what every fit before beat detection did;
- "ensemble": the samples of the accepted beats, each at its time from its beat's onset,
  pooled into one phase-aligned beat at the accepted beats' mean heart rate (a beat longer
  than the mean contributes its first mean period only): one steady state;
- "each": every accepted beat simulated at its own RR interval (one steady state per beat,
  vmapped), the parameters shared;
- "chain": the beats as the heart beat them (`cvsjax.solve.chain`): every beat of the reference,
  accepted or not, integrated one after another, each lasting its own RR interval and
  starting from the state the previous one ended in; the first from the periodic steady
  state of the run-in (the median RR of the first `cvsjax.solve.chain.RUN_IN_BEATS` beats) with
  its volumes moved by fitted departures (`identification.fitting.problem.START`; the manifest's
  `fit_start = false` keeps the run-in's): the rhythm before the record is unknown, and the
  model relaxes over many beats, so it reaches into every beat of a record. The
  samples are on the reference's clock; those of the beats the RR rule rejects (or the
  manifest's `exclude`) are not fitted unless `fit_beats = "all"`, and neither are those
  within `CHAIN_MARGIN` of the record's first and last beat edges;
- "auto": "record" for a single source whose heart rate is stated (a sidecar HR: the
  synthetic patients), else "chain".

"ensemble" and "each" are approximations of "chain": a beat of a variable rhythm is not
the steady state of its own RR interval (the model relaxes by ~0.9 per beat), and an
ensemble pools beats of different lengths into one.

A fitted additive baseline per signal (the manifest's `baseline`: "offset", a constant
transducer zero; "drift", a constant and a slope over the record) is removed by variable
projection: the residuals are projected off the baseline's columns, so that the parameters'
intervals are those with the baseline profiled out, and the baseline's coefficients are
the linear least-squares ones at the estimates.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from cvsjax.io.beats import BeatError, Beats, match_clocks, r_peaks, select_beats, upstrokes
from cvsjax.io.data import DataError
from cvsjax.io.patient import Patient, Source
from cvsjax.model.parameters import Parameters, initial_state, with_values
from cvsjax.solve.chain import run_in_rr
from cvsjax.solve.solver import Solver, resolve

from .problem import (
    SHIFT,
    ChainPlan,
    Observations,
    Problem,
    Setup,
    check_model_signals,
    check_sampling,
    check_start,
    fitted_scalars,
    scalar_observations,
    sigmas_of,
    unknowns_at_start,
)

MODES = ("auto", "chain", "record", "ensemble", "each")
"""How a recording's beats are fitted (module docstring)."""
UPSTROKE_SIGNALS = ("P_lv", "P_ao", "P_rv", "P_pa")
"""Pressures whose upstroke times the beats of a source with no ECG or annotations."""
LEADS = {"ECG R peaks": 0.05, "annotations": 0.05, "upstroke": 0.14}
"""How long [s] before its fiducial point (by how the beats were found) the model's beat
starts (tau = 0, where the driver's activation begins): the R peak (and a beat annotation,
placed on the QRS) ~50 ms, the electromechanical delay before the LV pressure rises (the
driver reaches a tenth of its peak at 0.1 s); the steepest pressure upstroke ~0.14 s (the
presets' max dP_lv/dt, at 60-75 beats/min). A beat's samples run from its fiducial point
less the lead to the next one's: the fitted shift is then only what the lead misses, and
the samples near a beat's edges are compared with that beat's own steady state."""
CHAIN_BUCKETS = {"beats": 8, "slots": 128, "samples": 1024}
"""A chained recording's beats, save slots per beat and samples per source are padded up to
multiples of these, so that records of other lengths and rhythms reuse one compiled fit (a
padded beat lasts `identification.fitting.problem.PAD_RR` and holds no sample; padded samples have
no data)."""
CHAIN_MARGIN = 0.5
"""A chained beat holds the samples within this fraction of the median RR of its edges, so
that a fitted time shift of up to that much moves a sample into its neighbour beat."""
SHORT_RECORD = 2.5
"""A single record shorter than this [s] (two beats at 48 beats/min) in which fewer than
two beats are found is fitted as one periodic beat at the stated or the parameters' HR."""
BASELINES = {"offset": 1, "drift": 2}
"""A fitted baseline's number of columns: a constant, or a constant and a slope."""


@dataclasses.dataclass(frozen=True)
class Timing:
    """How one source's samples are placed in beats: its own `beats` (None: it uses the
    reference's, through `clock_offset`), `clock_offset` [s] (reference time = source time
    + clock_offset, on the beats' fiducial points), `index_shift` (its beat i is the
    reference's beat i + index_shift) and `how` it was found."""

    source: str
    beats: Beats | None
    clock_offset: float
    index_shift: int
    how: str


@dataclasses.dataclass(frozen=True, eq=False)
class Arrangement:
    """A patient's samples made ready to fit, and how they were chosen."""

    mode: str
    reference: str
    timings: tuple[Timing, ...]
    used: tuple[int, ...]
    """Reference beats whose samples are fitted (indices of `timings[reference].beats`); ()
    for a record."""
    heart_rates: np.ndarray
    """(groups,) [beats/min]."""
    signals: tuple[str, ...]
    rows: tuple[int, ...]
    """Per signal: its source's index (its row of times)."""
    sources: tuple[str, ...]
    index: list
    """index[g][row]: the indices of the source's samples in group g."""
    onset: list
    """onset[g][row]: the onset of group g's beat on the source's clock [s] (0 for a record)."""
    basis: np.ndarray
    """(signals, groups, samples, columns) each signal's baseline columns, sigma-weighted
    (not orthonormal); columns of 0 where it has fewer."""
    baselines: dict[str, str]
    """Signal -> "offset" or "drift"."""
    t_mid: dict[str, tuple[float, float]]
    """Signal -> (centre, half span) [s] of its drift column (t - centre) / half span."""
    observations: Observations
    plan: ChainPlan | None = None
    """Mode "chain": how the samples meet the chained beats; None otherwise."""
    rate_from: str = ""
    """Where a record's heart rate came from (`record_rate`), "" if not said."""

    def source_timing(self, name: str) -> Timing:
        return next(t for t in self.timings if t.source == name)


def _own_beats(source: Source) -> Beats | None:
    """A source's beats from its annotations, ECG or a pressure's upstroke (None if none)."""
    data = source.data
    if source.annotations is not None:
        a = source.annotations
        return select_beats(a.times, symbols=a.symbols, method=f"annotations {a.path}".strip())
    if data.ecg is not None:
        return select_beats(r_peaks(data.t, data.ecg, label=f"{data.path}: ECG"),
                            method="ECG R peaks")  # fmt: skip
    name = source.beat_signal or next((s for s in UPSTROKE_SIGNALS if s in data.signals), None)
    if name is None:
        return None
    if name not in data.signals:
        raise DataError(f"{data.path}: beat_signal '{name}' is not a signal of the source "
                        f"({', '.join(data.names)})")  # fmt: skip
    times = upstrokes(data.t, data.signals[name], label=f"{data.path}: {name}")
    return select_beats(times, method=f"upstroke of {name}")


def _timings(patient: Patient) -> tuple[int, tuple[Timing, ...]]:
    """The reference source's index and every source's `Timing`."""
    own = [_own_beats(s) for s in patient.sources]
    names = [s.name for s in patient.sources]
    if patient.reference is not None:
        ref = names.index(patient.reference)
        if own[ref] is None:
            raise DataError(f"{patient.path}: reference source '{patient.reference}' has no "
                            "ECG, annotations or pressure to find its beats")  # fmt: skip
    else:
        timed = [i for i, b in enumerate(own) if b is not None]
        if not timed:
            raise DataError(
                f"{patient.path}: no source has an ECG, beat annotations or a pressure "
                f"({', '.join(UPSTROKE_SIGNALS)}) to find the beats; give the heart rate (HR "
                "in the sidecar's scalars) to fit the record as one periodic beat"
            )
        first_class = [i for i in timed if not own[i].method.startswith("upstroke")]
        ref = (first_class or timed)[0]
    out = []
    for i, (source, beats) in enumerate(zip(patient.sources, own)):
        if i == ref:
            out.append(Timing(source.name, beats, 0.0, 0, "reference"))
        elif source.clock_offset is not None:
            shift = _nearest_shift(own[ref], beats, source.clock_offset)
            out.append(Timing(source.name, beats, float(source.clock_offset), shift,
                              "clock_offset given"))  # fmt: skip
        elif beats is not None:
            offset, shift = match_clocks(own[ref].onsets, beats.onsets,
                                         label=f"{patient.path}: {source.name}")  # fmt: skip
            out.append(Timing(source.name, beats, float(offset), int(shift),
                              "RR intervals matched"))  # fmt: skip
        else:
            raise DataError(
                f"{patient.path}: source '{source.name}' has no ECG, annotations or pressure "
                "to find its beats, and no clock_offset; give clock_offset [s] (reference "
                "time = its time + clock_offset) in the manifest"
            )
    return ref, tuple(out)


def _nearest_shift(ref: Beats, own: Beats | None, offset: float) -> int:
    """The index shift of `own`'s beats to the reference's, given the clock offset."""
    if own is None:
        return 0
    k = np.argmin(np.abs(ref.onsets[:, None] - (own.onsets[None, :] + offset)), axis=0)
    return int(np.median(k - np.arange(own.onsets.size)))


def resolve_mode(patient: Patient, mode: str | None) -> str:
    """`mode` (or the manifest's), "auto" resolved (module docstring; a single source
    without a stated HR in which fewer than two beats are found is a "record" too)."""
    mode = patient.beats if mode in (None, "auto") else mode
    if mode not in MODES:
        raise ValueError(f"fit: beats = {mode!r}: expected one of {', '.join(MODES)}")
    if mode == "auto":
        one = len(patient.sources) == 1
        if one and ("HR" in _observed_scalars(patient) or _too_short(patient.sources[0])):
            return "record"
        return "chain"
    return mode


def _is_short(source: Source) -> bool:
    t = source.data.t
    return t[-1] - t[0] < SHORT_RECORD


def _too_short(source: Source) -> bool:
    """`source` is shorter than `SHORT_RECORD` and fewer than two beats are found in it: it
    can only be fitted as one periodic beat. (A longer record whose beats cannot be found,
    a flat ECG, is an error.)"""
    if source.data.t.size < 2 or not _is_short(source):
        return False
    try:
        return _own_beats(source) is None
    except BeatError:
        return True


def record_rate(patient: Patient, params: Parameters, rate_from: str = "") -> tuple[float, str]:
    """The heart rate [beats/min] of a single record fitted on its own time axis, and where
    it came from: the stated HR (sidecar or manifest), else the mean rate of its beats,
    else, for a record of fewer than two beats, `params.HR` (`rate_from` says how it was
    given: "--set HR", "the preset", ...)."""
    stated = _observed_scalars(patient).get("HR")
    if stated is not None:
        return float(stated), "the stated HR"
    source = patient.sources[0]
    if not _too_short(source):
        beats = _own_beats(source)
        return float(beats.heart_rate), f"the mean rate of its {beats.onsets.size} beats"
    return float(params.HR), (f"{rate_from or 'the parameters'} (fewer than two beats in the "
                              "record)")  # fmt: skip


def _observed_scalars(patient: Patient) -> dict[str, float]:
    out = {}
    for s in patient.sources:
        out.update(s.data.scalars)
    out.update(patient.scalars)
    return out


def lead_of(beats: Beats) -> float:
    """`LEADS` of how `beats` were found [s]."""
    return next(v for k, v in LEADS.items() if beats.method.startswith(k))


def _windows(timing: Timing, ref: Timing, k: int):
    """The [start, end) of reference beat k on a source's clock, each fiducial point less
    its lead (None if the source has not got the beat)."""
    if timing.beats is None:
        lead = lead_of(ref.beats)
        start = ref.beats.onsets[k] - timing.clock_offset - lead
        end = ref.beats.onsets[k + 1] - timing.clock_offset - lead
        return start, end
    i = k - timing.index_shift
    if not 0 <= i < timing.beats.onsets.size - 1 or not timing.beats.accepted[i]:
        return None
    lead = lead_of(timing.beats)
    return timing.beats.onsets[i] - lead, timing.beats.onsets[i + 1] - lead


def arrange(patient: Patient, mode: str | None = None, heart_rate: float | None = None,
            scalar_sigma: dict | None = None, rate_from: str = "") -> Arrangement:  # fmt: skip
    """Find the beats, align the sources and group the samples of `patient` for a fit in
    `mode` (`MODES`; default the manifest's). `heart_rate` [beats/min] of a record
    (default: the stated HR, else the beats' mean), `rate_from` where it came from;
    `scalar_sigma` name -> sigma of scalar observations, over the manifest's."""
    mode = resolve_mode(patient, mode)
    if mode != "record":
        _check_beats(patient, mode)
    sources = patient.sources
    signals = tuple(s for src in sources for s in src.data.names)
    rows = tuple(i for i, src in enumerate(sources) for _ in src.data.names)
    if mode == "record":
        stated = _observed_scalars(patient).get("HR")
        timings = None
        if len(sources) > 1 or (stated is None and heart_rate is None):
            ref_i, timings = _timings(patient)
        else:
            ref_i = 0
        if heart_rate is None:
            heart_rate = stated if stated is not None else timings[ref_i].beats.heart_rate
        offsets = [0.0] * len(sources) if timings is None else [t.clock_offset for t in timings]
        index = [[np.arange(src.data.n) for src in sources]]
        onset = [[-off for off in offsets]]  # time on the reference clock = t + offset
        used, hrs = (), np.array([float(heart_rate)])
        timings = timings or (Timing(sources[0].name, None, 0.0, 0, "single record"),)
    elif mode == "chain":
        ref_i, timings = _timings(patient)
        beats = timings[ref_i].beats
        rr = np.diff(beats.onsets)
        used = _fitted_beats(patient, beats)
        index = [[np.arange(src.data.n) for src in sources]]
        onset = [[-t.clock_offset for t in timings]]  # time on the reference clock
        hrs = np.array([60.0 / run_in_rr(rr)])
        plan, keep = _chain_plan(patient, sources, timings, beats, used)
    else:
        ref_i, timings = _timings(patient)
        ref = timings[ref_i]
        beats = ref.beats
        used = _fitted_beats(patient, beats, every=False)
        mean_rr = float(np.mean(beats.rr[list(used)]))
        groups = [used] if mode == "ensemble" else [(k,) for k in used]
        index, onset = [], []
        for members in groups:
            idx_rows, on_rows = [], []
            for timing, src in zip(timings, sources):
                t = src.data.t
                picked, starts = [], []
                for k in members:
                    w = _windows(timing, ref, k)
                    if w is None:
                        continue
                    end = min(w[1], w[0] + mean_rr) if mode == "ensemble" else w[1]
                    sel = np.flatnonzero((t >= w[0]) & (t < end))
                    picked.append(sel)
                    starts.append(np.full(sel.size, w[0]))
                idx_rows.append(np.concatenate(picked) if picked else np.zeros(0, int))
                on_rows.append(np.concatenate(starts) if starts else np.zeros(0))
            index.append(idx_rows)
            onset.append(on_rows)
        hrs = (np.array([60.0 / mean_rr]) if mode == "ensemble"
               else 60.0 / beats.rr[list(used)])  # fmt: skip
    if mode != "chain":
        plan, keep = None, None
    observations, basis, baselines, t_mid = _observations(patient, signals, rows, index, onset,
                                                          hrs, scalar_sigma, keep)  # fmt: skip
    if mode == "chain":  # padded: one compiled fit for records of other lengths
        n = _bucket(observations.samples, CHAIN_BUCKETS["samples"])
        observations = observations.padded(n)
        basis = np.pad(basis, ((0, 0), (0, 0), (0, n - basis.shape[2]), (0, 0)))
    return Arrangement(
        mode=mode, reference=sources[ref_i].name, timings=timings, used=used, heart_rates=hrs,
        signals=signals, rows=rows, sources=tuple(s.name for s in sources), index=index,
        onset=onset, basis=basis, baselines=baselines, t_mid=t_mid, observations=observations,
        plan=plan, rate_from=rate_from if mode == "record" else "",
    )  # fmt: skip


def _check_beats(patient: Patient, mode: str) -> None:
    """BeatError naming the fix when a single short record has fewer than two beats for
    `mode` (`_too_short`)."""
    source = patient.sources[0]
    if len(patient.sources) == 1 and source.data.t.size > 1 and _is_short(source):
        try:
            _own_beats(source)
        except BeatError as err:
            raise BeatError(
                f"{err}; beats = {mode!r} needs at least two beats: a shorter record is fitted "
                "as one periodic beat with --beats record (or auto), its heart rate from the "
                "sidecar's HR or --set HR=..."
            ) from None


def _fitted_beats(patient: Patient, beats: Beats, every: bool | None = None) -> tuple[int, ...]:
    """The reference beats whose samples are fitted: those the RR rule accepts (all of
    them with `every`, default the manifest's fit_beats = "all"), less `exclude`."""
    n = beats.onsets.size - 1
    for k in patient.exclude:
        if k >= n:
            raise DataError(f"{patient.path}: [patient] exclude = {list(patient.exclude)}: "
                            f"beat {k} does not exist; expected indices 0-{n - 1} of the "
                            f"reference's {n} beats")  # fmt: skip
    every = patient.fit_beats == "all" if every is None else every
    ok = np.ones(n, bool) if every else beats.accepted[:n]
    return tuple(int(k) for k in np.flatnonzero(ok) if k not in patient.exclude)


def _chain_plan(patient: Patient, sources, timings, beats: Beats, used):
    """The `ChainPlan` of a chained recording, and per source which of its samples are
    fitted: those of the `used` beats, `CHAIN_MARGIN` inside the chain's first and last
    edges (so that every fitted sample has a beat after any shift within the margin)."""
    lead = lead_of(beats)
    starts = beats.onsets[:-1] - lead
    rr = np.diff(beats.onsets)
    margin = CHAIN_MARGIN * float(np.median(rr))
    t_ref = [src.data.t + t.clock_offset for src, t in zip(sources, timings)]
    picked = [[np.flatnonzero((tr >= a - margin) & (tr < a + d + margin)) for tr in t_ref]
              for a, d in zip(starts, rr)]  # fmt: skip
    slots = max(ix.size for row in picked for ix in row)
    index = np.zeros((rr.size, len(sources), slots), int)
    valid = np.zeros(index.shape, bool)
    for k, row in enumerate(picked):
        for r, ix in enumerate(row):
            index[k, r, : ix.size] = ix
            valid[k, r, : ix.size] = True
    keep = []
    for tr in t_ref:
        k = np.searchsorted(starts, tr, side="right") - 1
        inside = (tr >= starts[0] + margin) & (tr < starts[-1] + rr[-1] - margin)
        keep.append(inside & np.isin(k, used))
    plan = ChainPlan(starts=jnp.asarray(starts), rr=jnp.asarray(rr), index=jnp.asarray(index),
                     valid=jnp.asarray(valid), margin=margin, fit_run_in=patient.fit_run_in,
                     fit_start=patient.fit_start)  # fmt: skip
    plan = plan.padded(_bucket(rr.size, CHAIN_BUCKETS["beats"]),
                       _bucket(slots, CHAIN_BUCKETS["slots"]))  # fmt: skip
    return plan, [keep]


def _bucket(n: int, step: int) -> int:
    """`n` rounded up to a multiple of `step` (at least `step`)."""
    return max(step, -(-n // step) * step)


def _observations(patient, signals, rows, index, onset, heart_rates, scalar_sigma=None,
                  keep=None):  # fmt: skip
    """Observations of the grouped samples, and the baseline basis (sigma-weighted)."""
    sources = patient.sources
    n_groups, n_rows = len(index), len(sources)
    n = max([1] + [ix.size for g in index for ix in g])
    t = np.zeros((n_groups, n_rows, n))
    values = np.zeros((n_groups, len(signals), n))
    sigmas = np.full((n_groups, len(signals), n), np.inf)
    abs_t = np.zeros((n_groups, n_rows, n))
    for g in range(n_groups):
        for r, src in enumerate(sources):
            ix = index[g][r]
            on = onset[g][r] if np.ndim(onset[g][r]) else np.full(ix.size, onset[g][r])
            t[g, r, : ix.size] = src.data.t[ix] - on
            t[g, r, ix.size :] = t[g, r, ix.size - 1] if ix.size else 0.0
            abs_t[g, r, : ix.size] = src.data.t[ix]
    sig_of = {}
    for src in sources:
        sig_of.update(zip(src.data.names, sigmas_of(src.data)))
    baselines = {}
    for src in sources:
        for s, kind in src.baseline.items():
            baselines[s] = kind
    k = max([0] + [BASELINES[v] for v in baselines.values()])
    basis = np.zeros((len(signals), n_groups, n, k))
    t_mid = {}
    for i, (s, r) in enumerate(zip(signals, rows)):
        src = sources[r]
        x = src.data.signals[s]
        for g in range(n_groups):
            ix = index[g][r]
            v = x[ix]
            ok = np.isfinite(v) & (True if keep is None else keep[g][r][ix])
            values[g, i, : ix.size] = np.where(ok, v, 0.0)
            sigmas[g, i, : ix.size] = np.where(ok, sig_of[s], np.inf)
        if s in baselines:
            finite = np.isfinite(x)
            lo, hi = float(src.data.t[finite].min()), float(src.data.t[finite].max())
            centre, half = 0.5 * (lo + hi), max(0.5 * (hi - lo), 1e-9)
            t_mid[s] = (centre, half)
            w = np.where(np.isfinite(sigmas[:, i]), 1.0 / sigmas[:, i], 0.0)
            basis[i, :, :, 0] = w
            if BASELINES[baselines[s]] == 2:
                basis[i, :, :, 1] = w * (abs_t[:, r] - centre) / half
    scalars = tuple(n for n in _observed_scalars(patient) if n != "HR")  # checked by the caller
    orthonormal = np.zeros_like(basis)
    for i in range(len(signals)):
        cols = int(np.sum(np.any(basis[i] != 0, axis=(0, 1))))
        if cols:
            q, _ = np.linalg.qr(basis[i, :, :, :cols].reshape(-1, cols))
            orthonormal[i, :, :, :cols] = q.reshape(n_groups, n, cols)
    observations = Observations(
        t=jnp.asarray(t), values=jnp.asarray(values), sigmas=jnp.asarray(sigmas),
        heart_rates=jnp.asarray(np.asarray(heart_rates, float)),
        baseline=jnp.asarray(orthonormal),
        **scalar_observations(_observed_scalars(patient), scalars,
                              {**patient.scalar_sigma, **(scalar_sigma or {})}),
    )  # fmt: skip
    return observations, basis, baselines, t_mid


def prepare_recording(
    patient: Patient,
    params: Parameters,
    names: Sequence[str],
    *,
    beats: str | None = None,
    start: Mapping | None = None,
    bounds: dict | None = None,
    fit_shift: bool = True,
    scalar_sigma: dict | None = None,
    tol: float = 1e-6,
    solver: Solver | None = None,
    rate_from: str = "",
) -> Setup:
    """`identification.fitting.problem.prepare` for a `Patient`: the `Setup` of a fit of `names`
    with its beats arranged by `arrange` (mode `beats`). A single record fitted on its own
    time axis takes its heart rate from `record_rate` (`rate_from`: how `params.HR` was
    given, for the report)."""
    names, start, transform = check_start(names, params, start, bounds, "fit")
    stated = _observed_scalars(patient).get("HR")
    for src in patient.sources:  # before the beats: coarse data says so first
        check_model_signals(src.data.path, src.data.names, params)
        for s in src.data.names:
            check_sampling(src.data.path, s, src.data.t, src.data.signals[s], stated)
    mode, heart_rate, how = resolve_mode(patient, beats), None, ""
    if len(patient.sources) == 1 and mode == "record":
        heart_rate, how = record_rate(patient, params, rate_from)
    arrangement = arrange(patient, mode, heart_rate, scalar_sigma, how)
    hrs = arrangement.heart_rates
    if "HR" in names and (hrs.size > 1 or arrangement.plan is not None):
        raise ValueError(f"fit: HR cannot be fitted with beats = '{arrangement.mode}' (each "
                         "beat has its own RR interval); beats = 'ensemble' fits one")  # fmt: skip
    if "HR" not in names:
        params = with_values(params, HR=float(np.mean(hrs)))
    scalars = fitted_scalars(_observed_scalars(patient), patient.path, "fit", params)
    fixed = tuple(i for i, s in enumerate(patient.sources) if not s.fit_offset)
    shift_names = (SHIFT,) if len(patient.sources) == 1 else tuple(
        f"{SHIFT}_{s.name}" for i, s in enumerate(patient.sources) if i not in fixed
    )  # fmt: skip
    if len(patient.sources) == 1 and fixed:
        shift_names = ()
    fit_shift = fit_shift and bool(arrangement.signals) and bool(shift_names)
    problem = Problem(
        params, names, arrangement.signals, transform, fit_shift, scalars, tol,
        solver=resolve(solver, "smooth"),
        rows=arrangement.rows if len(patient.sources) > 1 else (),  # one source: as a Dataset
        shift_names=shift_names if fit_shift else (SHIFT,), fixed_rows=fixed,
        chain=arrangement.plan,
    )  # fmt: skip
    u0 = unknowns_at_start(problem, start)
    y0 = np.tile(np.asarray(initial_state(params)), hrs.size)
    noise = {}
    for src in patient.sources:
        noise.update(src.data.noise)
    return Setup(problem=problem, observations=arrangement.observations, start=start, u0=u0,
                 y0=y0, stated_noise=noise, recording=arrangement)  # fmt: skip


def baseline_estimates(arrangement: Arrangement, model: np.ndarray, s2: float) -> dict:
    """Per signal with a baseline: its least-squares coefficients at the fitted `model`
    (groups, signals, samples): "offset" [unit] (at the centre of its record) and, for a
    drift, "slope" [unit/s], each with its standard error (residual variance `s2`)."""
    from cvsjax.model.equations import SIGNAL_UNITS

    obs = arrangement.observations
    values, sigmas = np.asarray(obs.values), np.asarray(obs.sigmas)
    out = {}
    for i, s in enumerate(arrangement.signals):
        if s not in arrangement.baselines:
            continue
        cols = BASELINES[arrangement.baselines[s]]
        b = arrangement.basis[i, :, :, :cols].reshape(-1, cols)
        w = np.where(np.isfinite(sigmas[:, i]), 1.0 / sigmas[:, i], 0.0).reshape(-1)
        diff = values[:, i].reshape(-1) - model[:, i].reshape(-1)  # data - model
        rw = np.where(w > 0, diff, 0.0) * w  # weighted; 0 where not fitted (NaN: no beat)
        coef, *_ = np.linalg.lstsq(b, rw, rcond=None)
        sd = np.sqrt(np.maximum(np.diag(np.linalg.pinv(b.T @ b)) * s2, 0.0))
        unit = SIGNAL_UNITS[s]
        entry = {"kind": arrangement.baselines[s], "offset": float(coef[0]),
                 "offset_stderr": float(sd[0]), "unit": unit,
                 "centre_s": arrangement.t_mid[s][0]}  # fmt: skip
        if cols == 2:
            half = arrangement.t_mid[s][1]
            entry.update(slope=float(coef[1] / half), slope_stderr=float(sd[1] / half),
                         slope_unit=f"{unit}/s")  # fmt: skip
        out[s] = entry
    return out


def clock_offsets(arrangement: Arrangement, estimates, stderr, correlation) -> dict:
    """Per source (not the reference): the clock offset [s] (reference time = source time +
    offset) at the fitted shifts, offset_beats + shift_reference - shift_source, and its
    standard error from the shifts' covariance."""
    names = {s: (f"{SHIFT}_{s}" if len(arrangement.sources) > 1 else SHIFT)
             for s in arrangement.sources}  # fmt: skip
    ref = names[arrangement.reference]
    out = {}
    for timing in arrangement.timings:
        if timing.source == arrangement.reference:
            continue
        own = names[timing.source]
        a, b = estimates.get(ref, 0.0), estimates.get(own, 0.0)
        sa, sb = stderr.get(ref, 0.0), stderr.get(own, 0.0)
        rho = correlation.get(ref, {}).get(own, 0.0) if ref in estimates and own in estimates \
            else 0.0  # fmt: skip
        var = sa**2 + sb**2 - 2 * rho * sa * sb
        out[timing.source] = {
            "clock_offset": float(timing.clock_offset + a - b),
            "stderr": float(math.sqrt(max(var, 0.0))),
            "from_beats": float(timing.clock_offset), "how": timing.how,
        }  # fmt: skip
    return out


def beats_report(arrangement: Arrangement) -> dict:
    """The beats found per source, which were used and which rejected (JSON-able)."""
    out = {"mode": arrangement.mode, "reference": arrangement.reference,
           "heart_rates": [float(h) for h in arrangement.heart_rates],
           "heart_rate_from": arrangement.rate_from, "used": list(arrangement.used),
           "sources": {}}  # fmt: skip
    for timing in arrangement.timings:
        entry = {"how": timing.how, "clock_offset": float(timing.clock_offset),
                 "index_shift": timing.index_shift}  # fmt: skip
        if timing.beats is not None:
            entry["beats"] = timing.beats.to_dict()
        out["sources"][timing.source] = entry
    return out


__all__ = [
    "MODES", "UPSTROKE_SIGNALS", "CHAIN_MARGIN", "BASELINES", "Timing", "Arrangement",
    "resolve_mode", "record_rate", "arrange",
    "prepare_recording", "baseline_estimates", "clock_offsets", "beats_report",
]  # fmt: skip
