"""Active atria (option `atria = "active"`, docs/model.md section 11.2): the left atrium
between the pulmonary veins and the mitral valve, the right between the vena cava and the
tricuspid, each a time-varying elastance driven by a periodic atrial activation."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..curves import parabola_vertex
from ..heart import wrapped_distance
from ._group import ChamberGroup, Resistance

MERGE_DIP = 0.10
"""The E and A waves are told apart when the flow between them dips at least 10 % below
the smaller peak; a shallower dip is one merged wave."""
PEAK_FLOOR = 0.05
"""A local maximum of the forward mitral flow below 5 % of the filling window's maximum
is no wave (a ripple at the valve's closure)."""
FILLING_WAVES = ("E_peak", "A_peak", "t_E_peak", "t_A_peak", "E_over_A",
                 "atrial_filling_fraction")  # fmt: skip


def atrial_activation(tau, params):
    """Atrial activation a = exp(-B_a d^2), d the wrapped distance from C - AV_delay [-]."""
    centre = params.C - params.AV_delay
    return jnp.exp(-params.B_a * wrapped_distance(tau, centre, params.period) ** 2)


def atrial_pressure(volume, a, params, atrium):
    """P = (E_pass + E_act a) (V - V0) + P_th [mmHg] of atrium la or ra (section 11.2)."""
    g = lambda n: getattr(params, f"{n}_{atrium}")  # noqa: E731
    return (g("E_pass") + g("E_act") * a) * (volume - g("V0")) + params.P_th


def filling_waves(t, q_mt, window, e_act_la) -> tuple[dict, dict]:
    """The E and A waves of the mitral flow `q_mt` [ml/s] on samples `t` [s] (one beat,
    uniform) in its filling window (`window`: sample indices from mitral opening to the
    next closure, cyclic: the A wave crosses tau = 0).

    Returns (values, notes): E_peak, A_peak [ml/s] (first and last local maximum of the
    forward flow, parabola-refined), their times t_E_peak, t_A_peak [s, mod T], E_over_A,
    atrial_filling_fraction (forward volume after the E-A trough / all forward volume of
    the window); NaN with a reason in `notes` when the waves merge (one peak, or a dip of
    less than `MERGE_DIP`). Without atrial contraction (`e_act_la` = 0) there is no A
    wave: A_peak and E_over_A NaN, atrial_filling_fraction 0.
    """
    nan = float("nan")
    out = dict.fromkeys(FILLING_WAVES, nan)
    if window is None:
        why = "the mitral valve does not open and close in the beat"
        return out, dict.fromkeys(FILLING_WAVES, why)
    dt = t[1] - t[0]
    period = len(t) * dt
    w = q_mt[window]
    forward = np.maximum(w, 0.0)
    inner = (w[1:-1] > w[:-2]) & (w[1:-1] >= w[2:]) & (w[1:-1] > PEAK_FLOOR * w.max())
    peaks = np.flatnonzero(inner) + 1

    def peak(k):
        shift, value = parabola_vertex(w[k - 1], w[k], w[k + 1])
        return value, float(np.mod(t[window[k]] + shift * dt, period))

    if len(peaks):
        out["E_peak"], out["t_E_peak"] = peak(peaks[0])
    if e_act_la == 0:
        out["atrial_filling_fraction"] = 0.0
        why = "no atrial contraction (E_act_la = 0): no A wave"
        return out, {"A_peak": why, "t_A_peak": why, "E_over_A": why}
    trough = peaks[0] + int(np.argmin(w[peaks[0] : peaks[-1] + 1])) if len(peaks) else 0
    if len(peaks) < 2 or w[trough] > (1.0 - MERGE_DIP) * min(w[peaks[0]], w[peaks[-1]]):
        out["E_peak"] = out["t_E_peak"] = nan
        why = "the E and A waves merge (no dip between them)"
        return out, {k: why for k in FILLING_WAVES}
    out["A_peak"], out["t_A_peak"] = peak(peaks[-1])
    out["E_over_A"] = out["E_peak"] / out["A_peak"]
    out["atrial_filling_fraction"] = float(
        np.trapezoid(forward[trough:], dx=dt) / np.trapezoid(forward, dx=dt)
    )
    return out, {}


def _rows():
    rows = {}
    for c, what in (("la", "left atrium"), ("ra", "right atrium")):
        rows[f"E_act_{c}"] = ("mmHg/ml", 0.0, True, f"active elastance, {what} (0: no contraction)")
        rows[f"E_pass_{c}"] = ("mmHg/ml", 0.0, False, f"passive elastance, {what}")
        rows[f"V0_{c}"] = ("ml", -math.inf, True, f"volume at zero transmural pressure, {what}")
    rows["B_a"] = ("s^-2", 0.0, False, "atrial activation width")
    rows["AV_delay"] = ("s", -math.inf, True,
                        "atrio-ventricular delay (atrial peak before the ventricular)")  # fmt: skip
    rows["R_pula"] = ("mmHg s/ml", 0.0, False, "pulmonary vein - left atrium resistance")
    rows["R_vcra"] = ("mmHg s/ml", 0.0, False, "vena cava - right atrium resistance")
    return rows


class ActiveAtria(ChamberGroup):
    """Section 11.2's atria: P = (E_pass + E_act a) (V - V0) + P_th with the activation a of
    `atrial_activation`, fed through the resistances R_pula and R_vcra; the ventricular
    driver is periodic (atrial systole straddles tau = 0)."""

    name = "active"
    description = "active atria (section 11.2)"
    choose = "active atria (atria = 'active', e.g. --preset healthy_atria or --set atria=active)"
    native_code = 1
    chambers = ("la", "ra")
    feeds = {"mt": "la", "tc": "ra"}
    resistances = (
        Resistance("Q_pula", "pu", "la", "R_pula"),
        Resistance("Q_vcra", "vc", "ra", "R_vcra"),
    )
    pressure_depends = {"la": ("t", "V_la"), "ra": ("t", "V_ra")}
    start_volumes = {"V_la": ("V_pu", 40.0), "V_ra": ("V_vc", 40.0)}
    periodic_driver = True
    signal_units = {
        "P_la": "mmHg", "P_ra": "mmHg", "V_la": "ml", "V_ra": "ml", "Q_pula": "ml/s",
        "Q_vcra": "ml/s", "e_a": "-",
    }  # fmt: skip
    metric_units = {
        "E_peak": "ml/s", "A_peak": "ml/s", "E_over_A": "-", "atrial_filling_fraction": "-",
        "P_la_mean": "mmHg", "P_la_a": "mmHg", "P_la_v": "mmHg",
        "pulmonary_vein_reversal_volume": "ml", "V_la_max": "ml", "V_la_min": "ml", "LA_EF": "-",
    }  # fmt: skip
    waveform_metric_names = ("P_la_mean", "pulmonary_vein_reversal_volume", "V_la_max",
                             "V_la_min", "LA_EF")  # fmt: skip
    event_signals = ("P_la",)
    echo_scalars = ("E_over_A", "V_la_max", "V_la_min", "LA_EF")
    valve_metrics = True
    figures = ("atria.png", "la_pv_loop.png")
    calibrated = True

    @staticmethod
    def parameter_rows():
        return _rows()

    @staticmethod
    def defaults():
        return {
            "E_act_la": 0.29, "E_pass_la": 0.12, "V0_la": 4.0, "E_act_ra": 0.06,
            "E_pass_ra": 0.07, "V0_ra": 4.0, "B_a": 290.0, "AV_delay": 0.25, "R_pula": 0.024,
            "R_vcra": 0.01,
        }  # fmt: skip

    @staticmethod
    def signals(tau, s, params):
        e_a = atrial_activation(tau, params)
        return dict(e_a=e_a, P_la=atrial_pressure(s["V_la"], e_a, params, "la"),
                    P_ra=atrial_pressure(s["V_ra"], e_a, params, "ra"))  # fmt: skip

    @staticmethod
    def waveform_metrics(t, traces, params, trapezoid):
        """P_la_mean (absolute), pulmonary_vein_reversal_volume (integral of max(-Q_pula,
        0)), V_la_max, V_la_min, LA_EF."""
        v_max, v_min = jnp.max(traces["V_la"]), jnp.min(traces["V_la"])
        return dict(
            P_la_mean=trapezoid(t, traces["P_la"]) / (t[-1] - t[0]),
            pulmonary_vein_reversal_volume=trapezoid(t, jnp.maximum(-traces["Q_pula"], 0.0)),
            V_la_max=v_max, V_la_min=v_min, LA_EF=(v_max - v_min) / v_max,
        )  # fmt: skip

    @staticmethod
    def event_metrics(t, traces, params, mitral_window, mitral_closed):
        """The E and A waves (`filling_waves`); P_la_a, the peak P_la within the atrial
        pulse's +-2 sigma (`contraction_window`), and P_la_v, the peak P_la while the mitral
        valve is closed [mmHg]."""
        out, notes = filling_waves(t, traces["Q_mt"], mitral_window, float(params.E_act_la))
        closed = mitral_closed if mitral_window is None else np.ones(len(t), bool)
        if mitral_window is not None:
            closed[mitral_window] = False
        period = float(params.period)
        lo, hi = ActiveAtria.contraction_window(params)
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        a_wave = np.abs(np.asarray(wrapped_distance(t, centre, period))) <= half
        p_la = traces["P_la"]
        out["P_la_a"] = float(p_la[a_wave].max())
        out["P_la_v"] = float(p_la[closed].max()) if closed.any() else np.nan
        return out, notes

    @staticmethod
    def contraction_window(params):
        """The atrial pulse's peak C - AV_delay +- 2 sigma, sigma = 1 / sqrt(2 B_a)
        (MODEL.md 11.3's a-wave window)."""
        peak = float(params.C) - float(params.AV_delay)
        half = 2.0 / math.sqrt(2.0 * float(params.B_a))
        return peak - half, peak + half


__all__ = [
    "MERGE_DIP", "PEAK_FLOOR", "FILLING_WAVES", "ActiveAtria", "atrial_activation",
    "atrial_pressure", "filling_waves",
]  # fmt: skip
