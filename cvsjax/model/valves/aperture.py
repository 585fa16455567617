"""Paeme's aperture law: the valve's area a forced, damped oscillator (docs/model.md
sections 7 and 11.3)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..options import APERTURE_PARAMETERS, VALVE_OPTIONS, valve_parameter
from ..smoothing import or_gate, positive_part, step
from ._law import (
    CM2_TO_M2,
    PA_PER_MMHG,
    SI_PER_MMHG_S_PER_ML,
    ValveLaw,
    ValveParameters,
    regularised_area,
    require_order,
    valve_parameters,
)


def aperture_resistance_inertance(area, vp: ValveParameters, params, valve: str = "mt"):
    """R(A) [mmHg s/ml] and L(A) [mmHg s^2/ml] of an aperture valve (docs/model.md section
    7.4): form `scaled`, R = R0 (Amax / (A + eps))^2, L = L0 Amax / (A + eps); the
    `poiseuille` form of `params.rl_form` applies to the mitral only."""
    a = regularised_area(area, params)
    if params.rl_form == "scaled" or valve != "mt":
        return vp.R * (vp.Amax / a) ** 2, vp.L * vp.Amax / a
    a_si = a * CM2_TO_M2
    r = 8.0 * jnp.pi * params.mu * params.l_mt / a_si**2 / SI_PER_MMHG_S_PER_ML
    ell = params.rho * params.l_mt / a_si / SI_PER_MMHG_S_PER_ML
    return r, ell


def mitral_resistance_inertance(area, params):
    """`aperture_resistance_inertance` of the mitral valve."""
    return aperture_resistance_inertance(area, valve_parameters(params, "mt"), params)


def aperture_gate_smooth(dp, area, vp: ValveParameters, smoothing):
    """Smooth H(dP > 0 or A > dc), the A step centred `offset` widths above dc."""
    centre = vp.dc + smoothing.offset * smoothing.area
    return or_gate(step(dp, smoothing.pressure), step(area - centre, smoothing.area))


def aperture_acceleration(dp, area, d_area, vp: ValveParameters):
    """omega^2 (Amax - A) Ks dP_Pa - 2 D omega dA - omega^2 A [cm^2/s^2]."""
    w2 = vp.omega**2
    return (
        w2 * (vp.Amax - area) * vp.Ks * dp * PA_PER_MMHG
        - 2.0 * vp.D * vp.omega * d_area
        - w2 * area
    )


def aperture_stop_smooth(area, d_area, vp: ValveParameters, smoothing):
    """Smooth stop at Amax [cm^2/s^2]: a deceleration v^2 / w, v = max(dA, 0), w the area
    step's width, switched on by a step centred `offset` widths below Amax: an opening
    aperture loses its velocity within a few widths of Amax (exact as w -> 0)."""
    w = smoothing.area
    near = step(area - (vp.Amax - smoothing.offset * w), w)
    return near * positive_part(d_area, 1e-2 * smoothing.flow) ** 2 / w


AREA_EVENT_SCALE = 100.0
"""mmHg per cm^2 when the aperture's area and pressure conditions are compared."""


class ApertureValve(ValveLaw):
    """Paeme's law on valve v: the aperture A_v a forced, damped oscillator, frozen at dc
    while dP <= 0 and A <= dc (reset A = dc, dA = 0), R and L of the area, the flow not
    gated (backflow allowed; docs/model.md sections 7 and 11.3). With `aperture_stop =
    "amax"` the leaflets stop at Amax: an opening aperture that reaches it loses its
    velocity (reset dA = 0; the oscillator's restoring force then moves it back), smoothly
    a relaxation of the outward velocity above Amax (docs/model.md 11.5)."""

    name = "aperture"
    description = "aperture law (dynamic)"
    native_code = 1
    moving_area = True
    backflow = True

    @staticmethod
    def parameter_rows(valve):
        """Ks, Amax, omega, D, dc of `valve` (the mitral's without suffix: section 8)."""
        what = VALVE_OPTIONS[valve]
        name = {n: valve_parameter(n, valve) for n in APERTURE_PARAMETERS}
        gain, freq, damping = (("mitral static gain", "mitral eigenfrequency",
                                "mitral damping ratio") if valve == "mt" else
                               (f"{what} aperture static gain", f"{what} aperture eigenfrequency",
                                f"{what} aperture damping ratio"))  # fmt: skip
        return {
            name["Ks"]: ("1/Pa", 0.0, True, gain),
            name["Amax"]: ("cm^2", 0.0, False, f"maximal {what} area"),
            name["omega"]: ("rad/s", 0.0, False, freq),
            name["D"]: ("-", 0.0, True, damping),
            name["dc"]: ("cm^2", 0.0, True, f"{what} closure defect (must be < {name['Amax']})"),
        }

    @staticmethod
    def defaults(valve):
        """The mitral's: the paper's healthy values (section 8). The others calibrated to
        section 11.4 (docs/calibration.md): the semilunar valves a faster, lower-gain
        leaflet than the mitral's (aortic: rapid opening 25 ms, closing 37 ms, 1.8 %
        closing backflow; the pulmonary twice the gain for its lower gradients); the
        tricuspid, the other atrioventricular valve, the mitral's values (Paeme 2011)."""
        ks, amax, omega = {"mt": (0.05, 1.1, 30.0), "av": (0.005, 3.0, 150.0),
                           "tc": (0.05, 5.0, 30.0), "pv": (0.01, 3.0, 150.0)}[valve]  # fmt: skip
        values = {"Ks": ks, "Amax": amax, "omega": omega, "D": 10.0, "dc": 0.0}
        return {valve_parameter(n, valve): x for n, x in values.items()}

    @staticmethod
    def check(valve, params):
        """0 <= dc < Amax."""
        dc, amax = (valve_parameter(n, valve) for n in ("dc", "Amax"))
        require_order(params, dc, amax, unit="cm^2")

    @staticmethod
    def start(valve, params):
        """Frozen at its closure defect: A = dc, dA = 0."""
        return {f"A_{valve}": getattr(params, valve_parameter("dc", valve)), f"dA_{valve}": 0.0}

    @staticmethod
    def signals(valve):
        return {f"A_{valve}": "cm^2", f"dA_{valve}": "cm^2/s"}

    @staticmethod
    def closed_distance(valve, traces, params, tolerances):
        """A_v minus (dc + the area tolerance): the aperture frozen at its closure defect."""
        dc = float(getattr(params, valve_parameter("dc", valve)))
        return traces[f"A_{valve}"] - (dc + tolerances[1])

    @staticmethod
    def area(valve, traces, params):
        return np.asarray(traces[f"A_{valve}"])

    @staticmethod
    def area_range(valve, params):
        """(dc, Amax) [cm^2]."""
        return tuple(float(np.asarray(getattr(params, valve_parameter(n, valve))))
                     for n in ("dc", "Amax"))  # fmt: skip

    @staticmethod
    def range_signals(valve):
        return (f"A_{valve}",)

    @staticmethod
    def physical_ranges(valve, params):
        """The area within [0, Amax_v] [cm^2]."""
        return [(f"A_{valve}", 0.0, getattr(params, valve_parameter("Amax", valve)), "Amax")]

    @staticmethod
    def metric_signals(valve):
        return (f"A_{valve}",)

    @staticmethod
    def extra_states(valve):
        return (f"A_{valve}", f"dA_{valve}")

    @staticmethod
    def derivatives(valve, dp, s, vp, params, law, smoothing, mode):
        q, area, d_area = s[f"Q_{valve}"], s[f"A_{valve}"], s[f"dA_{valve}"]
        accel = aperture_acceleration(dp, area, d_area, vp)
        if law == "exact":
            gate = mode
            dd_area = gate * accel
        else:
            gate = aperture_gate_smooth(dp, area, vp, smoothing)
            dd_area = gate * accel - (1.0 - gate) * d_area / smoothing.relax
            if params.aperture_stop == "amax":
                dd_area = dd_area - aperture_stop_smooth(area, d_area, vp, smoothing)
        da = gate * d_area
        r, ell = aperture_resistance_inertance(area, vp, params, valve)
        dq = (dp - r * q) / ell + q * da / regularised_area(area, params)
        return {f"Q_{valve}": dq, f"A_{valve}": da, f"dA_{valve}": dd_area}, q

    @staticmethod
    def mode(valve, dp, s, vp):
        """Exact law: moving (True) when dP > 0 or A > dc."""
        return (dp > 0) | (s[f"A_{valve}"] > vp.dc)

    @staticmethod
    def event(valve, dp, s, vp, mode, params):
        area = s[f"A_{valve}"]
        moving = jnp.maximum(dp, AREA_EVENT_SCALE * (area - vp.dc))
        if params.aperture_stop == "amax":  # and the stop, reached while opening
            opening = s[f"dA_{valve}"] > 0
            moving = jnp.minimum(
                moving, jnp.where(opening, AREA_EVENT_SCALE * (vp.Amax - area), 1.0)
            )
        return jnp.where(mode > 0.5, moving, -dp)

    @staticmethod
    def switch(valve, y, idx, vp, mode, switching, params):
        """A freezing aperture: A = dc, dA = 0; one at its stop (`aperture_stop`): A = Amax,
        dA = 0, still moving; a frozen one starts to move."""
        ia, ida = idx[f"A_{valve}"], idx[f"dA_{valve}"]
        moving = mode > 0.5
        stop = jnp.zeros_like(switching)
        if params.aperture_stop == "amax":
            stop = moving & (y[ida] > 0) & (y[ia] > 0.5 * (vp.dc + vp.Amax))
        freezing = switching & moving & ~stop
        stopping = switching & stop
        y = y.at[ia].set(jnp.where(freezing, vp.dc, jnp.where(stopping, vp.Amax, y[ia])))
        y = y.at[ida].set(jnp.where(freezing | stopping, 0.0, y[ida]))
        return y, jnp.where(switching & ~stop, 1.0 - mode, mode)

    @staticmethod
    def jacobian_rows(valve, drop):
        a, da = f"A_{valve}", f"dA_{valve}"
        return {f"Q_{valve}": [f"Q_{valve}", *drop, a, da], a: [a, da, *drop], da: [a, da, *drop]}


__all__ = [
    "aperture_resistance_inertance", "mitral_resistance_inertance", "aperture_gate_smooth",
    "aperture_acceleration", "aperture_stop_smooth", "AREA_EVENT_SCALE", "ApertureValve",
]  # fmt: skip
