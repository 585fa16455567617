"""Clinical metrics of a steady-state beat (docs/model.md sections 10 and 11.3), names and
units exact.

`waveform_metrics` (extrema and integrals) is written in `jax.numpy` and is
differentiable; `event_metrics` (valve timings, EDP, PV corners, the E and A waves, the
left atrium's a and v waves) locates events on the sampled beat with sub-sample
interpolation, in numpy. The metrics follow the configuration (`metric_names`): the paper's
configurations have `METRIC_NAMES`; a chamber group adds its own (`ChamberGroup.metric_units`:
active atria's E and A waves, LA pressures and volumes); a chamber group with
`valve_metrics` (active atria) or an aperture valve other than the mitral adds
`VALVE_METRICS` (four per valve).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .chambers import CHAMBER_GROUP_TYPES, chambers_of
from .curves import parabola_vertex, trapezoid
from .equations import SIGNAL_UNITS
from .layout import layout_of
from .options import VALVES
from .valves import law_of

_PAPER_UNITS = {
    "EDV": "ml", "ESV": "ml", "SV": "ml", "EF": "-", "SV_forward": "ml", "CO": "l/min",
    "regurgitant_volume": "ml", "regurgitant_fraction": "-",
    "P_ao_sys": "mmHg", "P_ao_dia": "mmHg", "P_lv_max": "mmHg", "EDP": "mmHg",
    "Q_mt_peak": "ml/s", "t_Q_mt_peak": "s", "t_mv_open": "s", "t_A_max": "s",
    "t_mv_close": "s", "pv_corners": "ml, mmHg",
}  # fmt: skip
_GROUP_UNITS = {n: u for g in CHAMBER_GROUP_TYPES.values() for n, u in g.metric_units.items()}
_VALVE_UNITS = {
    name: unit
    for v in VALVES
    for name, unit in ((f"t_{v}_open", "s"), (f"t_{v}_close", "s"),
                       (f"regurgitant_volume_{v}", "ml"), (f"regurgitant_fraction_{v}", "-"))
}  # fmt: skip
METRIC_UNITS = {**_PAPER_UNITS, **_GROUP_UNITS, **_VALVE_UNITS}
"""Every metric of any configuration and its unit."""
METRIC_NAMES = tuple(_PAPER_UNITS)
"""The metrics of the paper's configurations (docs/model.md section 10)."""
VALVE_METRICS = tuple(_VALVE_UNITS)
"""The per-valve metrics (section 11.3) of a configuration with atria or another aperture."""
PV_EVENTS = ("mv_close", "av_open", "av_close", "mv_open")
WAVEFORM_METRICS = ("EDV", "ESV", "SV", "EF", "SV_forward", "CO", "regurgitant_volume",
                    "regurgitant_fraction", "P_ao_sys", "P_ao_dia", "P_lv_max",
                    "Q_mt_peak")  # fmt: skip
"""The metrics of `waveform_metrics` of the paper's configurations: extrema and integrals,
always defined and differentiable (valve timings and EDP are located events: NaN where one
is missing). `waveform_metric_names` gives any configuration's."""
VALVE_WAVEFORM_METRICS = tuple(n for n in VALVE_METRICS if n.startswith("regurgitant"))


def has_valve_metrics(params) -> bool:
    """Whether the configuration has the valve metrics and the valve-area figure: a chamber
    group with `valve_metrics` (active atria), or a moving area on a valve other than the
    mitral."""
    moving = any(law_of(params, v).moving_area for v in VALVES[1:])
    return chambers_of(params).valve_metrics or moving


def metric_names(params) -> tuple[str, ...]:
    """The metrics of `params`' configuration, in order: `METRIC_NAMES`, then its chamber
    group's (`ChamberGroup.metric_units`), then `VALVE_METRICS` if `has_valve_metrics`."""
    group = tuple(chambers_of(params).metric_units)
    return METRIC_NAMES + group + (VALVE_METRICS if has_valve_metrics(params) else ())


def waveform_metric_names(params) -> tuple[str, ...]:
    """The differentiable metrics (`waveform_metrics`) of `params`' configuration."""
    group = chambers_of(params).waveform_metric_names
    valves = VALVE_WAVEFORM_METRICS if has_valve_metrics(params) else ()
    return WAVEFORM_METRICS + group + valves


def _backflow(traces, params, valve):
    """max(-Q_v, 0) [ml/s] of a valve whose law lets the chambers see backflow (the
    aperture's); 0 for the others (a Smith valve's chambers see max(Q_v, 0), whatever the
    sign of the smooth law's Q_v state)."""
    q = traces[f"Q_{valve}"]
    return jnp.maximum(-q, 0.0) if law_of(params, valve).backflow else 0.0 * q


def waveform_metrics(t, traces, params):
    """Extrema and integrals of one beat (`waveform_metric_names(params)`); `traces` maps
    signal names to arrays on `t` [s], from 0 to T inclusive.

    Differentiable (jax.numpy). The paper's: EDV, ESV, SV, EF, SV_forward, CO,
    regurgitant_volume, regurgitant_fraction (the mitral's), P_ao_sys, P_ao_dia, P_lv_max,
    Q_mt_peak. A chamber group adds its own (`ChamberGroup.waveform_metrics`: active
    atria's P_la_mean, pulmonary_vein_reversal_volume, V_la_max, V_la_min, LA_EF); with
    `has_valve_metrics`, the configuration adds regurgitant_volume_v and
    regurgitant_fraction_v of each valve: the mitral's are section 10's; the others' are
    backflow over forward volume through the valve (integral of max(-Q_v, 0) / integral
    of max(Q_v, 0): the clinical fraction of aortic regurgitation); 0 for a Smith valve,
    which has no backflow.
    """
    v_lv = traces["V_lv"]
    edv, esv = jnp.max(v_lv), jnp.min(v_lv)
    sv_forward = trapezoid(t, jnp.maximum(traces["Q_av"], 0.0))
    regurgitant = trapezoid(t, _backflow(traces, params, "mt"))
    out = {
        "EDV": edv,
        "ESV": esv,
        "SV": edv - esv,
        "EF": (edv - esv) / edv,
        "SV_forward": sv_forward,
        "CO": sv_forward * params.HR / 1000.0,
        "regurgitant_volume": regurgitant,
        "regurgitant_fraction": regurgitant / (regurgitant + sv_forward),
        "P_ao_sys": jnp.max(traces["P_ao"]),
        "P_ao_dia": jnp.min(traces["P_ao"]),
        "P_lv_max": jnp.max(traces["P_lv"]),
        "Q_mt_peak": jnp.max(traces["Q_mt"]),
    }
    out.update(chambers_of(params).waveform_metrics(t, traces, params, trapezoid))
    if has_valve_metrics(params):
        out.update(regurgitant_volume_mt=regurgitant,
                   regurgitant_fraction_mt=out["regurgitant_fraction"])  # fmt: skip
        for v in VALVES[1:]:
            back = trapezoid(t, _backflow(traces, params, v))
            forward = trapezoid(t, jnp.maximum(traces[f"Q_{v}"], 0.0))
            out[f"regurgitant_volume_{v}"] = back
            out[f"regurgitant_fraction_{v}"] = back / forward
    return {k: out[k] for k in waveform_metric_names(params)}


def beat_metrics(params, ts, trace):
    """`waveform_metrics` of a saved beat (times `ts` [s], states `trace` (n, states)).

    Traceable and differentiable: the one path from a beat to its metrics in JAX.
    """
    from .equations import signals_on_grid

    return waveform_metrics(ts, signals_on_grid(params, ts, trace), params)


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
    shift, _ = parabola_vertex(f[(k - 1) % n], f[k], f[(k + 1) % n])
    return float(t[k] + shift * (t[1] - t[0]))


def _tolerances(params, valve_law, smoothing):
    """What counts as a closed valve: flow [ml/s] and aperture above dc [cm^2]."""
    if valve_law == "exact":
        return 1e-9, 1e-9
    return 3.0 * float(smoothing.flow), float((smoothing.offset + 5.0) * smoothing.area)


def _valve_state(tr, params, valve, tolerances):
    """(closed mask, distance to closure, dP [mmHg]) of `valve` on the samples: closed
    while dP <= 0 and the law's `closed_distance` <= 0 (Smith: Q <= 0; aperture: A <= dc,
    the freeze), within the tolerances of `_tolerances`."""
    c = layout_of(params).valve_connection[valve]
    dp = tr[f"P_{c.up}"] - tr[f"P_{c.down}"]
    distance = law_of(params, valve).closed_distance(valve, tr, params, tolerances)
    return (distance <= 0) & (dp <= 0), distance, dp


def _open_window(closed):
    """Sample indices from the valve's opening to its next closure (cyclic, in order), the
    complement of its longest closed stretch; None if it never closes or never opens."""
    run = _longest_run(closed)
    if run is None or closed.all():
        return None
    first, last = run
    n = len(closed)
    return (last + 1 + np.arange(n - ((last - first) % n + 1))) % n


def _beat(t, traces):
    """The beat without its last sample (the start of the next beat)."""
    return np.asarray(t)[:-1], {k: np.asarray(v)[:-1] for k, v in traces.items()}


def event_signals(params) -> tuple[str, ...]:
    """The signals `event_metrics` reads for `params`' configuration."""
    lay = layout_of(params)
    names = ["P_lv", "P_ao", "V_lv", "Q_mt", "Q_av", "A_mt"]
    for v in VALVES if has_valve_metrics(params) else ("mt", "av"):
        c = lay.valve_connection[v]
        names += [f"P_{c.up}", f"P_{c.down}", f"Q_{v}"]
        names += list(law_of(params, v).metric_signals(v))
    names += list(lay.group.event_signals)
    return tuple(dict.fromkeys(names))


def event_metrics(t, traces, params, valve_law="exact", smoothing=None):
    """The located metrics of a beat: valve timings [s, mod T], EDP [mmHg] and PV corners
    (V_lv [ml], P_lv [mmHg]); a chamber group's (`ChamberGroup.event_metrics`: active
    atria's E and A waves and P_la_a, P_la_v [mmHg]); with per-valve metrics t_v_open,
    t_v_close of each valve.

    `traces` needs `event_signals(params)`. Besides the metrics it returns t_av_open,
    t_av_close (always), t_E_peak, t_A_peak (atria) and `notes`: metric -> why it is NaN.
    """
    t, tr = _beat(t, traces)
    period = float(params.period)
    tolerances = _tolerances(params, valve_law, smoothing)
    times, closed = {}, {}
    for v in VALVES if has_valve_metrics(params) else ("mt", "av"):
        closed[v], distance, dp = _valve_state(tr, params, v, tolerances)
        times[v] = _valve_events(t, closed[v], distance, dp, period)

    def at(name, time):
        if not np.isfinite(time):
            return np.nan
        return float(np.interp(time, t, tr[name], period=period))

    (mv_close, mv_open), (av_close, av_open) = times["mt"], times["av"]
    events = dict(mv_close=mv_close, av_open=av_open, av_close=av_close, mv_open=mv_open)
    corners = {k: {"V_lv": at("V_lv", v), "P_lv": at("P_lv", v)} for k, v in events.items()}
    out = {
        "EDP": at("P_lv", mv_close),
        "t_Q_mt_peak": _peak_time(t, tr["Q_mt"]),
        "t_mv_open": mv_open,
        "t_A_max": _peak_time(t, tr["A_mt"]) if law_of(params, "mt").moving_area else np.nan,
        "t_mv_close": mv_close,
        "pv_corners": corners,
        "t_av_open": av_open,
        "t_av_close": av_close,
    }
    notes = {}
    if has_valve_metrics(params):
        for v, (close, open_) in times.items():
            out[f"t_{v}_open"], out[f"t_{v}_close"] = open_, close
    group, notes = chambers_of(params).event_metrics(
        t, tr, params, _open_window(closed["mt"]), closed["mt"]
    )
    out.update(group)
    out["notes"] = notes
    return out


KINETICS_FRACTION = 0.9
"""An aperture's opening lasts from leaving dc to `KINETICS_FRACTION` of its maximum."""


def _level_crossings(t_window, x, level):
    """Times [s] at which `x` (on the uniform `t_window`) first rises to and last falls
    from `level`, linearly interpolated."""
    dt = t_window[1] - t_window[0]
    above = np.flatnonzero(x >= level)
    i, j = above[0], above[-1]
    rise = t_window[i] - (dt * (x[i] - level) / (x[i] - x[i - 1]) if i else 0.0)
    fall = t_window[j] + (dt * (x[j] - level) / (x[j] - x[j + 1]) if j + 1 < len(x) else 0.0)
    return rise, fall


def aperture_kinetics(t, traces, params, valve, valve_law="exact", smoothing=None) -> dict:
    """How fast an aperture valve's leaflets move in a beat [s] (the echo's rapid phases):

    - `opening`: from the opening (A leaves dc, `t_{valve}_open`) to A first at
      `KINETICS_FRACTION` (90 %) of its maximum;
    - `closing`: the rapid closing, from the end of forward flow (Q_v's last downward zero
      crossing while open: the reversed gradient starts to shut the leaflets) to the freeze
      at dc (`t_{valve}_close`); 0 if the flow does not reverse;
    - `closing_from_90`: from A last at 90 % of its maximum to the freeze, which adds the
      slow closing, the leaflets' drift with the falling gradient during ejection.

    NaN if the valve does not open and close in the beat.
    """
    t, tr = _beat(t, traces)
    period = float(params.period)
    tolerances = _tolerances(params, valve_law, smoothing)
    closed, distance, dp = _valve_state(tr, params, valve, tolerances)
    window = _open_window(closed)
    if window is None:
        return dict.fromkeys(("opening", "closing", "closing_from_90"), np.nan)
    t_close, t_open = _valve_events(t, closed, distance, dp, period)
    dt = t[1] - t[0]
    t_window = t[window[0]] + dt * np.arange(len(window))  # unrolled past T
    area = tr[f"A_{valve}"][window]
    dc = law_of(params, valve).area_range(valve, params)[0]
    rise, fall = _level_crossings(t_window, area, dc + KINETICS_FRACTION * (area.max() - dc))
    q = tr[f"Q_{valve}"][window]
    down = np.flatnonzero((q[:-1] > 0) & (q[1:] <= 0))
    if len(down):
        k = down[-1]
        end_of_forward = t_window[k] + dt * q[k] / (q[k] - q[k + 1])
    else:
        end_of_forward = t_close
    return {
        "opening": float(np.mod(rise - t_open, period)),
        "closing": float(np.mod(t_close - end_of_forward, period)),
        "closing_from_90": float(np.mod(t_close - fall, period)),
    }


def physical_signals(params) -> tuple[str, ...]:
    """The signals `physical` checks: every chamber volume of the layout and each valve
    law's `range_signals` (an aperture's area)."""
    ranged = tuple(n for v in VALVES for n in law_of(params, v).range_signals(v))
    return layout_of(params).volumes + ranged


def extremes(t, traces, params, xp=np):
    """name -> (min, t at min, max, t at max) of the sampled `traces` named by
    `physical_signals(params)` (`xp`: numpy or jax.numpy)."""
    out = {}
    for name in physical_signals(params):
        x = traces[name]
        low, high = xp.argmin(x), xp.argmax(x)
        out[name] = (x[low], t[low], x[high], t[high])
    return out


AMAX_SLACK = 1e-9
"""Relative round-off allowed above a law's high bound (an aperture's Amax) before a state
counts as nonphysical."""


def _ranges(params):
    """The valve laws' `physical_ranges`: (signal, low, high, what high is)."""
    return [r for v in VALVES for r in law_of(params, v).physical_ranges(v, params)]


def physical(ranges, params):
    """Whether a beat is physical, from `extremes` (traceable, with `xp=jax.numpy`): every
    chamber volume of the layout > 0 ml and each valve law's `physical_ranges` kept (an
    aperture's area within [0, its Amax] [cm^2])."""
    volumes = layout_of(params).volumes
    ok = jnp.all(jnp.stack([jnp.asarray(ranges[name][0]) > 0 for name in volumes]), axis=0)
    for name, low_bound, high_bound, _ in _ranges(params):
        low, high = jnp.asarray(ranges[name][0]), jnp.asarray(ranges[name][2])
        ok = ok & (low >= low_bound) & (high <= high_bound * (1 + AMAX_SLACK))
    return ok


def nonphysical_detail(ranges, params) -> str:
    """Why a beat is not `physical` ('' if it is), from `extremes`: a chamber volume <= 0
    ml, or a valve law's state outside its `physical_ranges` (an aperture below 0 or above
    its Amax [cm^2])."""
    for name in layout_of(params).volumes:
        low, t_low = (float(v) for v in ranges[name][:2])
        if not low > 0:
            return f"{name} = {low:.4g} ml <= 0 at t = {t_low:.3f} s"
    for name, low_bound, high_bound, what in _ranges(params):
        low, t_low, high, t_high = (float(v) for v in ranges[name])
        low_bound, high_bound = float(low_bound), float(high_bound)
        unit = "" if SIGNAL_UNITS[name] == "-" else f" {SIGNAL_UNITS[name]}"
        if low < low_bound:
            return f"{name} = {low:.4g}{unit} < {low_bound:g} at t = {t_low:.3f} s"
        if high > high_bound * (1 + AMAX_SLACK):
            return (f"{name} = {high:.7g}{unit} > {what} = {high_bound:.7g} at "
                    f"t = {t_high:.3f} s")  # fmt: skip
    return ""


class TracedMetrics(dict):
    """The metrics of a traced beat: `waveform_metric_names` only (the others are events
    located on the host, without derivatives)."""

    def __missing__(self, name):
        if name in METRIC_UNITS:
            raise KeyError(
                f"metric {name!r} is located on the sampled beat on the host and has no "
                f"derivative: under a trace (jit, vmap, grad) cvsjax.metrics gives only "
                f"{', '.join(self)}"
            )
        raise KeyError(f"unknown metric {name!r}; metrics: {', '.join(METRIC_UNITS)}")


class Metrics(dict):
    """name -> value of `metrics`; `notes` maps a metric that is NaN to why (e.g. the E
    and A waves merge)."""

    notes: dict[str, str]


def metrics(solution) -> dict:
    """Every metric of `metric_names(solution.params)` (docs/model.md sections 10, 11.3) of a
    `Solution`'s last beat.

    Returns a `Metrics` (a dict) of name -> float (units in `METRIC_UNITS`) with `notes`
    (metric -> why it is NaN); `pv_corners` maps each valve event (mv_close, av_open,
    av_close, mv_open) to {"V_lv": ml, "P_lv": mmHg}. Timings are times within the beat
    (t mod T) [s]; NaN where an event does not occur (e.g. t_A_max of a Heaviside mitral
    valve). Under a trace (a `Solution` of `cvsjax.simulate` inside jit, vmap or grad) it
    returns the differentiable `waveform_metric_names` as arrays (a `TracedMetrics`).
    """
    params = solution.params
    if solution.is_traced:
        return TracedMetrics(waveform_metrics(solution.t, solution.traces, params))
    wave = waveform_metrics(
        jnp.asarray(solution.t), {k: jnp.asarray(v) for k, v in solution.traces.items()}, params
    )
    out = {k: float(v) for k, v in wave.items()}
    events = event_metrics(solution.t, solution.traces, params, solution.valve_law,
                           solution.smoothing)  # fmt: skip
    out.update({k: v for k, v in events.items() if k in METRIC_UNITS})
    result = Metrics({k: out[k] for k in metric_names(params)})
    result.notes = events["notes"]
    return result


__all__ = [
    "METRIC_UNITS", "METRIC_NAMES", "VALVE_METRICS", "PV_EVENTS",
    "WAVEFORM_METRICS", "VALVE_WAVEFORM_METRICS",
    "has_valve_metrics", "metric_names", "waveform_metric_names", "waveform_metrics",
    "beat_metrics", "event_signals",
    "event_metrics", "KINETICS_FRACTION", "aperture_kinetics", "physical_signals", "extremes",
    "AMAX_SLACK", "physical", "nonphysical_detail", "TracedMetrics", "Metrics", "metrics",
]  # fmt: skip
