"""What every chamber group shares: the protocol `ChamberGroup`.

A chamber group is the set of chambers an option (`atria`) adds to the six of the paper's
loop (docs/model.md sections 2 and 11.2), with everything the rest of the model asks of them.
"""

from __future__ import annotations

from typing import NamedTuple


class Resistance(NamedTuple):
    """An ungated flow `name` = (P_up - P_down) / `resistance` [ml/s] from chamber `up` to
    `down` (`resistance`: the parameter's name)."""

    name: str
    up: str
    down: str
    resistance: str


class ChamberGroup:
    """A chamber group: a class of static methods and facts, registered by its option value
    in `cvsjax.model.chambers.CHAMBER_GROUP_TYPES`. The defaults describe a group that adds
    nothing (the veins feed the ventricles).

    Its place in the loop: `chambers` (each with a volume state V_c), `feeds` (the chamber
    upstream of each inlet valve), `resistances` (its ungated connections),
    `pressure_depends` (what each chamber's pressure depends on: the Jacobian's pattern),
    `start_volumes` (each volume's start, taken from a vein). Its parameters:
    `parameter_rows`, `defaults`. Its equations: `signal_units` and `signals` (its
    pressures and activations), `periodic_driver` (the ventricular driver wraps around the
    beat). Its facts for the tools: `metric_units`, `waveform_metric_names`,
    `waveform_metrics`, `event_signals`, `event_metrics` (the metrics it adds),
    `echo_scalars` (those a patient's echo report may state), `valve_metrics` (the
    configuration has per-valve metrics), `figures` (the figures it adds, by file name:
    `cvsjax.analysis.plotting` draws them), `calibrated` (the targets of docs/model.md 11.4
    apply), `contraction_window` (its systole, left out of a Doppler fit without an A
    wave), `choose` (how a user selects it) and `native_code` (its piece in
    `cvsjax.solve.native`)."""

    name: str
    description: str
    choose: str
    """How a user selects the group (named in errors about its signals and metrics)."""
    native_code: int
    chambers: tuple[str, ...] = ()
    feeds: dict[str, str] = {"mt": "pu", "tc": "vc"}
    """The chamber upstream of each inlet valve (mt, tc)."""
    resistances: tuple[Resistance, ...] = ()
    pressure_depends: dict[str, tuple[str, ...]] = {}
    start_volumes: dict[str, tuple[str, float]] = {}
    """Volume state -> (the vein it is taken from, its start [ml at 1500 ml])."""
    periodic_driver: bool = False
    signal_units: dict[str, str] = {}
    metric_units: dict[str, str] = {}
    waveform_metric_names: tuple[str, ...] = ()
    event_signals: tuple[str, ...] = ()
    echo_scalars: tuple[str, ...] = ()
    """Metrics a patient's echo report may state (`cvsjax.io.patient`)."""
    valve_metrics: bool = False
    figures: tuple[str, ...] = ()
    calibrated: bool = False

    @staticmethod
    def parameter_rows() -> dict[str, tuple[str, float, bool, str]]:
        """The group's parameters: name -> (unit, lower bound, bound inclusive, description)."""
        return {}

    @staticmethod
    def defaults() -> dict[str, float]:
        """Default values of `parameter_rows` (units theirs)."""
        return {}

    @staticmethod
    def signals(tau, s: dict, params) -> dict:
        """The group's signals (`signal_units` but its volumes and resistance flows) at beat
        time `tau` [s], given the state and the loop's signals `s`."""
        return {}

    @staticmethod
    def waveform_metrics(t, traces, params, trapezoid) -> dict:
        """`waveform_metric_names` of a beat (jax.numpy, differentiable): `traces` on `t`
        [s], `trapezoid(t, f)` the integral."""
        return {}

    @staticmethod
    def event_metrics(t, traces, params, mitral_window, mitral_closed) -> tuple[dict, dict]:
        """(values, notes: metric -> why it is NaN) of the located metrics the group adds,
        on one beat's samples `t` [s] (without its last), given the mitral valve's open
        window (sample indices, None if it does not open and close) and closed mask."""
        return {}, {}

    @staticmethod
    def contraction_window(params) -> tuple[float, float] | None:
        """(start, end) [s, beat time, may wrap past T] of the group's systole; None if it
        does not contract."""
        return None


__all__ = ["ChamberGroup", "Resistance"]
