"""Valve laws: Smith's "open on pressure, close on flow", the Paeme aperture and Mynard's
opening state, on any valve.

Each law is one module (`smith`, `aperture`, `mynard`) holding one `ValveLaw` class: its states,
derivatives, exact-law mode, event and reset, Jacobian rows, and the facts the tools ask of
it (signals, closure test, area curve, physical range, metric signals, native code). All
laws share one code path: a law supplies the gate and the positive part, exactly
(event-driven modes, hard max) or smoothly (`smoothing` surrogates). A new law is a new
module registered in `VALVE_MODEL_TYPES`; `cvsjax.model.layout`, `cvsjax.model.equations`,
`cvsjax.model.metrics`, `cvsjax.analysis.plotting` and `cvsjax.analysis.targets` ask the law
through `law_of`.
"""

from __future__ import annotations

from ..options import VALVE_OPTIONS
from ._law import (
    CM2_TO_M2,
    PA_PER_MMHG,
    SI_PER_MMHG_S_PER_ML,
    ValveLaw,
    ValveParameters,
    regularised_area,
    valve_parameters,
)
from .aperture import (
    AREA_EVENT_SCALE,
    ApertureValve,
    aperture_acceleration,
    aperture_gate_smooth,
    aperture_resistance_inertance,
    aperture_stop_smooth,
    mitral_resistance_inertance,
)
from .mynard import MynardValve
from .smith import SmithValve, smith_flow_rate, smith_flow_seen, smith_gate_smooth

VALVE_MODEL_TYPES: dict[str, type[ValveLaw]] = {
    law.name: law for law in (SmithValve, ApertureValve, MynardValve)
}
"""Valve model name (the values of `cvsjax.model.parameters.VALVE_MODELS`) -> its law."""


def law_of(params, valve: str) -> type[ValveLaw]:
    """The `ValveLaw` of `valve` (mt, av, tc, pv) in `params`' configuration."""
    # the option read directly: an equinox method call builds a bound-method module (~0.2 ms)
    return VALVE_MODEL_TYPES[getattr(params, VALVE_OPTIONS[valve])]


__all__ = [
    "AREA_EVENT_SCALE", "CM2_TO_M2", "PA_PER_MMHG", "SI_PER_MMHG_S_PER_ML", "ApertureValve",
    "MynardValve",
    "SmithValve", "VALVE_MODEL_TYPES", "ValveLaw", "ValveParameters", "aperture_acceleration",
    "aperture_gate_smooth", "aperture_resistance_inertance", "aperture_stop_smooth", "law_of",
    "mitral_resistance_inertance", "regularised_area", "smith_flow_rate", "smith_flow_seen",
    "smith_gate_smooth", "valve_parameters",
]  # fmt: skip
