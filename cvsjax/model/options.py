"""The model's options (its configuration) and the names they give to valves' parameters.

The vocabulary only, below everything that uses it (`cvsjax.model.parameters` holds the values).
"""

from __future__ import annotations

VALVE_MODEL_ALIASES = {"smith": "heaviside"}
"""Other names of valve laws (the laws themselves: `cvsjax.model.valves.VALVE_MODEL_TYPES`)."""
RL_FORMS = ("scaled", "poiseuille")
APERTURE_STOPS = ("none", "amax")
"""An aperture's travel: unbounded (the paper's), or stopped at Amax (docs/model.md 11.5)."""
VALVES = ("mt", "av", "tc", "pv")
"""The four valves, in the order of the exact law's modes and events."""
VALVE_OPTIONS = {"mt": "mitral", "av": "aortic", "tc": "tricuspid", "pv": "pulmonary"}
"""The option that sets each valve's model."""
CHAMBER_OPTION = "atria"
"""The option that selects the chamber group (`cvsjax.model.chambers.CHAMBER_GROUP_TYPES`)."""
OTHER_OPTIONS: dict[str, tuple[str, ...]] = {"rl_form": RL_FORMS, "aperture_stop": APERTURE_STOPS}
"""The options other than a valve's law and the chamber group -> their values (all options:
`cvsjax.model.parameters.OPTIONS`)."""
APERTURE_PARAMETERS = ("Ks", "omega", "D", "Amax", "dc")


def valve_parameter(name: str, valve: str) -> str:
    """Flat name of an aperture parameter of `valve`: the mitral's keep section 8's names
    (`Ks`), the others carry the valve's suffix (`Ks_av`)."""
    return name if valve == "mt" else f"{name}_{valve}"


__all__ = [
    "VALVE_MODEL_ALIASES", "CHAMBER_OPTION", "RL_FORMS", "APERTURE_STOPS", "VALVES",
    "VALVE_OPTIONS", "OTHER_OPTIONS", "APERTURE_PARAMETERS", "valve_parameter",
]  # fmt: skip
