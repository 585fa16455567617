"""The state layout of a model configuration: its chambers and connections, its states in
order, which are volumes, the volume constraint's reduced coordinates and the Jacobian's
sparsity pattern, all derived from the options (docs/model.md sections 2 and 11).

The paper's configurations (atria "none", Smith's law on av, tc, pv) have the 12 states
of section 2 in that order; a chamber group appends its chambers' volumes (active atria:
V_la, V_ra), and an aperture valve v other than the mitral appends A_v, dA_v (its valve
model's `extra_states`). A new chamber group registers in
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

BASE_STATES = (
    "V_pu", "Q_mt", "V_lv", "Q_av", "V_ao", "V_vc",
    "Q_tc", "V_rv", "Q_pv", "V_pa", "A_mt", "dA_mt",
)  # fmt: skip
"""The 12 states of the paper's model (section 2); the mitral's A_mt, dA_mt are states of
every configuration (0 and unused for a Heaviside mitral valve)."""
CARRIED_MITRAL_LAW = "aperture"
"""The law whose states (A_mt, dA_mt) and Jacobian rows the mitral has in every
configuration (the paper's layout)."""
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
        """State names in order."""
        from .valves import VALVE_MODEL_TYPES

        extra = [n for v, m in zip(VALVES, self.models)
                 for n in VALVE_MODEL_TYPES[m].extra_states(v) if n not in BASE_STATES]  # fmt: skip
        return BASE_STATES + tuple(f"V_{c}" for c in self.group.chambers) + tuple(extra)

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
    def unmoved(self) -> tuple[int, ...]:
        """Reduced coordinates that no beat moves: A_mt, dA_mt of a Heaviside mitral valve
        (carried, unused). The beat map has eigenvalue 1 along them, so a fixed point is
        not unique there and its derivative is taken as 0 (`pin_unmoved`)."""
        from .valves import VALVE_MODEL_TYPES

        if "A_mt" in VALVE_MODEL_TYPES[self.models[VALVES.index("mt")]].extra_states("mt"):
            return ()
        return tuple(self.keep.index(self.idx[n]) for n in ("A_mt", "dA_mt"))

    def pin_unmoved(self, matrix, rhs):
        """The linear system `matrix @ x = rhs` of a fixed point's derivative (reduced
        coordinates; `rhs` a vector or columns) with x = 0 along `unmoved`: their rows of
        `matrix` (zero rows of I - dPhi/dz) become identity rows, their `rhs` rows zero."""
        if not self.unmoved:
            return matrix, rhs
        rows = jnp.array(self.unmoved)
        matrix = matrix.at[rows].set(jnp.eye(matrix.shape[-1], dtype=matrix.dtype)[rows])
        return matrix, rhs.at[rows].set(0.0)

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
        pressures); a valve's rows as its model says (the mitral's always those of
        `CARRIED_MITRAL_LAW`, as in the paper's layout). Checked against the dense Jacobian
        per configuration (tests/test_equations.py)."""
        from .valves import VALVE_MODEL_TYPES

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
            law = VALVE_MODEL_TYPES[model]
            if valve == "mt":  # the carried A_mt, dA_mt; the law's rows if it adds states
                rows.update(VALVE_MODEL_TYPES[CARRIED_MITRAL_LAW].jacobian_rows(valve, drop))
                if set(law.extra_states(valve)) <= set(BASE_STATES):
                    continue
            rows.update(law.jacobian_rows(valve, drop))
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
    return _layout(chambers_of(params).name, tuple(params.valve_model(v) for v in VALVES))


__all__ = [
    "Layout",
    "Connection",
    "layout_of",
    "connections",
    "BASE_STATES",
    "LOOP_CHAMBERS",
    "LOOP_RESISTANCES",
    "PRESSURE_DEPENDS",
    "ELIMINATED",
]
