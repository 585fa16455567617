"""The closed loop: signals, vector field and the exact law's events of any configuration
(its state layout: `cvsjax.model.layout`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import valves
from .chambers import CHAMBER_GROUP_TYPES, NoAtria
from .heart import driver, ventricles
from .layout import Layout, layout_of
from .options import VALVES
from .smoothing import Smoothing

_PAPER = Layout(NoAtria.name, ("aperture", "heaviside", "heaviside", "heaviside"))
STATE_NAMES = _PAPER.names
"""The 12 states of the paper's configurations (docs/model.md section 2); any configuration's
are `layout_of(params).names` (the first 10 and, with an aperture mitral, all 12 of these in
this order; active atria and the other valves' laws append theirs)."""
N_STATES = len(STATE_NAMES)
IDX = {n: i for i, n in enumerate(STATE_NAMES)}
"""Index of each of the paper's states: the same in every configuration with an aperture
mitral."""
VOLUME_IDX = _PAPER.volume_idx


SIGNAL_UNITS = {
    "P_lv": "mmHg", "P_rv": "mmHg", "P_ao": "mmHg", "P_vc": "mmHg", "P_pa": "mmHg",
    "P_pu": "mmHg", "P_peri": "mmHg",
    "V_lv": "ml", "V_rv": "ml", "V_ao": "ml", "V_vc": "ml", "V_pa": "ml", "V_pu": "ml",
    "V_spt": "ml",
    "Q_mt": "ml/s", "Q_av": "ml/s", "Q_tc": "ml/s", "Q_pv": "ml/s", "Q_sys": "ml/s",
    "Q_pul": "ml/s",
    "A_mt": "cm^2", "dA_mt": "cm^2/s", "v_mt": "cm/s", "e": "-",
    # the chamber groups' signals (active atria: section 11.2)
    **{n: u for group in CHAMBER_GROUP_TYPES.values() for n, u in group.signal_units.items()},
    # the valve laws' own signals (the aperture's on the other valves: section 11.3)
    **{n: u for law in valves.VALVE_MODEL_TYPES.values() for v in VALVES
       for n, u in law.signals(v).items()},
}  # fmt: skip
"""Every signal of any configuration and its unit."""
SIGNAL_NAMES = tuple(SIGNAL_UNITS)[: tuple(SIGNAL_UNITS).index("e") + 1]
"""The signals of the paper's configurations (docs/model.md section 1)."""


MITRAL_AREA_SIGNALS = ("A_mt", "dA_mt")
"""The mitral's area [cm^2] and its rate [cm^2/s]: the aperture's states, Mynard's effective
area; 0 where the mitral's law has no area (Smith's)."""


def signal_names(params) -> tuple[str, ...]:
    """The signals of `params`' configuration: `SIGNAL_NAMES`, then its chamber group's
    (`ChamberGroup.signal_units`), then each valve law's own (`ValveLaw.signals`: the other
    aperture valves' areas)."""
    extra = tuple(layout_of(params).group.signal_units)
    own = (n for v in VALVES for n in valves.law_of(params, v).signals(v))
    return SIGNAL_NAMES + extra + tuple(dict.fromkeys(n for n in own if n not in SIGNAL_NAMES))


def signals(tau, y: Float[Array, "... n"], params) -> dict[str, Float[Array, "..."]]:
    """Every signal of docs/model.md sections 1 and 11 at beat time `tau` [s] and state `y`."""
    lay = layout_of(params)
    s = {n: y[..., i] for n, i in lay.idx.items()}
    e = driver(tau, params, lay.group.periodic_driver)
    p_lv, p_rv, v_spt, p_peri = ventricles(s["V_lv"], s["V_rv"], e, params)
    p_ao = params.E_ao * s["V_ao"]
    p_vc = params.E_vc * s["V_vc"]
    p_pa = params.E_pa * s["V_pa"] + params.P_th
    p_pu = params.E_pu * s["V_pu"] + params.P_th
    s.update(
        e=e, P_lv=p_lv, P_rv=p_rv, V_spt=v_spt, P_peri=p_peri, P_ao=p_ao, P_vc=p_vc,
        P_pa=p_pa, P_pu=p_pu,
    )  # fmt: skip
    s.update(lay.group.signals(tau, s, params))
    for r in lay.resistances:
        s[r.name] = (s[f"P_{r.up}"] - s[f"P_{r.down}"]) / getattr(params, r.resistance)
    for v in VALVES:
        s.update(valves.law_of(params, v).derived_signals(v, s, params))
    for name in MITRAL_AREA_SIGNALS:  # section 1's, in every configuration
        s.setdefault(name, jnp.zeros_like(s["V_lv"]))
    s["v_mt"] = s["Q_mt"] / valves.regularised_area(s["A_mt"], params)
    return s


def signals_on_grid(
    params, ts: Float[Array, " n"], trace: Float[Array, "n m"]
) -> dict[str, Float[Array, " n"]]:
    """`signals` of a saved beat: times `ts` (n,) [s], states `trace` (n, m) in the layout's
    order -> name -> (n,)."""
    return jax.vmap(lambda t, y: signals(t, y, params))(ts, trace)


def pressure_drops(s, params):
    """dP = P_up - P_down of each valve, in `VALVES` order [mmHg]."""
    ends = layout_of(params).valve_connection
    return tuple(s[f"P_{ends[v].up}"] - s[f"P_{ends[v].down}"] for v in VALVES)


def _valve_models(params):
    return [valves.law_of(params, v) for v in VALVES]


def vector_field(
    tau, y: Float[Array, " n"], params, law: str, smoothing: Smoothing, modes=None
) -> Float[Array, " n"]:
    """dy/dt of the closed loop, in `layout_of(params).names` order.

    **Arguments:**
    - `tau`: time within the beat [s]; `y`: the state.
    - `law`: "exact" (gates are the 0/1 `modes`, one per valve in `VALVES` order; for an
      aperture valve the mode is 1 while the aperture moves) or "smooth" (gates from the
      surrogates of `smoothing`; `modes` unused).
    """
    lay = layout_of(params)
    s = signals(tau, y, params)
    drops = pressure_drops(s, params)
    d, seen = {}, {}
    for k, (v, model) in enumerate(zip(VALVES, _valve_models(params))):
        mode = None if modes is None else modes[k]
        rates, seen[v] = model.derivatives(
            v, drops[k], s, valves.valve_parameters(params, v), params, law, smoothing, mode
        )
        d.update(rates)
    flow = {c.name: seen[c.valve] if c.valve else s[c.name] for c in lay.connections}
    for chamber in lay.chambers:
        inflow = [flow[c.name] for c in lay.connections if c.down == chamber]
        outflow = [flow[c.name] for c in lay.connections if c.up == chamber]
        d[f"V_{chamber}"] = sum(inflow[1:], inflow[0]) - sum(outflow[1:], outflow[0])
    return jnp.stack([d[n] for n in lay.names], axis=-1)


# ---- the exact law: modes and events --------------------------------------------------


def modes_from_state(tau, y, params):
    """The exact law's valve modes implied by a state: open (1) / closed (0) per valve.

    Smith valves are open when dP > 0 or Q > 0; an aperture moves when dP > 0 or A > dc.
    """
    s = signals(tau, y, params)
    drops = pressure_drops(s, params)
    m = [model.mode(v, dp, s, valves.valve_parameters(params, v))
         for v, dp, model in zip(VALVES, drops, _valve_models(params))]  # fmt: skip
    return jnp.stack(m).astype(jnp.float64)


def event_conditions(tau, y, params, modes):
    """Per valve, a value > 0 while the valve keeps its mode and <= 0 when it switches."""
    s = signals(tau, y, params)
    drops = pressure_drops(s, params)
    c = [model.event(v, dp, s, valves.valve_parameters(params, v), m, params)
         for v, dp, model, m in zip(VALVES, drops, _valve_models(params), modes)]  # fmt: skip
    return jnp.stack(c)


def apply_switches(y, modes, switch, params):
    """The state and modes after the events of the valves where `switch`: a closing Smith
    valve sets Q to 0, a freezing aperture sets A = dc and dA = 0 (docs/model.md section
    7), each as its valve model's `switch` says."""
    idx = layout_of(params).idx
    new = []
    for k, (v, model) in enumerate(zip(VALVES, _valve_models(params))):
        vp = valves.valve_parameters(params, v)
        y, mode = model.switch(v, y, idx, vp, modes[k], switch[k], params)
        new.append(mode)
    return y, jnp.stack(new)


__all__ = [
    "STATE_NAMES", "N_STATES", "IDX", "VOLUME_IDX", "SIGNAL_UNITS", "SIGNAL_NAMES",
    "signal_names", "signals", "signals_on_grid", "pressure_drops",
    "vector_field", "modes_from_state", "event_conditions", "apply_switches",
]  # fmt: skip
