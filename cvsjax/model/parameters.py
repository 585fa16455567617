"""Model parameters: one flat equinox pytree, presets, validation and JSON io.

Every leaf is a float64 array named by its public flat name (docs/model.md section 8), so
``params.Ees_lvf`` is the name a user types everywhere (API, CLI ``--set``, JSON keys,
fits).  A flat tree, rather than one module per chamber, keeps a single spelling of each
name and needs no name <-> path table; the per-part structure lives in the equations
(``heart.wall_pressure(v, e, params, "lvf")``).  Static fields, the *options* of
`OPTIONS`, configure the model and select a compiled variant: a valve model per valve
(``mitral``, ``aortic``, ``tricuspid``, ``pulmonary``: "heaviside", Smith's law, or
"aperture", Paeme's; "smith" is read as "heaviside"), ``atria`` ("none" or "active",
docs/model.md section 11), ``rl_form`` ("scaled" or "poiseuille", the mitral aperture's) and
``aperture_stop`` ("none", or "amax": every aperture stops at its Amax).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import os
from collections.abc import Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..files import atomic_write_text
from .chambers import CHAMBER_GROUP_TYPES
from .heart import WALLS
from .options import (  # re-exported: the options belong to the parameters
    APERTURE_PARAMETERS,
    APERTURE_STOPS,
    CHAMBER_OPTION,
    OTHER_OPTIONS,
    RL_FORMS,
    VALVE_MODEL_ALIASES,
    VALVE_OPTIONS,
    VALVES,
    valve_parameter,
)
from .valves import VALVE_MODEL_TYPES
from .valves.mynard import DYN_PER_CM2_PER_MMHG

VALVE_MODELS = tuple(VALVE_MODEL_TYPES)
"""Valve laws (the registered `cvsjax.model.valves.ValveLaw`s): "heaviside", Smith's "open on
pressure, close on flow" law; "aperture", Paeme's."""
CHAMBER_GROUPS = tuple(CHAMBER_GROUP_TYPES)
"""Chamber groups (the registered `cvsjax.model.chambers.ChamberGroup`s): "none", "active"."""
OPTIONS: dict[str, tuple[str, ...]] = {
    **{VALVE_OPTIONS[v]: VALVE_MODELS for v in VALVES}, CHAMBER_OPTION: CHAMBER_GROUPS,
    **OTHER_OPTIONS,
}  # fmt: skip
"""Options (static fields, strings) -> their values; set like parameters (`with_values`,
`--set atria=active`, JSON files, sweep configs)."""

# name: (unit, lower bound, lower bound inclusive?, description)
_POS = (0.0, False)
_ANY = (-math.inf, True)
_NONNEG = (0.0, True)


def _walls():
    rows = {}
    for w, what in WALLS.items():
        rows[f"Ees_{w}"] = ("mmHg/ml", *_POS, f"end-systolic elastance, {what}")
        rows[f"Vd_{w}"] = ("ml", *_ANY, f"ESPVR volume at zero pressure, {what}")
        rows[f"V0_{w}"] = ("ml", *_ANY, f"EDPVR volume at zero pressure, {what}")
        rows[f"lambda_{w}"] = ("1/ml", *_POS, f"EDPVR stiffness, {what}")
        rows[f"P0_{w}"] = ("mmHg", *_POS, f"EDPVR pressure scale, {what}")
    return rows


def _law_rows(valves) -> dict:
    """Every registered valve law's parameter rows of `valves` (`ValveLaw.parameter_rows`)."""
    return {n: row for v in valves for law in VALVE_MODEL_TYPES.values()
            for n, row in law.parameter_rows(v).items()}  # fmt: skip


FIELDS: dict[str, tuple[str, float, bool, str]] = {
    **_walls(),
    "V0_pcd": ("ml", *_ANY, "pericardium volume at zero pressure"),
    "lambda_pcd": ("1/ml", *_POS, "pericardium stiffness"),
    "P0_pcd": ("mmHg", *_POS, "pericardium pressure scale"),
    "E_ao": ("mmHg/ml", *_POS, "aortic elastance"),
    "E_vc": ("mmHg/ml", *_POS, "vena cava elastance"),
    "E_pa": ("mmHg/ml", *_POS, "pulmonary artery elastance"),
    "E_pu": ("mmHg/ml", *_POS, "pulmonary vein elastance"),
    "R_sys": ("mmHg s/ml", *_POS, "systemic resistance"),
    "R_pul": ("mmHg s/ml", *_POS, "pulmonary resistance"),
    "R_mt": ("mmHg s/ml", *_POS, "mitral resistance (Smith; R_mt0 of the aperture)"),
    "R_av": ("mmHg s/ml", *_POS, "aortic valve resistance"),
    "R_tc": ("mmHg s/ml", *_POS, "tricuspid valve resistance"),
    "R_pv": ("mmHg s/ml", *_POS, "pulmonary valve resistance"),
    "L_mt": ("mmHg s^2/ml", *_POS, "mitral inertance (Smith; L_mt0 of the aperture)"),
    "L_av": ("mmHg s^2/ml", *_POS, "aortic valve inertance"),
    "L_tc": ("mmHg s^2/ml", *_POS, "tricuspid valve inertance"),
    "L_pv": ("mmHg s^2/ml", *_POS, "pulmonary valve inertance"),
    "HR": ("bpm", *_POS, "heart rate"),
    "P_th": ("mmHg", *_ANY, "thoracic pressure"),
    "B": ("s^-2", *_POS, "driver width"),
    "C": ("s", *_NONNEG, "driver delay"),
    "V_total": ("ml", *_POS, "total stressed blood volume"),
    **_law_rows(["mt"]),
    "eps": ("cm^2", *_POS, "regularisation of 1/A"),
    "mu": ("Pa s", *_POS, "blood viscosity (poiseuille form)"),
    "rho": ("kg/m^3", *_POS, "blood density (poiseuille form)"),
    "l_mt": ("m", *_POS, "blood column length (poiseuille form)"),
    **{n: row for g in CHAMBER_GROUP_TYPES.values() for n, row in g.parameter_rows().items()},
    **_law_rows(VALVES[1:]),
}
NAMES: tuple[str, ...] = tuple(FIELDS)
UNITS: dict[str, str] = {k: v[0] for k, v in FIELDS.items()}


def _as_float_array(x):
    return jnp.asarray(x, dtype=jnp.float64)


def _field():
    return eqx.field(converter=_as_float_array)


def _valve_model(x):
    return VALVE_MODEL_ALIASES.get(x, x)


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class _ParameterMethods(eqx.Module):
    """The methods of `Parameters` (its fields are made from `FIELDS` and `OPTIONS`)."""

    def __check_init__(self):
        for option, choices in OPTIONS.items():
            if getattr(self, option) not in choices:
                raise ValueError(
                    f"{option} = {getattr(self, option)!r}: expected one of {choices}"
                    + (" (or 'smith')" if choices == VALVE_MODELS else "")
                )
        for name, (unit, low, inclusive, _) in FIELDS.items():
            value = getattr(self, name)
            if not _is_concrete(value):
                continue
            arr = np.asarray(value)
            bad = ~np.isfinite(arr) | ((arr < low) if inclusive else (arr <= low))
            if bad.any():
                v = float(arr.flat[int(np.argmax(bad.ravel()))])
                rng = f"{'[' if inclusive else '('}{low:g}, inf)"
                raise ValueError(
                    f"parameter {name} = {v!r} [{unit}] is invalid: expected a finite "
                    f"value in {rng}"
                )
        for valve in VALVES:
            for law in VALVE_MODEL_TYPES.values():
                law.check(valve, self)

    @property
    def period(self) -> jax.Array:
        """Beat period T = 60 / HR [s]."""
        return 60.0 / self.HR

    @property
    def options(self) -> dict[str, str]:
        """The options (static fields) of `OPTIONS`: the model configuration."""
        return {k: getattr(self, k) for k in OPTIONS}

    def valve_model(self, valve: str) -> str:
        """The model ("heaviside" or "aperture") of `valve` (mt, av, tc, pv)."""
        return getattr(self, VALVE_OPTIONS[valve])

    def to_dict(self) -> dict[str, Any]:
        """Flat name -> value (floats, or lists for batched leaves), plus the options."""
        out: dict[str, Any] = {}
        for name in NAMES:
            arr = np.asarray(getattr(self, name))
            out[name] = float(arr) if arr.ndim == 0 else arr.tolist()
        out.update(self.options)
        return out

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], base: Parameters | None = None) -> Parameters:
        """Build from flat names; names missing from `values` are taken from `base`."""
        values = dict(values)
        options = {k: values.pop(k) for k in OPTIONS if k in values}
        check_names(values)
        if base is None:
            missing = [n for n in NAMES if n not in values]
            if missing:
                raise ValueError(f"missing parameters (and no base preset): {', '.join(missing)}")
            return cls(**values, **options)
        return dataclasses.replace(base, **values, **options)


OPTION_DEFAULTS = {"mitral": "aperture", "rl_form": "scaled", "aortic": "heaviside",
                   "tricuspid": "heaviside", "pulmonary": "heaviside", "atria": "none",
                   "aperture_stop": "none"}  # fmt: skip
"""Each option's default (a `Parameters` built without it)."""


def _parameters_class():
    """`Parameters`: one float64 array field per name of `FIELDS`, then the options
    (static; the valve options read "smith" as "heaviside")."""
    annotations, namespace = {}, {}
    for name in NAMES:
        annotations[name] = jax.Array
        namespace[name] = _field()
    for option in OPTIONS:
        annotations[option] = str
        converter = _valve_model if option in VALVE_OPTIONS.values() else (lambda x: x)
        namespace[option] = eqx.field(static=True, default=OPTION_DEFAULTS[option],
                                      converter=converter)  # fmt: skip
    namespace.update(__annotations__=annotations, __module__=__name__, __qualname__="Parameters",
                     __doc__=PARAMETERS_DOC)  # fmt: skip
    return type("Parameters", (_ParameterMethods,), namespace)


PARAMETERS_DOC = """All model parameters (docs/model.md section 8), units in `cvsjax.UNITS`.

    Build with `cvsjax.preset(name)`, `cvsjax.with_values` or `Parameters.from_dict`.
    Leaves may carry a leading batch axis (cohorts). Raises `ValueError` on construction
    for a non-finite or out-of-range value, naming the parameter, value and range.
    """
Parameters = _parameters_class()


def suggest(name: str, valid) -> str:
    """' (did you mean X?)' for the nearest valid name, or ''."""
    close = difflib.get_close_matches(name, list(valid), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def check_names(values: Mapping[str, Any]) -> None:
    """Raise `ValueError` for any name that is not a parameter (or an option)."""
    for name in values:
        if name not in FIELDS and name not in OPTIONS:
            raise ValueError(
                f"unknown parameter {name!r}{suggest(name, NAMES)}; valid names: {', '.join(NAMES)}"
            )


def with_values(params: Parameters, **values) -> Parameters:
    """Copy of `params` with flat-named values replaced (validated).

    Options (`OPTIONS`: `atria="active"`, `aortic="aperture"`, ...) may also be given.
    Raises `ValueError` for an unknown name or an invalid value.
    """
    return Parameters.from_dict(values, base=params)


_SMITH_VOLUMES = {
    "V_pu": 808.4579,
    "V_lv": 94.6812,
    "V_ao": 133.3381,
    "V_vc": 329.7803,
    "V_rv": 90.7302,
    "V_pa": 43.0123,
}

_HEALTHY = {
    "Ees_lvf": 2.8798,
    "Vd_lvf": 0.0,
    "V0_lvf": 0.0,
    "lambda_lvf": 0.033,
    "P0_lvf": 0.1203,
    "Ees_rvf": 0.5850,
    "Vd_rvf": 0.0,
    "V0_rvf": 0.0,
    "lambda_rvf": 0.023,
    "P0_rvf": 0.2157,
    "Ees_spt": 48.754,
    "Vd_spt": 2.0,
    "V0_spt": 2.0,
    "lambda_spt": 0.435,
    "P0_spt": 1.1101,
    "V0_pcd": 200.0,
    "lambda_pcd": 0.030,
    "P0_pcd": 0.5003,
    "E_ao": 0.6913,
    "E_vc": 0.0059,
    "E_pa": 0.3690,
    "E_pu": 0.0073,
    "R_sys": 1.0889,
    "R_pul": 0.1552,
    "R_mt": 0.0158,
    "R_av": 0.0180,
    "R_tc": 0.0237,
    "R_pv": 0.0055,
    "L_mt": 7.6968e-5,
    "L_av": 1.2189e-4,
    "L_tc": 8.0093e-5,
    "L_pv": 1.4868e-4,
    "HR": 60.0,
    "P_th": -4.0,
    "B": 80.0,
    "C": 0.27,
    "V_total": 1500.0,
    "eps": 1e-4,
    "mu": 0.004,
    "rho": 1060.0,
    "l_mt": 0.01,
    # every chamber group's parameters (unused where the configuration has another group)
    **{n: x for g in CHAMBER_GROUP_TYPES.values() for n, x in g.defaults().items()},
    # every valve law's parameters of every valve (unused where the valve has another law;
    # the mitral aperture's are the paper's, section 8): `ValveLaw.defaults`
    **{
        n: x
        for v in VALVES
        for law in VALVE_MODEL_TYPES.values()
        for n, x in law.defaults(v).items()
    },
}

_PRESETS: dict[str, dict[str, Any]] = {
    "smith2004": {**_HEALTHY, "HR": 80.0, "C": 0.375, "mitral": "heaviside"},
    "healthy_heaviside": {**_HEALTHY, "mitral": "heaviside"},
    "healthy": {**_HEALTHY, "mitral": "aperture"},
    "imi": {
        **_HEALTHY,
        "Ees_lvf": 1.4399,
        "Vd_lvf": 30.0,
        "V0_lvf": 20.0,
        "lambda_lvf": 0.023,
        "Amax": 1.3,
        "dc": 0.2,
        "mitral": "aperture",
    },
}
_PRESETS["healthy_atria"] = {**_PRESETS["healthy"], "atria": "active"}
_PRESETS["imi_atria"] = {**_PRESETS["imi"], "atria": "active"}
_PRESETS["healthy_dynamic_valves"] = {
    **_PRESETS["healthy_atria"], "aortic": "aperture", "tricuspid": "aperture",
    "pulmonary": "aperture",
}  # fmt: skip
_PRESETS["healthy_mynard"] = {
    **_PRESETS["healthy_atria"], **{VALVE_OPTIONS[v]: "mynard" for v in VALVES},
    # calibrated to the targets of docs/calibration.md: the aortic valve opens in 20-60 ms
    # (Mynard's 0.012 cm^2/(dyn s) opens it in 14 ms), E/A <= 2 with a stronger atrium
    "K_vo_av": 0.0048 * DYN_PER_CM2_PER_MMHG, "E_act_la": 0.348,
}  # fmt: skip
PRESETS: tuple[str, ...] = tuple(_PRESETS)


def preset(name: str) -> Parameters:
    """The parameter tree of a named preset: smith2004, healthy_heaviside, healthy, imi (the
    paper's, docs/model.md section 8) and healthy_atria, imi_atria, healthy_dynamic_valves
    (section 11)."""
    if name not in _PRESETS:
        raise ValueError(
            f"unknown preset {name!r}{suggest(name, PRESETS)}; valid presets: {', '.join(PRESETS)}"
        )
    return Parameters.from_dict(_PRESETS[name])


def initial_state(params: Parameters) -> Float[Array, "... n"]:
    """Smith's start state scaled to V_total: volumes [ml], flows 0, each valve law's own
    states as its `start` says (an aperture's A = dc, dA = 0); a chamber group's volumes
    as its `start_volumes` say, taken from the veins (active atria: 40 ml each from V_pu and
    V_vc; the steady state does not depend on the split). States
    in `cvsjax.model.layout.layout_of(params).names` order."""
    from .chambers import chambers_of
    from .layout import layout_of

    names = layout_of(params).names
    start = dict(_SMITH_VOLUMES)
    for chamber, (vein, volume) in chambers_of(params).start_volumes.items():
        start[chamber], start[vein] = volume, start[vein] - volume
    scale = params.V_total / 1500.0
    zero = jnp.zeros_like(params.V_total)
    y = [start[n] * scale if n in start else zero for n in names]
    for valve in VALVES:
        law = VALVE_MODEL_TYPES[params.valve_model(valve)]
        for name, value in law.start(valve, params).items():
            y[names.index(name)] = value + zero
    return jnp.stack(y, axis=-1)


def load_json(path: str | os.PathLike, base: Parameters | None = None) -> Parameters:
    """Read parameters from a JSON object of flat name -> value (units of `UNITS`).

    Names not in the file come from `base`. Raises `ValueError` naming the file on a
    malformed file, an unknown name or an invalid value.
    """
    try:
        with open(path) as f:
            values = json.load(f)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path}: expected a JSON object of parameter name -> value")
    for k, v in values.items():
        if k in OPTIONS:
            if not isinstance(v, str):
                raise ValueError(f"{path}: option {k} = {v!r}: expected one of {OPTIONS[k]}")
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{path}: parameter {k} = {v!r}: expected a number")
    try:
        return Parameters.from_dict(values, base=base)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def save_json(params: Parameters, path: str | os.PathLike) -> None:
    """Write all parameters as a JSON object of flat name -> value (atomically)."""
    atomic_write_text(path, json.dumps(params.to_dict(), indent=2) + "\n")


__all__ = [
    "VALVE_MODELS", "OPTIONS", "FIELDS", "NAMES", "UNITS", "OPTION_DEFAULTS", "PARAMETERS_DOC",
    "Parameters", "suggest", "check_names", "with_values", "PRESETS", "preset", "initial_state",
    "load_json", "save_json", "APERTURE_PARAMETERS", "APERTURE_STOPS", "CHAMBER_GROUPS",
    "CHAMBER_OPTION", "OTHER_OPTIONS", "RL_FORMS", "VALVE_MODEL_ALIASES", "VALVE_OPTIONS",
    "VALVES", "valve_parameter",
]  # fmt: skip
