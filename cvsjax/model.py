"""The closed loop: state layout, signals, vector field and the exact law's events."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import valves
from .heart import driver, ventricles
from .smoothing import Smoothing

STATE_NAMES = (
    "V_pu", "Q_mt", "V_lv", "Q_av", "V_ao", "V_vc",
    "Q_tc", "V_rv", "Q_pv", "V_pa", "A_mt", "dA_mt",
)  # fmt: skip
N_STATES = len(STATE_NAMES)
IDX = {n: i for i, n in enumerate(STATE_NAMES)}
VOLUMES = ("V_pu", "V_lv", "V_ao", "V_vc", "V_rv", "V_pa")
VOLUME_IDX = tuple(IDX[n] for n in VOLUMES)
VALVES = ("mt", "av", "tc", "pv")
"""Valve order of the exact law's modes and events."""

_ELIMINATED = IDX["V_pu"]
_KEEP = tuple(i for i in range(N_STATES) if i != _ELIMINATED)
_OTHER_VOLUMES = tuple(_KEEP.index(i) for i in VOLUME_IDX if i != _ELIMINATED)


def reduce_state(y: Float[Array, "... 12"]) -> Float[Array, "... 11"]:
    """The 11 coordinates left free by the volume constraint: the state without V_pu."""
    return y[..., jnp.array(_KEEP)]


def full_state(z: Float[Array, "... 11"], v_total) -> Float[Array, "... 12"]:
    """The 12-state from reduced `z`, with V_pu = V_total - the other five volumes [ml]."""
    v_pu = v_total - jnp.sum(z[..., jnp.array(_OTHER_VOLUMES)], axis=-1)
    return jnp.insert(z, _ELIMINATED, v_pu, axis=-1)


SIGNAL_UNITS = {
    "P_lv": "mmHg", "P_rv": "mmHg", "P_ao": "mmHg", "P_vc": "mmHg", "P_pa": "mmHg",
    "P_pu": "mmHg", "P_peri": "mmHg",
    "V_lv": "ml", "V_rv": "ml", "V_ao": "ml", "V_vc": "ml", "V_pa": "ml", "V_pu": "ml",
    "V_spt": "ml",
    "Q_mt": "ml/s", "Q_av": "ml/s", "Q_tc": "ml/s", "Q_pv": "ml/s", "Q_sys": "ml/s",
    "Q_pul": "ml/s",
    "A_mt": "cm^2", "dA_mt": "cm^2/s", "v_mt": "cm/s", "e": "-",
}  # fmt: skip
SIGNAL_NAMES = tuple(SIGNAL_UNITS)


def signals(tau, y: Float[Array, "... 12"], params) -> dict[str, Float[Array, "..."]]:
    """Every signal of docs/model.md section 1 at beat time `tau` [s] and state `y` (12,)."""
    s = {n: y[..., i] for n, i in IDX.items()}
    e = driver(tau, params)
    p_lv, p_rv, v_spt, p_peri = ventricles(s["V_lv"], s["V_rv"], e, params)
    p_ao = params.E_ao * s["V_ao"]
    p_vc = params.E_vc * s["V_vc"]
    p_pa = params.E_pa * s["V_pa"] + params.P_th
    p_pu = params.E_pu * s["V_pu"] + params.P_th
    s.update(
        e=e, P_lv=p_lv, P_rv=p_rv, V_spt=v_spt, P_peri=p_peri, P_ao=p_ao, P_vc=p_vc,
        P_pa=p_pa, P_pu=p_pu,
        Q_sys=(p_ao - p_vc) / params.R_sys, Q_pul=(p_pa - p_pu) / params.R_pul,
        v_mt=s["Q_mt"] / valves.regularised_area(s["A_mt"], params),
    )  # fmt: skip
    return s


def signals_on_grid(
    params, ts: Float[Array, " n"], trace: Float[Array, "n 12"]
) -> dict[str, Float[Array, " n"]]:
    """`signals` of a saved beat: times `ts` (n,) [s], states `trace` (n, 12) -> name -> (n,)."""
    return jax.vmap(lambda t, y: signals(t, y, params))(ts, trace)


def pressure_drops(s):
    """dP = P_up - P_down of each valve, in `VALVES` order [mmHg]."""
    return (
        s["P_pu"] - s["P_lv"], s["P_lv"] - s["P_ao"],
        s["P_vc"] - s["P_rv"], s["P_rv"] - s["P_pa"],
    )  # fmt: skip


def vector_field(
    tau, y: Float[Array, "12"], params, law: str, smoothing: Smoothing, modes=None
) -> Float[Array, "12"]:
    """dy/dt of the closed loop (12,).

    **Arguments:**
    - `tau`: time within the beat [s]; `y`: state in `STATE_NAMES` order.
    - `law`: "exact" (gates are the 0/1 `modes`, one per valve in `VALVES` order; for the
      aperture mitral the mode is 1 while the aperture moves) or "smooth" (gates from the
      surrogates of `smoothing`; `modes` unused).
    """
    s = signals(tau, y, params)
    drops = pressure_drops(s)
    flows = [s["Q_mt"], s["Q_av"], s["Q_tc"], s["Q_pv"]]
    rs = [params.R_mt, params.R_av, params.R_tc, params.R_pv]
    ls = [params.L_mt, params.L_av, params.L_tc, params.L_pv]
    dq, seen = [], []
    for k in range(4):
        if k == 0 and params.mitral == "aperture":
            dq.append(None)
            seen.append(flows[0])  # backflow allowed, not gated
            continue
        if law == "exact":
            gate = modes[k]
        else:
            gate = valves.smith_gate_smooth(drops[k], flows[k], smoothing)
        dq.append(valves.smith_flow_rate(drops[k], flows[k], rs[k], ls[k], gate))
        seen.append(valves.smith_flow_seen(flows[k], law, smoothing))

    zero = jnp.zeros_like(s["A_mt"])
    if params.mitral == "aperture":
        area, d_area, dp = s["A_mt"], s["dA_mt"], drops[0]
        accel = valves.aperture_acceleration(dp, area, d_area, params)
        if law == "exact":
            gate = modes[0]
            dd_area = gate * accel
        else:
            gate = valves.aperture_gate_smooth(dp, area, params, smoothing)
            dd_area = gate * accel - (1.0 - gate) * d_area / smoothing.relax
        da = gate * d_area
        r, ell = valves.mitral_resistance_inertance(area, params)
        dq[0] = (dp - r * flows[0]) / ell + flows[0] * da / valves.regularised_area(area, params)
    else:
        da, dd_area = zero, zero

    q_mt, q_av, q_tc, q_pv = seen
    d = {
        "V_pu": s["Q_pul"] - q_mt,
        "Q_mt": dq[0],
        "V_lv": q_mt - q_av,
        "Q_av": dq[1],
        "V_ao": q_av - s["Q_sys"],
        "V_vc": s["Q_sys"] - q_tc,
        "Q_tc": dq[2],
        "V_rv": q_tc - q_pv,
        "Q_pv": dq[3],
        "V_pa": q_pv - s["Q_pul"],
        "A_mt": da,
        "dA_mt": dd_area,
    }
    return jnp.stack([d[n] for n in STATE_NAMES], axis=-1)


def _jacobian_pattern():
    """Which entries of [df/dt, df/dy] of `vector_field` can be nonzero (12, 13), from the
    equations: a pressure depends on its chamber's volume (both ventricles' on V_lv, V_rv
    and, through the driver, t); a volume's rate on its valves' flows and the
    resistances' pressures; a valve's flow rate on its pressure drop and flow (the
    mitral's also on A_mt, dA_mt); the aperture on the mitral pressure drop, A_mt, dA_mt.
    Checked against the dense Jacobian (tests/test_equations.py)."""
    pressure = {"P_pu": ["V_pu"], "P_lv": ["t", "V_lv", "V_rv"], "P_rv": ["t", "V_lv", "V_rv"],
                "P_ao": ["V_ao"], "P_vc": ["V_vc"], "P_pa": ["V_pa"]}  # fmt: skip
    drop = {"mt": ("P_pu", "P_lv"), "av": ("P_lv", "P_ao"), "tc": ("P_vc", "P_rv"),
            "pv": ("P_rv", "P_pa")}  # fmt: skip
    of = lambda *ps: [v for p in ps for v in pressure[p]]  # noqa: E731
    rows = {
        "V_pu": ["Q_mt", *of("P_pa", "P_pu")],
        "V_lv": ["Q_mt", "Q_av"],
        "V_ao": ["Q_av", *of("P_ao", "P_vc")],
        "V_vc": ["Q_tc", *of("P_ao", "P_vc")],
        "V_rv": ["Q_tc", "Q_pv"],
        "V_pa": ["Q_pv", *of("P_pa", "P_pu")],
        "A_mt": ["A_mt", "dA_mt", *of(*drop["mt"])],
        "dA_mt": ["A_mt", "dA_mt", *of(*drop["mt"])],
    }
    for v in VALVES:
        rows[f"Q_{v}"] = [f"Q_{v}", *of(*drop[v])]
    rows["Q_mt"] += ["A_mt", "dA_mt"]
    columns = ("t", *STATE_NAMES)
    pattern = np.zeros((len(STATE_NAMES), len(columns)), bool)
    for name, deps in rows.items():
        pattern[IDX[name], [columns.index(d) for d in deps]] = True
    return pattern


JACOBIAN_PATTERN = _jacobian_pattern()


# ---- the exact law: modes and events --------------------------------------------------

AREA_EVENT_SCALE = 100.0
"""mmHg per cm^2 when the aperture's area and pressure conditions are compared."""


def modes_from_state(tau, y, params):
    """The exact law's valve modes implied by a state: open (1) / closed (0) per valve.

    Smith valves are open when dP > 0 or Q > 0; the aperture moves when dP > 0 or A > dc.
    """
    s = signals(tau, y, params)
    drops = pressure_drops(s)
    flows = (s["Q_mt"], s["Q_av"], s["Q_tc"], s["Q_pv"])
    m = [((dp > 0) | (q > 0)) for dp, q in zip(drops, flows)]
    if params.mitral == "aperture":
        m[0] = (drops[0] > 0) | (s["A_mt"] > params.dc)
    return jnp.stack(m).astype(jnp.float64)


def event_conditions(tau, y, params, modes):
    """Per valve, a value > 0 while the valve keeps its mode and <= 0 when it switches."""
    s = signals(tau, y, params)
    drops = pressure_drops(s)
    flows = (s["Q_mt"], s["Q_av"], s["Q_tc"], s["Q_pv"])
    c = [jnp.where(m > 0.5, q, -dp) for m, q, dp in zip(modes, flows, drops)]
    if params.mitral == "aperture":
        moving = jnp.maximum(drops[0], AREA_EVENT_SCALE * (s["A_mt"] - params.dc))
        c[0] = jnp.where(modes[0] > 0.5, moving, -drops[0])
    return jnp.stack(c)


def apply_switches(y, modes, switch, params):
    """Flip the modes where `switch`; a closing Smith valve sets Q to 0, a freezing
    aperture sets A = dc and dA = 0 (docs/model.md section 7)."""
    closing = switch & (modes > 0.5)
    flow_idx = [IDX["Q_mt"], IDX["Q_av"], IDX["Q_tc"], IDX["Q_pv"]]
    for k, i in enumerate(flow_idx):
        if k == 0 and params.mitral == "aperture":
            y = y.at[IDX["A_mt"]].set(jnp.where(closing[0], params.dc, y[IDX["A_mt"]]))
            y = y.at[IDX["dA_mt"]].set(jnp.where(closing[0], 0.0, y[IDX["dA_mt"]]))
        else:
            y = y.at[i].set(jnp.where(closing[k], 0.0, y[i]))
    return y, jnp.where(switch, 1.0 - modes, modes)
