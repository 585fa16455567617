"""Chamber groups: the chambers an option adds to the paper's six, on the `atria` option
("none": the veins feed the ventricles; "active": section 11.2's atria).

Each group is one module (`no_atria`, `active_atria`) holding one `ChamberGroup` class: its
chambers, where they sit in the loop, its parameters, signals, metrics, figures and native
piece. A new group is a new module registered in `CHAMBER_GROUP_TYPES`;
`cvsjax.model.layout`, `cvsjax.model.equations`, `cvsjax.model.metrics`,
`cvsjax.analysis.plotting` and `cvsjax.solve.native` ask the group through `chambers_of`.
"""

from __future__ import annotations

from ._group import ChamberGroup, Resistance
from .active_atria import ActiveAtria
from .no_atria import NoAtria

CHAMBER_GROUP_TYPES: dict[str, type[ChamberGroup]] = {g.name: g for g in (NoAtria, ActiveAtria)}
"""The `atria` option's values -> their chamber group."""


def chambers_of(params) -> type[ChamberGroup]:
    """The `ChamberGroup` of `params`' configuration (a `Parameters` tree, or a flat dict
    whose `atria` defaults to "none")."""
    name = params.get("atria", NoAtria.name) if isinstance(params, dict) else params.atria
    return CHAMBER_GROUP_TYPES[name]


def group_providing(name: str) -> type[ChamberGroup] | None:
    """The chamber group whose signals or metrics include `name`, or None."""
    for group in CHAMBER_GROUP_TYPES.values():
        if name in group.signal_units or name in group.metric_units:
            return group
    return None


__all__ = [
    "CHAMBER_GROUP_TYPES", "ActiveAtria", "ChamberGroup", "NoAtria", "Resistance",
    "chambers_of", "group_providing",
]  # fmt: skip
