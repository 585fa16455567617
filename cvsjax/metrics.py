"""Clinical metrics of a steady-state beat (docs/model.md section 10), names and units exact.

`waveform_metrics` (extrema and integrals) is written in `jax.numpy` and is
differentiable; `event_metrics` (valve timings, EDP, PV corners) locates valve events
on the sampled beat with sub-sample interpolation, in numpy.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .layout import layout_of
from .model import VOLUMES
from .options import valve_parameter

METRIC_UNITS = {
    "EDV": "ml", "ESV": "ml", "SV": "ml", "EF": "-", "SV_forward": "ml", "CO": "l/min",
    "regurgitant_volume": "ml", "regurgitant_fraction": "-",
    "P_ao_sys": "mmHg", "P_ao_dia": "mmHg", "P_lv_max": "mmHg", "EDP": "mmHg",
    "Q_mt_peak": "ml/s", "t_Q_mt_peak": "s", "t_mv_open": "s", "t_A_max": "s",
    "t_mv_close": "s", "pv_corners": "ml, mmHg",
}  # fmt: skip
METRIC_NAMES = tuple(METRIC_UNITS)
PV_EVENTS = ("mv_close", "av_open", "av_close", "mv_open")
WAVEFORM_METRICS = ("EDV", "ESV", "SV", "EF", "SV_forward", "CO", "regurgitant_volume",
                    "regurgitant_fraction", "P_ao_sys", "P_ao_dia", "P_lv_max",
                    "Q_mt_peak")  # fmt: skip
"""The metrics of `waveform_metrics`: extrema and integrals, always defined and
differentiable (valve timings and EDP are located events: NaN where one is missing)."""


def _trapezoid(t, f):
    return jnp.sum(0.5 * (f[1:] + f[:-1]) * (t[1:] - t[:-1]))


def waveform_metrics(t, traces, heart_rate, mitral_backflow=True):
    """Extrema and integrals of one beat; `traces` maps signal names to arrays on `t` [s].

    Differentiable (jax.numpy). Returns EDV, ESV, SV, EF, SV_forward, CO,
    regurgitant_volume, regurgitant_fraction, P_ao_sys, P_ao_dia, P_lv_max, Q_mt_peak.
    `mitral_backflow=False` (a Heaviside mitral valve): chambers see max(Q_mt, 0), so no
    volume flows back whatever the sign of the smooth law's Q_mt state.
    """
    v_lv = traces["V_lv"]
    edv, esv = jnp.max(v_lv), jnp.min(v_lv)
    sv_forward = _trapezoid(t, jnp.maximum(traces["Q_av"], 0.0))
    backflow = jnp.maximum(-traces["Q_mt"], 0.0) if mitral_backflow else 0.0 * traces["Q_mt"]
    regurgitant = _trapezoid(t, backflow)
    return {
        "EDV": edv,
        "ESV": esv,
        "SV": edv - esv,
        "EF": (edv - esv) / edv,
        "SV_forward": sv_forward,
        "CO": sv_forward * heart_rate / 1000.0,
        "regurgitant_volume": regurgitant,
        "regurgitant_fraction": regurgitant / (regurgitant + sv_forward),
        "P_ao_sys": jnp.max(traces["P_ao"]),
        "P_ao_dia": jnp.min(traces["P_ao"]),
        "P_lv_max": jnp.max(traces["P_lv"]),
        "Q_mt_peak": jnp.max(traces["Q_mt"]),
    }


def beat_metrics(params, ts, trace):
    """`waveform_metrics` of a saved beat (times `ts` [s], states `trace` (n, 12)).

    Traceable and differentiable: the one path from a beat to its metrics in JAX.
    """
    from .model import signals_on_grid

    sig = signals_on_grid(params, ts, trace)
    return waveform_metrics(ts, sig, params.HR, mitral_backflow=params.mitral == "aperture")


def _longest_run(mask):
    """(first, last) index of the longest cyclic run of True in `mask`, or None."""
    n = len(mask)
    if not mask.any():
        return None
    if mask.all():
        return 0, n - 1
    start = int(np.argmin(mask))  # a False: unroll the cycle from here
    rolled = np.roll(mask, -start)
    best, best_len, i = None, 0, 0
    while i < n:
        if rolled[i]:
            j = i
            while j + 1 < n and rolled[j + 1]:
                j += 1
            if j - i + 1 > best_len:
                best, best_len = (i, j), j - i + 1
            i = j + 1
        else:
            i += 1
    return (best[0] + start) % n, (best[1] + start) % n


def _crossing_down(t, f, k, dt):
    """Time in [t_k, t_k + dt] where f, > 0 at sample k, reaches 0 before sample k + 1.

    Extrapolates the last two samples before the event (f may land on a plateau at the
    event, as A = dc or Q = 0 of the exact law do); interpolates if that fails.
    """
    n = len(f)
    f0, f1 = f[k], f[(k + 1) % n]
    slope = (f[k - 1] - f0) / dt
    if slope > 0 and 0 < f0 <= slope * dt:
        return t[k] + f0 / slope
    if f1 < 0 < f0:
        return t[k] + dt * f0 / (f0 - f1)
    return t[k] + dt


def _crossing_up(t, f, k, dt):
    """Time in [t_k, t_k + dt] where f crosses 0 upwards between samples k and k + 1."""
    n = len(f)
    f0, f1 = f[k], f[(k + 1) % n]
    if f0 <= 0 < f1:
        return t[k] + dt * (-f0) / (f1 - f0)
    return t[k] + dt


def _valve_events(t, closed, distance, dp, period):
    """(close time, open time) [s, mod T] of the longest closed stretch of a valve.

    `distance` > 0 while open and reaches 0 at closure; the valve opens when `dp` crosses
    0 upwards.
    """
    run = _longest_run(closed)
    if run is None or closed.all():
        return np.nan, np.nan
    first, last = run
    dt = t[1] - t[0]
    t_close = _crossing_down(t, distance, (first - 1) % len(t), dt)
    t_open = _crossing_up(t, dp, last, dt)
    return float(np.mod(t_close, period)), float(np.mod(t_open, period))


def _peak_time(t, f):
    """Time of the maximum of f, refined by a parabola through the three top samples."""
    k = int(np.argmax(f))
    n = len(f)
    fm, f0, fp = f[(k - 1) % n], f[k], f[(k + 1) % n]
    denom = fm - 2 * f0 + fp
    shift = 0.5 * (fm - fp) / denom if denom < 0 else 0.0
    return float(t[k] + np.clip(shift, -0.5, 0.5) * (t[1] - t[0]))


def _tolerances(params, valve_law, smoothing):
    """What counts as a closed valve: flow [ml/s] and aperture above dc [cm^2]."""
    if valve_law == "exact":
        return 1e-9, 1e-9
    return 3.0 * float(smoothing.flow), float((smoothing.offset + 5.0) * smoothing.area)


def event_metrics(t, traces, params, valve_law="exact", smoothing=None):
    """Valve timings [s, mod T], EDP [mmHg] and PV corners (V_lv [ml], P_lv [mmHg])."""
    t = np.asarray(t)[:-1]  # the last sample is the start of the next beat
    tr = {k: np.asarray(v)[:-1] for k, v in traces.items()}
    period = float(params.period)
    q_tol, a_tol = _tolerances(params, valve_law, smoothing)
    ends = layout_of(params).valve_connection

    def valve_events(v):
        # a valve's own drop (the mitral's is P_la - P_lv with active atria); closed while
        # dP <= 0 and Q <= 0 (Smith) or A <= dc (aperture: the freeze)
        dp = tr[f"P_{ends[v].up}"] - tr[f"P_{ends[v].down}"]
        if params.valve_model(v) == "aperture":
            distance = tr[f"A_{v}"] - (float(getattr(params, valve_parameter("dc", v))) + a_tol)
        else:
            distance = tr[f"Q_{v}"] - q_tol
        return _valve_events(t, (distance <= 0) & (dp <= 0), distance, dp, period)

    mv_close, mv_open = valve_events("mt")
    av_close, av_open = valve_events("av")

    def at(name, time):
        if not np.isfinite(time):
            return np.nan
        return float(np.interp(time, t, tr[name], period=period))

    times = dict(mv_close=mv_close, av_open=av_open, av_close=av_close, mv_open=mv_open)
    corners = {k: {"V_lv": at("V_lv", v), "P_lv": at("P_lv", v)} for k, v in times.items()}
    return {
        "EDP": at("P_lv", mv_close),
        "t_Q_mt_peak": _peak_time(t, tr["Q_mt"]),
        "t_mv_open": mv_open,
        "t_A_max": _peak_time(t, tr["A_mt"]) if params.mitral == "aperture" else np.nan,
        "t_mv_close": mv_close,
        "pv_corners": corners,
        "t_av_open": av_open,
        "t_av_close": av_close,
    }


PHYSICAL_SIGNALS = (*VOLUMES, "A_mt")
"""The signals whose range `nonphysical_detail` checks."""


def extremes(t, traces, names=PHYSICAL_SIGNALS, xp=np):
    """name -> (min, t at min, max, t at max) of sampled signals (`xp`: numpy or jax.numpy)."""
    out = {}
    for name in names:
        x = traces[name]
        low, high = xp.argmin(x), xp.argmax(x)
        out[name] = (x[low], t[low], x[high], t[high])
    return out


AMAX_SLACK = 1e-9
"""Relative round-off allowed above Amax before an aperture counts as nonphysical."""


def physical(ranges, params):
    """Whether a beat is physical, from `extremes` (traceable, with `xp=jax.numpy`): every
    chamber volume > 0 ml and the mitral aperture within [0, Amax] [cm^2]."""
    ok = jnp.all(jnp.stack([jnp.asarray(ranges[name][0]) > 0 for name in VOLUMES]), axis=0)
    if params.mitral == "aperture":
        low, high = jnp.asarray(ranges["A_mt"][0]), jnp.asarray(ranges["A_mt"][2])
        ok = ok & (low >= 0) & (high <= params.Amax * (1 + AMAX_SLACK))
    return ok


def nonphysical_detail(ranges, params) -> str:
    """Why a beat is not `physical` ('' if it is), from `extremes`: a chamber volume <= 0
    ml, or the mitral aperture below 0 or above Amax [cm^2]."""
    for name in VOLUMES:
        low, t_low = (float(v) for v in ranges[name][:2])
        if not low > 0:
            return f"{name} = {low:.4g} ml <= 0 at t = {t_low:.3f} s"
    if params.mitral == "aperture":
        low, t_low, high, t_high = (float(v) for v in ranges["A_mt"])
        amax = float(params.Amax)
        if low < 0:
            return f"A_mt = {low:.4g} cm^2 < 0 at t = {t_low:.3f} s"
        if high > amax * (1 + AMAX_SLACK):
            return f"A_mt = {high:.4g} cm^2 > Amax = {amax:.4g} at t = {t_high:.3f} s"
    return ""


class TracedMetrics(dict):
    """The metrics of a traced beat: `WAVEFORM_METRICS` only (the others are events
    located on the host, without derivatives)."""

    def __missing__(self, name):
        if name in METRIC_UNITS:
            raise KeyError(
                f"metric {name!r} is located on the sampled beat on the host and has no "
                f"derivative: under a trace (jit, vmap, grad) cvsjax.metrics gives only "
                f"{', '.join(WAVEFORM_METRICS)}"
            )
        raise KeyError(f"unknown metric {name!r}; metrics: {', '.join(METRIC_NAMES)}")


def metrics(solution) -> dict:
    """Every metric of docs/model.md section 10 of a `Solution`'s last beat.

    Returns name -> float (units in `METRIC_UNITS`); `pv_corners` maps each valve event
    (mv_close, av_open, av_close, mv_open) to {"V_lv": ml, "P_lv": mmHg}. Timings are
    times within the beat (t mod T) [s]; NaN where an event does not occur (e.g.
    t_A_max of a Heaviside mitral valve). Under a trace (a `Solution` of
    `cvsjax.simulate` inside jit, vmap or grad) it returns the differentiable
    `WAVEFORM_METRICS` as arrays (a `TracedMetrics`).
    """
    if solution.is_traced:
        wave = waveform_metrics(solution.t, solution.traces, solution.params.HR,
                                mitral_backflow=solution.params.mitral == "aperture")  # fmt: skip
        return TracedMetrics(wave)
    wave = waveform_metrics(
        jnp.asarray(solution.t), {k: jnp.asarray(v) for k, v in solution.traces.items()},
        solution.params.HR, mitral_backflow=solution.params.mitral == "aperture",
    )  # fmt: skip
    out = {k: float(v) for k, v in wave.items()}
    events = event_metrics(
        solution.t, solution.traces, solution.params, solution.valve_law, solution.smoothing
    )
    out.update({k: v for k, v in events.items() if k in METRIC_UNITS})
    return {k: out[k] for k in METRIC_NAMES}
