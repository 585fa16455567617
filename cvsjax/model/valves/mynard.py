"""Mynard's valve law (Mynard, Davidson, Penny & Smolich 2012; docs/model.md section 11.8):
an opening state zeta in [0, 1] that opens and closes at rates proportional to the pressure
drop, an effective area between the regurgitant and stenotic limits, and Bernoulli flow
with inertance.

    dzeta/dt = (1 - zeta) K_vo (dP - dP_open)    while dP > dP_open
             = zeta K_vc (dP - dP_close)         while dP < dP_close
    A_eff    = (M_rg + (M_st - M_rg) zeta) A_ann
    dP       = B Q|Q| + L dQ/dt,   B = rho / (2 A_eff^2),   L = rho l_eff / A_eff

Pressures in mmHg (K_vo, K_vc in 1/(mmHg s)), areas in cm^2, l_eff in cm, rho the model's
blood density [kg/m^3]; B and L are taken to mmHg s^2/ml^2 and mmHg s^2/ml. The rates are
continuous in dP, so the exact law has no events (its only mode is "on"); the smooth law
replaces max(dP - dP_open, 0) and min(dP - dP_close, 0) by `positive_part` of the pressure
width. The chambers see Q, backflow included.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..options import VALVE_OPTIONS
from ..smoothing import positive_part
from ._law import PA_PER_MMHG, ValveLaw, regularised_area, require_order

DYN_PER_CM2_PER_MMHG = 10.0 * PA_PER_MMHG
"""1 mmHg in dyn/cm^2 (1333.22)."""
ZETA_SLACK = 1e-4
"""How far outside [0, 1] zeta may be integrated before its beat counts as nonphysical:
zeta decays towards 0 when closing and towards 1 when opening, and an integrator's step
may pass either by an error of the order of its tolerance (ten times the loosest the tools
use, the cohorts' 1e-5)."""
CLOSED_FRACTION = 1e-3
"""A Mynard valve counts as closed (valve timings, metrics) once zeta is below this."""
FIELDS = ("K_vo", "K_vc", "dP_open", "dP_close", "M_st", "M_rg", "A_ann", "l_eff")
DEFAULTS = {
    # valve: K_vo, K_vc [cm^2/(dyn s), Mynard's units], A_ann [cm^2], l_eff [cm]
    "mt": (0.03, 0.04, 7.7, 0.8),
    "av": (0.012, 0.012, 6.8, 1.5),
    "tc": (0.03, 0.04, 8.0, 0.8),
    "pv": (0.02, 0.02, 7.1, 1.5),
}
"""Healthy valves (docs/model.md 11.8): the rate coefficients and annulus areas as the public
implementations of Mynard 2012 use them; l_eff chosen so that L at the full annulus is
Smith's inertance of the valve within 45 %."""


def mynard_name(field: str, valve: str) -> str:
    """Flat name of Mynard parameter `field` of `valve`: `K_vo_mt`, `A_ann_av`, ..."""
    return f"{field}_{valve}"


def _values(params, valve):
    return {f: getattr(params, mynard_name(f, valve)) for f in FIELDS}


def effective_area(zeta, p):
    """A_eff = (M_rg + (M_st - M_rg) zeta) A_ann [cm^2] (`p`: the valve's values)."""
    return (p["M_rg"] + (p["M_st"] - p["M_rg"]) * zeta) * p["A_ann"]


def opening_rate(dp, zeta, p, law, smoothing):
    """dzeta/dt [1/s] at drop `dp` [mmHg]."""
    if law == "exact":
        opening = jnp.maximum(dp - p["dP_open"], 0.0)
        closing = jnp.minimum(dp - p["dP_close"], 0.0)
    else:
        opening = positive_part(dp - p["dP_open"], smoothing.pressure)
        closing = -positive_part(p["dP_close"] - dp, smoothing.pressure)
    return (1.0 - zeta) * p["K_vo"] * opening + zeta * p["K_vc"] * closing


def bernoulli_flow_rate(dp, q, area, params, l_eff):
    """dQ/dt = (dP - B Q|Q|) / L [ml/s^2], B = rho / (2 A^2), L = rho l_eff / A, `area` the
    regularised effective area [cm^2]."""
    rho = 1e-3 * params.rho  # g/cm^3
    b = rho / (2.0 * area**2) / DYN_PER_CM2_PER_MMHG
    ell = rho * l_eff / area / DYN_PER_CM2_PER_MMHG
    return (dp - b * q * jnp.abs(q)) / ell


class MynardValve(ValveLaw):
    """Mynard's law on valve v (module docstring): state zeta_v, effective area A_v (a
    derived signal), Bernoulli flow with inertance, backflow seen by the chambers."""

    name = "mynard"
    description = "Mynard law (opening state)"
    native_code = 2
    moving_area = True
    backflow = True
    switches = False

    @staticmethod
    def parameter_rows(valve):
        what = VALVE_OPTIONS[valve]
        n = {f: mynard_name(f, valve) for f in FIELDS}
        return {
            n["K_vo"]: ("1/(mmHg s)", 0.0, False, f"{what} Mynard opening rate coefficient"),
            n["K_vc"]: ("1/(mmHg s)", 0.0, False, f"{what} Mynard closing rate coefficient"),
            n["dP_open"]: ("mmHg", -np.inf, True, f"{what} Mynard opening pressure drop"),
            n["dP_close"]: ("mmHg", -np.inf, True, f"{what} Mynard closing pressure drop"),
            n["M_st"]: ("-", 0.0, False, f"{what} Mynard open area / annulus (1; stenosis < 1)"),
            n["M_rg"]: ("-", 0.0, True, f"{what} Mynard closed area / annulus (regurgitation)"),
            n["A_ann"]: ("cm^2", 0.0, False, f"{what} annulus area"),
            n["l_eff"]: ("cm", 0.0, False, f"{what} Mynard effective length"),
        }

    @staticmethod
    def defaults(valve):
        k_vo, k_vc, a_ann, l_eff = DEFAULTS[valve]
        values = {"K_vo": k_vo * DYN_PER_CM2_PER_MMHG, "K_vc": k_vc * DYN_PER_CM2_PER_MMHG,
                  "dP_open": 0.0, "dP_close": 0.0, "M_st": 1.0, "M_rg": 0.0, "A_ann": a_ann,
                  "l_eff": l_eff}  # fmt: skip
        return {mynard_name(f, valve): x for f, x in values.items()}

    @staticmethod
    def check(valve, params):
        """M_rg < M_st and dP_close <= dP_open."""
        n = {f: mynard_name(f, valve) for f in FIELDS}
        require_order(params, n["M_rg"], n["M_st"])
        require_order(params, n["dP_close"], n["dP_open"], strict=False)

    @staticmethod
    def extra_states(valve):
        return (f"zeta_{valve}",)

    @staticmethod
    def start(valve, params):
        """Closed: zeta = 0."""
        return {f"zeta_{valve}": 0.0}

    @staticmethod
    def signals(valve):
        return {f"zeta_{valve}": "-", f"A_{valve}": "cm^2"}

    @staticmethod
    def derived_signals(valve, s, params):
        """A_v: the effective area [cm^2]."""
        return {f"A_{valve}": effective_area(s[f"zeta_{valve}"], _values(params, valve))}

    @staticmethod
    def derivatives(valve, dp, s, vp, params, law, smoothing, mode):
        p = _values(params, valve)
        q, zeta = s[f"Q_{valve}"], s[f"zeta_{valve}"]
        area = regularised_area(effective_area(zeta, p), params)
        rates = {
            f"Q_{valve}": bernoulli_flow_rate(dp, q, area, params, p["l_eff"]),
            f"zeta_{valve}": opening_rate(dp, zeta, p, law, smoothing),
        }
        return rates, q

    @staticmethod
    def mode(valve, dp, s, vp):
        """One mode (the rates are continuous in dP)."""
        return jnp.ones_like(dp, dtype=bool)

    @staticmethod
    def event(valve, dp, s, vp, mode, params):
        """Never switches."""
        return jnp.ones_like(dp)

    @staticmethod
    def switch(valve, y, idx, vp, mode, switching, params):
        return y, mode

    @staticmethod
    def jacobian_rows(valve, drop):
        q, zeta = f"Q_{valve}", f"zeta_{valve}"
        return {q: [q, *drop, zeta], zeta: [zeta, *drop]}

    @staticmethod
    def closed_distance(valve, traces, params, tolerances):
        """A_v minus (its closed area + `CLOSED_FRACTION` of its travel), both laws alike:
        a closing valve's zeta decays exponentially and never reaches 0, so a closure set
        by an integrator's tolerance would move with the tolerance."""
        closed, full = MynardValve.area_range(valve, params)
        return traces[f"A_{valve}"] - (closed + CLOSED_FRACTION * (full - closed))

    @staticmethod
    def area(valve, traces, params):
        return np.asarray(traces[f"A_{valve}"])

    @staticmethod
    def area_range(valve, params):
        """(M_rg A_ann, M_st A_ann) [cm^2]."""
        p = {f: float(np.asarray(v)) for f, v in _values(params, valve).items()}
        return p["M_rg"] * p["A_ann"], p["M_st"] * p["A_ann"]

    @staticmethod
    def range_signals(valve):
        return (f"zeta_{valve}",)

    @staticmethod
    def physical_ranges(valve, params):
        """zeta within [0, 1], give or take `ZETA_SLACK`."""
        return [(f"zeta_{valve}", -ZETA_SLACK, 1.0 + ZETA_SLACK, "fully open + slack")]

    @staticmethod
    def metric_signals(valve):
        return (f"A_{valve}",)


__all__ = [
    "DYN_PER_CM2_PER_MMHG", "ZETA_SLACK", "CLOSED_FRACTION", "FIELDS", "DEFAULTS",
    "mynard_name", "effective_area", "opening_rate", "bernoulli_flow_rate", "MynardValve",
]  # fmt: skip
