"""The calibration targets of docs/model.md section 11.4 (a healthy adult at HR 60) as data,
and the table of a simulated beat against them (docs/calibration.md).

`target_table(solution, reference)` compares a converged `Solution` (exact law) with every
target that applies to its configuration; `reference` is the `healthy` preset's metrics
(`reference_metrics()`), against which the ventricular operating point is judged. A value
meets a target when it lies within [low, high] (a missing bound: no bound).
"""

from __future__ import annotations

import math
from typing import NamedTuple

from ..model.heart import wrapped_distance
from ..model.metrics import aperture_kinetics, event_metrics, metrics
from ..model.valves import law_of


class Target(NamedTuple):
    """A target: `quantity` within [`low`, `high`] (None: unbounded) in `unit`; `why`."""

    quantity: str
    low: float | None
    high: float | None
    unit: str
    why: str


TARGETS = (
    Target("E_over_A", 1.0, 2.0, "-", "normal transmitral Doppler (ASE/EACVI 2016: 0.8 - 2)"),
    Target("atrial_filling_fraction", 0.15, 0.40, "-", "atrial contribution to LV filling at rest"),
    Target("P_la_mean - P_th", 4.0, 12.0, "mmHg",
           "normal LA pressure (5-12 mmHg); this circulation's venous pressures are ~4 mmHg lower"),
    Target("pulmonary_vein_reversal_volume", None, 5.0, "ml",
           "a small atrial reversal wave (Ar) is normal; a large one means R_pula is too small"),
    Target("V_la_max", 35.0, 80.0, "ml", "normal LA volumes"),
    Target("V_la_min", 15.0, 40.0, "ml", "normal LA volumes"),
    Target("t_mv_close - t_A_peak", 0.0, 0.12, "s",
           "the mitral valve closes after the A peak of Q_mt, within 0.12 s of it"),
    Target("t_av_open - t_mv_close", 0.020, None, "s",
           "LV isovolumic contraction >= 20 ms: the mitral closes before the aortic valve opens"),
)  # fmt: skip
"""The targets of every configuration with active atria."""
OPERATING_POINT = ("SV", "ESV", "P_ao_sys", "P_ao_dia")
OPERATING_TOLERANCE = 0.15
"""The ventricular operating point: these metrics within 15 % of the `healthy` preset's
(atria add filling, not a different circulation)."""
AORTIC_TARGETS = (
    Target("aortic opening time", 0.020, 0.060, "s",
           "echo valve kinetics (rapid opening): A_av from leaving dc to 90 % of its maximum"),
    Target("aortic closing time", 0.020, 0.060, "s",
           "echo valve kinetics (rapid closing): from the end of forward flow to the freeze"),
    Target("regurgitant_fraction_av", None, 0.03, "-", "a competent aortic valve (< 0.03)"),
)  # fmt: skip
"""The targets of a dynamic (aperture) aortic valve; opening and closing times by
`cvsjax.model.metrics.aperture_kinetics`."""
COLUMNS = ("quantity", "target", "value", "unit", "met")


def target_values(solution, m=None) -> dict[str, float]:
    """quantity -> value of every target of `TARGETS` and `AORTIC_TARGETS` that applies to
    `solution`'s configuration (the aortic ones only for an aperture aortic valve);
    `m`: its `metrics` if already computed."""
    params = solution.params
    m = metrics(solution) if m is None else m
    events = event_metrics(solution.t, solution.traces, params, solution.valve_law,
                           solution.smoothing)  # fmt: skip
    period = float(params.period)
    values = {
        "E_over_A": m["E_over_A"],
        "atrial_filling_fraction": m["atrial_filling_fraction"],
        "P_la_mean - P_th": m["P_la_mean"] - float(params.P_th),
        "pulmonary_vein_reversal_volume": m["pulmonary_vein_reversal_volume"],
        "V_la_max": m["V_la_max"],
        "V_la_min": m["V_la_min"],
        "t_mv_close - t_A_peak": float(
            wrapped_distance(m["t_mv_close"], events["t_A_peak"], period)
        ),
        "t_av_open - t_mv_close": (events["t_av_open"] - m["t_mv_close"]) % period,
    }
    if law_of(params, "av").moving_area:
        kinetics = aperture_kinetics(solution.t, solution.traces, params, "av",
                                     solution.valve_law, solution.smoothing)  # fmt: skip
        values.update({"aortic opening time": kinetics["opening"],
                       "aortic closing time": kinetics["closing"],
                       "regurgitant_fraction_av": m["regurgitant_fraction_av"]})  # fmt: skip
    return values


def _met(value, low, high) -> bool:
    return (math.isfinite(value) and (low is None or value >= low)
            and (high is None or value <= high))  # fmt: skip


def _range(low, high, unit) -> str:
    unit = "" if unit == "-" else f" {unit}"
    if low is None:
        return f"<= {high:g}{unit}"
    if high is None:
        return f">= {low:g}{unit}"
    return f"{low:g} - {high:g}{unit}"


def target_table(solution, reference) -> list[dict]:
    """Rows (`COLUMNS`: quantity, target (text), value, unit, met) of `solution` (a
    converged beat of a configuration with active atria; exact law for the timings as
    calibrated) against `TARGETS`, the operating point of `OPERATING_POINT` within
    `OPERATING_TOLERANCE` of `reference` (the `healthy` preset's metrics), and, with an
    aperture aortic valve, `AORTIC_TARGETS`."""
    m = metrics(solution)
    values = target_values(solution, m)
    rows = []
    moving = law_of(solution.params, "av").moving_area
    for t in TARGETS + (AORTIC_TARGETS if moving else ()):
        value = values[t.quantity]
        rows.append(dict(quantity=t.quantity, target=_range(t.low, t.high, t.unit),
                         value=value, unit=t.unit, met=_met(value, t.low, t.high)))  # fmt: skip
    for name in OPERATING_POINT:
        ref = reference[name]
        low, high = (1 - OPERATING_TOLERANCE) * ref, (1 + OPERATING_TOLERANCE) * ref
        unit = "ml" if name in ("SV", "ESV") else "mmHg"
        target = f"{ref:.4g} {unit} +- {100 * OPERATING_TOLERANCE:g} %"
        rows.append(dict(quantity=name, target=target, value=m[name], unit=unit,
                         met=_met(m[name], low, high)))  # fmt: skip
    return rows


def reference_metrics(valve_law="exact", **simulate_args) -> dict:
    """The `healthy` preset's metrics (the operating point's reference), simulated with
    `valve_law` and `simulate_args` (e.g. `n_points`, `tol`)."""
    from ..model.parameters import preset
    from ..solve.simulate import simulate

    return metrics(simulate(preset("healthy"), valve_law=valve_law, throw=True, **simulate_args))


def format_table(tables: dict[str, list[dict]]) -> str:
    """A markdown table of `target_table` rows: a row per quantity, a column per entry of
    `tables` (e.g. preset name -> rows) with "value (met)" or "value (NOT met)"; "-" where
    a quantity does not apply."""
    targets: dict[str, str] = {}
    for rows in tables.values():
        for r in rows:
            targets.setdefault(r["quantity"], r["target"])
    lines = ["| quantity | target | " + " | ".join(tables) + " |",
             "|---|---|" + "---|" * len(tables)]  # fmt: skip
    for quantity, target in targets.items():
        cells = []
        for rows in tables.values():
            r = next((r for r in rows if r["quantity"] == quantity), None)
            cells.append("-" if r is None else
                         f"{r['value']:.4g} ({'met' if r['met'] else 'NOT met'})")  # fmt: skip
        lines.append(f"| {quantity} | {target} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


__all__ = ["Target", "TARGETS", "AORTIC_TARGETS", "OPERATING_POINT", "OPERATING_TOLERANCE",
           "target_values", "target_table", "reference_metrics", "format_table"]  # fmt: skip
