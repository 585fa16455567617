"""The state layout of a model configuration: its chambers and connections, its states in
order, which are volumes, the volume constraint's reduced coordinates and the Jacobian's
sparsity pattern, all derived from the options (docs/model.md sections 2 and 11).

Every configuration starts with the loop's 10 states (Smith's six volumes and four flows)
and the mitral law's own states (`extra_states`): with the aperture mitral these are the
12 states of section 2 in that order. A chamber group appends its chambers' volumes
(active atria: V_la, V_ra), then each other valve its law's states (an aperture A_v, dA_v;
Mynard's zeta_v) in valve order. A new chamber group registers in
`cvsjax.model.chambers.CHAMBER_GROUP_TYPES`, a new valve model in
`cvsjax.model.valves.VALVE_MODEL_TYPES`: the layout follows.
"""

from __future__ import annotations

import dataclasses
import functools
from functools import cached_property
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .chambers import CHAMBER_GROUP_TYPES, ChamberGroup, Resistance, chambers_of
from .options import VALVES
from .valves import VALVE_MODEL_TYPES, law_of

LOOP_STATES = (
    "V_pu", "Q_mt", "V_lv", "Q_av", "V_ao", "V_vc",
    "Q_tc", "V_rv", "Q_pv", "V_pa",
)  # fmt: skip
"""The first 10 states of every configuration: Smith's volumes and valve flows (section 2)."""
ELIMINATED = "V_pu"
"""The volume the constraint eliminates: V_pu = V_total - the other volumes."""


class Connection(NamedTuple):
    """A flow `name` from chamber `up` to `down`: through `valve` (mt, av, tc, pv), or a
    resistance (`valve` None) whose flow is the signal `name`."""

    name: str
    up: str
    down: str
    valve: str | None = None


LOOP_CHAMBERS = ("pu", "lv", "ao", "vc", "rv", "pa")
"""The six chambers of section 2, each with a volume state V_c."""
LOOP_RESISTANCES = (
    Resistance("Q_sys", "ao", "vc", "R_sys"),
    Resistance("Q_pul", "pa", "pu", "R_pul"),
)
"""The paper's ungated connections: the systemic and pulmonary resistances."""


def connections(group: type[ChamberGroup]) -> tuple[Connection, ...]:
    """The closed loop's connections with chamber group `group`, in the order of the
    circulation, then the group's resistances."""
    sys, pul = LOOP_RESISTANCES
    loop = [
        Connection("Q_mt", group.feeds["mt"], "lv", "mt"),
        Connection("Q_av", "lv", "ao", "av"),
        Connection(sys.name, sys.up, sys.down),
        Connection("Q_tc", group.feeds["tc"], "rv", "tc"),
        Connection("Q_pv", "rv", "pa", "pv"),
        Connection(pul.name, pul.up, pul.down),
    ]
    return tuple(loop + [Connection(r.name, r.up, r.down) for r in group.resistances])


PRESSURE_DEPENDS = {
    "pu": ("V_pu",), "lv": ("t", "V_lv", "V_rv"), "rv": ("t", "V_lv", "V_rv"),
    "ao": ("V_ao",), "vc": ("V_vc",), "pa": ("V_pa",),
}  # fmt: skip
"""What each of the loop's chamber pressures depends on (time through the driver; both
ventricles through the septum and pericardium); a group's: its `pressure_depends`."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """The states of one configuration (hashable: a static argument of compiled code).

    **Fields:** `chamber_group`: the chamber group's name (the `atria` option); `models`:
    the valve model of each valve of `VALVES`.
    """

    chamber_group: str
    models: tuple[str, ...]

    @property
    def group(self) -> type[ChamberGroup]:
        """The `ChamberGroup`."""
        return CHAMBER_GROUP_TYPES[self.chamber_group]

    @cached_property
    def connections(self) -> tuple[Connection, ...]:
        return connections(self.group)

    @cached_property
    def resistances(self) -> tuple[Resistance, ...]:
        """The ungated connections: the loop's, then the chamber group's."""
        return LOOP_RESISTANCES + self.group.resistances

    @cached_property
    def chambers(self) -> tuple[str, ...]:
        """Chambers with a volume state: the six of section 2, then the group's."""
        return LOOP_CHAMBERS + self.group.chambers

    @cached_property
    def pressure_depends(self) -> dict[str, tuple[str, ...]]:
        """What each chamber's pressure depends on (t and states)."""
        return {**PRESSURE_DEPENDS, **self.group.pressure_depends}

    @cached_property
    def valve_connection(self) -> dict[str, Connection]:
        return {c.valve: c for c in self.connections if c.valve}

    @cached_property
    def names(self) -> tuple[str, ...]:
        """State names in order: the loop's, the mitral law's, the group's volumes, the
        other valves' laws'."""
        laws = {v: VALVE_MODEL_TYPES[m].extra_states(v) for v, m in zip(VALVES, self.models)}
        others = [n for v, states in laws.items() if v != "mt" for n in states]
        volumes = tuple(f"V_{c}" for c in self.group.chambers)
        return LOOP_STATES + laws["mt"] + volumes + tuple(others)

    @property
    def n(self) -> int:
        return len(self.names)

    @cached_property
    def idx(self) -> dict[str, int]:
        return {n: i for i, n in enumerate(self.names)}

    @cached_property
    def volumes(self) -> tuple[str, ...]:
        """Volume states [ml]; their sum is V_total."""
        return tuple(n for n in self.names if n.startswith("V_"))

    @cached_property
    def volume_idx(self) -> tuple[int, ...]:
        return tuple(self.idx[n] for n in self.volumes)

    @cached_property
    def keep(self) -> tuple[int, ...]:
        return tuple(i for i in range(self.n) if i != self.idx[ELIMINATED])

    @cached_property
    def other_volumes(self) -> tuple[int, ...]:
        eliminated = self.idx[ELIMINATED]
        return tuple(self.keep.index(i) for i in self.volume_idx if i != eliminated)

    @cached_property
    def scale(self) -> np.ndarray:
        """Per-state scale of `state_change`: 1 ml, 1 ml/s; 0.01 cm^2, 0.01 cm^2/s."""
        return np.array([1.0 if n[0] in "VQ" else 0.01 for n in self.names])

    def reduce(self, y):
        """The n - 1 coordinates left free by the volume constraint: the state without V_pu."""
        return y[..., jnp.array(self.keep)]

    def full(self, z, v_total):
        """The state from reduced `z`, with V_pu = V_total - the other volumes [ml]."""
        v_pu = v_total - jnp.sum(z[..., jnp.array(self.other_volumes)], axis=-1)
        return jnp.insert(z, self.idx[ELIMINATED], v_pu, axis=-1)

    @cached_property
    def jacobian_pattern(self) -> np.ndarray:
        """Which entries of [df/dt, df/dy] can be nonzero (n, n + 1), from the equations: a
        volume's rate on its connections' flows (a valve's flow state, a resistance's two
        pressures); a valve's rows as its law says. Checked against the dense Jacobian
        per configuration (tests/test_equations.py)."""

        def of(*chambers):
            return [d for c in chambers for d in self.pressure_depends[c]]

        flow = {c.name: [c.name] if c.valve else of(c.up, c.down) for c in self.connections}
        rows: dict[str, list[str]] = {}
        for chamber in self.chambers:
            rows[f"V_{chamber}"] = [
                d for c in self.connections if chamber in (c.up, c.down) for d in flow[c.name]
            ]
        for valve, model in zip(VALVES, self.models):
            c = self.valve_connection[valve]
            drop = of(c.up, c.down)
            rows.update(VALVE_MODEL_TYPES[model].jacobian_rows(valve, drop))
        columns = ("t", *self.names)
        pattern = np.zeros((self.n, len(columns)), bool)
        for name, deps in rows.items():
            pattern[self.idx[name], [columns.index(d) for d in deps]] = True
        return pattern


@functools.cache
def _layout(chamber_group: str, models: tuple[str, ...]) -> Layout:
    return Layout(chamber_group, models)


def layout_of(params) -> Layout:
    """The `Layout` of a `Parameters` tree's options (cached: one object per configuration)."""
    return _layout(chambers_of(params).name, tuple(law_of(params, v).name for v in VALVES))


__all__ = [
    "Layout",
    "Connection",
    "layout_of",
    "connections",
    "LOOP_STATES",
    "LOOP_CHAMBERS",
    "LOOP_RESISTANCES",
    "PRESSURE_DEPENDS",
    "ELIMINATED",
]
