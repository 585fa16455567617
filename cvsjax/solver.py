"""How a beat is integrated: one object per integrator, tolerances as array leaves.

`Rodas4` (`cvsjax.rosenbrock`; the default of both laws, the exact law's events located on
its continuous extension) and `Kvaerno5` (diffrax's, events by diffrax) are equinox modules:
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


class _Tolerances(eqx.Module):
    """The fields every integrator has: `rtol`, `atol` (array leaves: a new tolerance
    reuses the compiled function) and `max_steps` (static)."""

    rtol: jax.Array = eqx.field(converter=_tolerance, default=1e-6)
    atol: jax.Array = eqx.field(converter=_tolerance, default=1e-6)
    max_steps: int = eqx.field(static=True, default=20_000)


class Rodas4(_Tolerances):
    """Adaptive Rodas4 (`cvsjax.rosenbrock`), both valve laws (the exact law segment by
    segment between valve events, each located on the event step's continuous extension).

    **Fields:** `rtol`, `atol`: step-size controller tolerances (states in ml, ml/s, cm^2,
    cm^2/s); `max_steps`: steps (accepted and rejected) allowed per beat (per event segment
    for the exact law).
    """


class Ros34PW2(_Tolerances):
    """ROS34PW2 (`cvsjax.rosenbrock.ROS34PW2`), a Rosenbrock-W method of order 3, both
    valve laws. Its derivatives (`jax.jvp`, `jacfwd`, the steady state's rules) are the
    forward sensitivity equations integrated with each step's own stage matrix: first
    derivatives of the vector field only, where `Rodas4`'s tangents also differentiate the
    Jacobian inside every step.

    **Fields:** as `Rodas4`'s.
    """


class NativeRodas4(_Tolerances):
    """The same Rodas4, compiled to native code (`cvsjax.native`, numba; the `native`
    extra), smooth valve law only: a beat is one `jax.pure_callback`, ~4-7x faster than the
    XLA step (docs/numerics.md section 2.7). jit and vmap go through it (a vmapped batch's
    lanes are split over the process's cores). Derivatives (`jax.jvp`, `jacfwd`, `grad`
    through `steady_state`) are those of `Rodas4` at the same tolerances: the JAX model
    is differentiated, at its cost.

    **Fields:** as `Rodas4`'s.
    """

    def jax_solver(self) -> Rodas4:
        """The XLA `Rodas4` with these settings (the one differentiated)."""
        return Rodas4(self.rtol, self.atol, self.max_steps)


class Kvaerno5(_Tolerances):
    """diffrax's Kvaerno5 (ESDIRK, full Newton) with a PID step-size controller; the exact
    law runs it segment by segment between valve events located by diffrax
    (`cvsjax.integrate`). Slower than `Rodas4` on this model (docs/numerics.md section 2).

    **Fields:** `rtol`, `atol`: controller (and Newton) tolerances; `max_steps`: steps
    allowed per solve (per event segment for the exact law).
    """

    def diffrax_solver(self):
        newton = optx.Newton(rtol=self.rtol, atol=self.atol)  # tighter never converges at 1e-9
        return diffrax.Kvaerno5(root_finder=newton)

    def controller(self):
        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)


Solver = Rodas4 | Ros34PW2 | NativeRodas4 | Kvaerno5
"""The integrators a beat accepts."""

INTEGRATORS = {"rodas4": Rodas4, "native": NativeRodas4}
"""The integrators a command line or a sweep config names (`--integrator`, `integrator =`)."""


def named(integrator: str, **fields) -> Rodas4 | NativeRodas4:
    """The integrator called `integrator` (a key of `INTEGRATORS`) with `fields`."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator = {integrator!r}: expected one of {', '.join(INTEGRATORS)}")
    return INTEGRATORS[integrator](**fields)


def default_solver(valve_law: str) -> Solver:
    """`Rodas4()`, for either law (`valve_law` is checked)."""
    check_valve_law(valve_law)
    return Rodas4()


def check_valve_law(valve_law: str) -> None:
    if valve_law not in VALVE_LAWS:
        raise ValueError(f"valve_law = {valve_law!r}: expected one of {VALVE_LAWS}")


def resolve(solver: Solver | None, valve_law: str) -> Solver:
    """`solver`, or the law's default; `ValueError` for anything but an integrator."""
    if solver is None:
        return default_solver(valve_law)
    check_valve_law(valve_law)
    if not isinstance(solver, Solver):
        raise ValueError(
            f"solver = {solver!r}: expected cvsjax.Rodas4(...), cvsjax.Ros34PW2(...), "
            "cvsjax.NativeRodas4(...) or cvsjax.Kvaerno5(...)"
        )
    if valve_law == "exact" and isinstance(solver, NativeRodas4):
        raise ValueError(
            "solver = NativeRodas4 runs the smooth valve law only (it has no events): use "
            "cvsjax.Rodas4(...) for the exact law"
        )
    return solver


def with_tolerance(solver: Solver, rtol, atol=None) -> Solver:
    """A copy of `solver` with new tolerances (`atol` defaults to `rtol`); traceable."""
    atol = rtol if atol is None else atol
    return eqx.tree_at(lambda s: (s.rtol, s.atol), solver, (_tolerance(rtol), _tolerance(atol)))


__all__ = ["Rodas4", "Ros34PW2", "NativeRodas4", "Kvaerno5", "Solver", "default_solver", "resolve",
           "with_tolerance", "VALVE_LAWS", "INTEGRATORS", "named"]  # fmt: skip
