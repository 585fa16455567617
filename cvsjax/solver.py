"""How a beat is integrated: one object per integrator, tolerances as array leaves.

`Rodas4` (the smooth law's default, `cvsjax.rosenbrock`) and `Kvaerno5` (diffrax; the
exact law's event-driven integrator, also usable for the smooth law) are equinox modules:
pass one as `solver=` to `cvsjax.simulate`, `cvsjax.steady.steady_state`,
`identification.fit.fit`, `identification.cohort.simulate_cohort`, ... . Their `rtol` and
`atol` are array leaves, so a new tolerance reuses the compiled function; `max_steps` is
static (it sizes nothing, but bounds a loop the compiler sees).
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx

VALVE_LAWS = ("smooth", "exact")


def _tolerance(x):
    return jnp.asarray(x, dtype=jnp.float64)


class Rodas4(eqx.Module):
    """Adaptive Rodas4 (`cvsjax.rosenbrock`), smooth valve law only.

    **Fields:** `rtol`, `atol`: step-size controller tolerances (states in ml, ml/s, cm^2,
    cm^2/s); `max_steps`: steps (accepted and rejected) allowed per beat.
    """

    rtol: jax.Array = eqx.field(converter=_tolerance, default=1e-6)
    atol: jax.Array = eqx.field(converter=_tolerance, default=1e-6)
    max_steps: int = eqx.field(static=True, default=20_000)


class Kvaerno5(eqx.Module):
    """diffrax's Kvaerno5 (ESDIRK, full Newton) with a PID step-size controller; the exact
    law runs it segment by segment between valve events (`cvsjax.integrate`).

    **Fields:** `rtol`, `atol`: controller (and Newton) tolerances; `max_steps`: steps
    allowed per solve (per event segment for the exact law).
    """

    rtol: jax.Array = eqx.field(converter=_tolerance, default=1e-6)
    atol: jax.Array = eqx.field(converter=_tolerance, default=1e-6)
    max_steps: int = eqx.field(static=True, default=20_000)

    def diffrax_solver(self):
        newton = optx.Newton(rtol=self.rtol, atol=self.atol)  # tighter never converges at 1e-9
        return diffrax.Kvaerno5(root_finder=newton)

    def controller(self):
        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)


Solver = Rodas4 | Kvaerno5
"""The integrators a beat accepts."""


def default_solver(valve_law: str) -> Solver:
    """`Rodas4()` for the smooth law, `Kvaerno5()` for the exact law."""
    check_valve_law(valve_law)
    return Rodas4() if valve_law == "smooth" else Kvaerno5()


def check_valve_law(valve_law: str) -> None:
    if valve_law not in VALVE_LAWS:
        raise ValueError(f"valve_law = {valve_law!r}: expected one of {VALVE_LAWS}")


def resolve(solver: Solver | None, valve_law: str) -> Solver:
    """`solver`, or the law's default; `ValueError` for a law the integrator cannot run."""
    if solver is None:
        return default_solver(valve_law)
    check_valve_law(valve_law)
    if not isinstance(solver, Rodas4 | Kvaerno5):
        raise ValueError(
            f"solver = {solver!r}: expected cvsjax.Rodas4(...) or cvsjax.Kvaerno5(...)"
        )
    if valve_law == "exact" and isinstance(solver, Rodas4):
        raise ValueError(
            "solver = Rodas4 cannot run the exact valve law (its events need diffrax): "
            "use cvsjax.Kvaerno5(...)"
        )
    return solver


def with_tolerance(solver: Solver, rtol, atol=None) -> Solver:
    """A copy of `solver` with new tolerances (`atol` defaults to `rtol`); traceable."""
    atol = rtol if atol is None else atol
    return eqx.tree_at(lambda s: (s.rtol, s.atol), solver, (_tolerance(rtol), _tolerance(atol)))


__all__ = ["Rodas4", "Kvaerno5", "Solver", "default_solver", "resolve", "with_tolerance",
           "VALVE_LAWS"]  # fmt: skip
