"""What every valve law shares: the protocol `ValveLaw`, a valve's parameters, the area
regularisation and the unit factors."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..options import APERTURE_PARAMETERS, valve_parameter

PA_PER_MMHG = 133.322
"""1 mmHg in Pa."""
SI_PER_MMHG_S_PER_ML = 1.33322e8
"""1 mmHg s/ml in Pa s/m^3 (also 1 mmHg s^2/ml in Pa s^2/m^3)."""
CM2_TO_M2 = 1e-4


def regularised_area(area, params):
    """A + eps [cm^2], floored at eps / 100 so that trial states of an implicit solver
    with A < -eps stay finite (the model itself keeps A >= dc >= 0)."""
    return jnp.maximum(area + params.eps, 0.01 * params.eps)


def require_order(params, low: str, high: str, strict: bool = True, unit: str = "") -> None:
    """`ValueError` naming `low` unless parameter `low` < `high` (<= if not `strict`)
    wherever both are concrete (a batched tree: its first bad member)."""
    lo, hi = getattr(params, low), getattr(params, high)
    if isinstance(lo, jax.core.Tracer) or isinstance(hi, jax.core.Tracer):
        return  # checked where the values are concrete
    lo_a, hi_a = np.broadcast_arrays(np.asarray(lo), np.asarray(hi))
    bad = (lo_a >= hi_a) if strict else (lo_a > hi_a)
    if bad.any():
        i = int(np.argmax(bad.ravel()))
        unit = f" [{unit}]" if unit else ""
        raise ValueError(
            f"parameter {low} = {float(lo_a.flat[i])!r}{unit} is invalid: expected "
            f"{'0 <= ' if unit else ''}{low} {'<' if strict else '<='} {high} = "
            f"{float(hi_a.flat[i])!r}"
        )


class ValveParameters(NamedTuple):
    """One valve's parameters: Smith's R [mmHg s/ml], L [mmHg s^2/ml] (R_v0, L_v0 of the
    aperture) and the aperture's Ks [1/Pa], omega [rad/s], D [-], Amax, dc [cm^2]."""

    R: object
    L: object
    Ks: object
    omega: object
    D: object
    Amax: object
    dc: object


def valve_parameters(params, valve: str) -> ValveParameters:
    """The `ValveParameters` of `valve` (mt, av, tc, pv): `R_av`, `Ks_av`, ...; the mitral's
    aperture parameters keep section 8's names (`Ks`, `Amax`, ...)."""
    aperture = (getattr(params, valve_parameter(n, valve)) for n in APERTURE_PARAMETERS)
    return ValveParameters(getattr(params, f"R_{valve}"), getattr(params, f"L_{valve}"), *aperture)


class ValveLaw:
    """A valve law: everything the rest of the model asks of the law on one valve. Every
    method takes the valve (mt, av, tc, pv) first; a law is a class of static methods,
    registered by name in `cvsjax.model.valves.VALVE_MODEL_TYPES`.

    Its parameters: `parameter_rows` (name -> unit, lower bound, inclusive, description),
    `defaults` (their values), `check` (constraints between them); every law's parameters
    are leaves of every `Parameters` tree, used or not. Its states and equations:
    `extra_states` (states beyond the flow Q_v), `start` (their start values), `signals`
    (the units of those states and of `derived_signals`), `derivatives` (rates, and the flow
    the chambers see), the exact law's `mode`, `event` and `switch`, `jacobian_rows`. Its
    facts for the tools:
    `moving_area` (the valve has a moving area signal A_v: metrics, figures and targets of
    the valve's motion), `description` (a figure panel's title), `closed_distance` (a
    valve's closure test), `area` and `area_range` (its area curve and limits for figures
    and kinetics), `range_signals` and `physical_ranges` (what a physical steady state
    keeps), `metric_signals`, `backflow` (the chambers see Q_v < 0), `switches` (the exact law
    has events), and `native_code` (the
    law's number in `cvsjax.solve.native`, None if the native kernel does not cover it)."""

    name: str
    description: str
    native_code: int
    moving_area: bool = False
    backflow: bool = False
    switches: bool = True
    """The exact law switches this valve's mode at events (False: one mode, no events)."""

    @staticmethod
    def parameter_rows(valve: str) -> dict[str, tuple[str, float, bool, str]]:
        """The law's own parameters of `valve`: name -> (unit, lower bound, bound inclusive,
        description)."""
        return {}

    @staticmethod
    def defaults(valve: str) -> dict[str, float]:
        """Default values of `parameter_rows(valve)` (units theirs)."""
        return {}

    @staticmethod
    def check(valve: str, params) -> None:
        """`ValueError` naming the parameters where `params` breaks a constraint between
        the law's parameters of `valve` (concrete values only)."""

    @staticmethod
    def extra_states(valve: str) -> tuple[str, ...]:
        """States beyond the flow Q_v."""
        return ()

    @staticmethod
    def start(valve: str, params) -> dict:
        """Start values of `extra_states(valve)` (a closed valve)."""
        return {}

    @staticmethod
    def derived_signals(valve: str, s: dict, params) -> dict:
        """Signals the law computes from the state signals `s` (e.g. an effective area)."""
        return {}

    @staticmethod
    def signals(valve: str) -> dict[str, str]:
        """The law's own signals of `valve` -> unit (its extra states)."""
        return {}

    @staticmethod
    def closed_distance(valve, traces, params, tolerances):
        """A curve <= 0 where the valve is closed (with dP <= 0) [ml/s, or cm^2 for an
        area law]: Q_v minus the flow tolerance (`tolerances` = (flow [ml/s], area
        [cm^2]))."""
        return traces[f"Q_{valve}"] - tolerances[0]

    @staticmethod
    def area(valve, traces, params):
        """The valve's area over a beat for figures [cm^2]: its Amax (`Amax`, `Amax_av`,
        ...) while it carries flow (Q_v > 1e-6 ml/s), else 0."""
        amax = float(getattr(params, valve_parameter("Amax", valve)))
        return np.where(np.asarray(traces[f"Q_{valve}"]) > 1e-6, amax, 0.0)

    @staticmethod
    def area_range(valve, params) -> tuple[float, float]:
        """(closed, fully open) area of `area` [cm^2]: 0 and Amax for a gated valve."""
        return 0.0, float(np.asarray(getattr(params, valve_parameter("Amax", valve))))

    @staticmethod
    def range_signals(valve) -> tuple[str, ...]:
        """The signals `physical_ranges` bounds."""
        return ()

    @staticmethod
    def physical_ranges(valve, params) -> list[tuple[str, object, object, str]]:
        """(signal, low, high, what the high bound is) of each of `range_signals`: the range
        the law's states keep in a physical beat (bounds inclusive; units the signal's)."""
        return []

    @staticmethod
    def metric_signals(valve) -> tuple[str, ...]:
        """Signals the valve's event metrics read beyond Q_v and its pressures."""
        return ()
