"""How a beat is integrated: one object per integrator, tolerances as array leaves, and
the integrator's own way of running a beat.

`Rodas4` (`cvsjax.solve.rosenbrock`; the default of both laws, the exact law's events located on
its continuous extension), `Ros34PW2`, `NativeRodas4` (`cvsjax.solve.native`, smooth law) and
`Kvaerno5` (diffrax's, events by diffrax) are equinox modules: pass one as `solver=` to
`cvsjax.simulate`, `cvsjax.solve.steady.steady_state`, `identification.fitting.fit.fit`,
`identification.studies.cohort.simulate_cohort`, ... . Their `rtol` and `atol` are array leaves, so
a new tolerance reuses the compiled function; `max_steps` is static (it sizes nothing, but
bounds a loop the compiler sees).

Each is an `Integrator`: it carries its smooth-law beat (`smooth_beat`) and its exact-law
segment (`exact_segment`, the solve from a time to the first valve event or T), and says
whether it has events and save times of any order. `cvsjax.solve.integrate` runs a beat through
these methods only; a new integrator is one subclass here.
"""

from __future__ import annotations

import abc
import functools
import os
from typing import ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero

from ..model.equations import event_conditions, vector_field
from ..model.layout import Layout, layout_of
from . import rosenbrock
from .tangents import live_leaves, with_leaves

VALVE_LAWS = ("smooth", "exact")


def _tolerance(x):
    return jnp.asarray(x, dtype=jnp.float64)


@functools.cache
def sparsity_of(layout: Layout) -> rosenbrock.Sparsity:
    """The coloured Jacobian sparsity of a configuration (`Layout.jacobian_pattern`)."""
    return rosenbrock.Sparsity(layout.jacobian_pattern)


SEGMENT_H0 = 1e-6
"""First step of a beat's first exact-law segment, as a fraction of T (Kvaerno5: of every
segment; the Rosenbrock methods go on from the last accepted step)."""


class Integrator(eqx.Module):
    """An integrator of beats: the fields every one has, `rtol`, `atol` (array leaves: a new
    tolerance reuses the compiled function) and `max_steps` (static), and its beat.

    A subclass implements `smooth_beat` and `exact_segment`; `events` (False: smooth law
    only) and `any_save_times` (False: save times must be increasing) describe it."""

    rtol: jax.Array = eqx.field(converter=_tolerance, default=1e-6)
    atol: jax.Array = eqx.field(converter=_tolerance, default=1e-6)
    max_steps: int = eqx.field(static=True, default=20_000)

    events: ClassVar[bool] = True
    any_save_times: ClassVar[bool] = True

    @abc.abstractmethod
    def smooth_beat(self, params, smoothing, y0, ts, adjoint):
        """The smooth law's beat from `y0` at tau = 0 to T: (y(T), states at `ts` (m, n),
        steps, reached T)."""

    @abc.abstractmethod
    def exact_segment(self, params, ts, adjoint):
        """The exact law's segment function `segment(tau, y, modes, h) -> (t_end, y_end,
        states at ts (m, n; rows outside [tau, t_end] unspecified), steps, ok, event hit,
        next step)`: from tau to the first valve event or T."""


class _Rosenbrock(Integrator):
    """A `cvsjax.solve.rosenbrock` method (its `tableau`), both valve laws."""

    tableau: ClassVar[rosenbrock.Tableau]

    def smooth_beat(self, params, smoothing, y0, ts, adjoint):
        sol = rosenbrock.solve(
            lambda t, y: vector_field(t, y, params, "smooth", smoothing), 0.0, params.period,
            y0, ts, rtol=self.rtol, atol=self.atol, max_steps=self.max_steps,
            sparsity=sparsity_of(layout_of(params)), method=self.tableau,
        )  # fmt: skip
        return sol.y, sol.ys, sol.steps, sol.ok

    def exact_segment(self, params, ts, adjoint):
        period = params.period
        sparsity = sparsity_of(layout_of(params))

        def segment(tau, y, modes, h):
            sol = rosenbrock.solve(
                lambda t, y: vector_field(t, y, params, "exact", None, modes), tau, period, y,
                ts, rtol=self.rtol, atol=self.atol, max_steps=self.max_steps, h0=h,
                sparsity=sparsity, method=self.tableau,
                event=lambda t, y: jnp.min(event_conditions(t, y, params, modes)),
            )  # fmt: skip
            h_next = jnp.where(sol.h > 0, sol.h, h)
            return sol.t, sol.y, sol.ys, sol.steps, sol.ok, sol.event, h_next

        return segment


class Rodas4(_Rosenbrock):
    """Adaptive Rodas4 (`cvsjax.solve.rosenbrock`), both valve laws (the exact law segment by
    segment between valve events, each located on the event step's continuous extension).

    **Fields:** `rtol`, `atol`: step-size controller tolerances (states in ml, ml/s, cm^2,
    cm^2/s); `max_steps`: steps (accepted and rejected) allowed per beat (per event segment
    for the exact law).
    """

    tableau: ClassVar[rosenbrock.Tableau] = rosenbrock.RODAS4


class Ros34PW2(_Rosenbrock):
    """ROS34PW2 (`cvsjax.solve.rosenbrock.ROS34PW2`), a Rosenbrock-W method of order 3, both
    valve laws. Its derivatives (`jax.jvp`, `jacfwd`, the steady state's rules) are the
    forward sensitivity equations integrated with each step's own stage matrix: first
    derivatives of the vector field only, where `Rodas4`'s tangents also differentiate the
    Jacobian inside every step.

    **Fields:** as `Rodas4`'s.
    """

    tableau: ClassVar[rosenbrock.Tableau] = rosenbrock.ROS34PW2


@jax.custom_jvp
def _native_beat(params, smoothing, y0, ts, solver):
    """`NativeRodas4`'s beat (`cvsjax.solve.native`, imported here: numba only when asked for)."""
    native = _native()
    return native.solve_beat(params, smoothing, y0, ts, solver.rtol, solver.atol,
                             solver.max_steps)  # fmt: skip


def _native():
    try:
        from . import native
    except ModuleNotFoundError as err:
        raise ModuleNotFoundError(
            f"solver = NativeRodas4 needs numba ({err}): pip install -c constraints.txt -e "
            "'.[native]'"
        ) from None
    return native


def _native_beat_jvp(primals, tangents):
    """The native beat and its native derivatives (`cvsjax.solve.native.beat_jacobian`: the
    exact derivatives of the discrete Rodas4 steps, the step sizes held, as `Rodas4`'s) along
    every live input (a leaf of the parameters or the smoothing widths, y0, ts), contracted
    with the tangents: linear in them, so that `jax.grad` transposes it."""
    native = _native()
    params, smoothing, y0, ts, solver = primals
    d_tree, dy0, dts = (params, smoothing), tangents[2], tangents[3]
    leaves, t_leaves, live = live_leaves((params, smoothing), (tangents[0], tangents[1]))
    y0_live, ts_live = (not isinstance(t, SymbolicZero) for t in (dy0, dts))
    n = jnp.shape(y0)[-1]
    paths = [f"{owner}{jax.tree_util.keystr(k)}"
             for owner, tree in zip(("params", "smoothing"), d_tree)
             for k, _ in jax.tree_util.tree_leaves_with_path(tree)]  # fmt: skip
    for i in live:
        if jnp.ndim(leaves[i]):
            raise ValueError(
                f"NativeRodas4 differentiates one set of parameters at a time: the leaf "
                f"{paths[i]} has shape {jnp.shape(leaves[i])}, expected a scalar; for a batch, "
                "take the derivative of one member and jax.vmap it"
            )

    def packed(values):
        return native.pack(*with_leaves(d_tree, live, values))

    values = [leaves[i] for i in live]
    (d_sc, d_walls, d_valves) = jax.jacfwd(packed)(values) if live else ((), (), ())
    rows = []  # the directions: e_i of y0 (if live), then one per live leaf
    for k in range(len(live)):
        rows.append((jnp.zeros((1, n)), *(x[k][None] for x in (d_sc, d_walls, d_valves))))
    sc, walls, valves = native.pack(params, smoothing)
    if y0_live:
        rows.insert(0, (jnp.eye(n), jnp.zeros((n, *sc.shape)), jnp.zeros((n, *walls.shape)),
                        jnp.zeros((n, *valves.shape))))  # fmt: skip
    if rows:
        directions = [jnp.concatenate([r[j] for r in rows]) for j in range(4)]
    else:
        directions = [jnp.zeros((0, n)), jnp.zeros((0, *sc.shape)), jnp.zeros((0, *walls.shape)),
                      jnp.zeros((0, *valves.shape))]  # fmt: skip
    out, (j_y1, j_ys, rates) = native.beat_jacobian(
        params, smoothing, y0, ts, solver.rtol, solver.atol, solver.max_steps, directions
    )
    coefficients = [jnp.ravel(jnp.asarray(t_leaves[i])) for i in live]
    if y0_live:
        coefficients.insert(0, dy0)
    if coefficients:
        c = jnp.concatenate(coefficients)
        dy1, dys = c @ j_y1, jnp.tensordot(c, j_ys, axes=1)
    else:
        dy1, dys = jnp.zeros_like(out[0]), jnp.zeros_like(out[1])
    if ts_live:
        dys = dys + rates * dts[..., None]
    no_tangent = [np.zeros(jnp.shape(x), jax.dtypes.float0) for x in out[2:]]
    return out, (dy1, dys, *no_tangent)


_native_beat.defjvp(_native_beat_jvp, symbolic_zeros=True)


class NativeRodas4(Integrator):
    """The same Rodas4, compiled to native code (`cvsjax.solve.native`, numba; the `native`
    extra), smooth valve law only: a beat is one `jax.pure_callback`, ~4-7x faster than the
    XLA step (docs/numerics.md section 2.7). jit and vmap go through it (a vmapped batch's
    lanes are split over the process's cores). Derivatives (`jax.jvp`, `jacfwd`, `grad`,
    through one beat or `steady_state`) are native too: the forward tangents integrated
    beside the state, the exact derivative of the discrete steps as `Rodas4`'s (docs/
    numerics.md section 2.7).

    **Fields:** as `Rodas4`'s.
    """

    events: ClassVar[bool] = False

    def smooth_beat(self, params, smoothing, y0, ts, adjoint):
        return _native_beat(params, smoothing, y0, ts, self)

    def exact_segment(self, params, ts, adjoint):
        raise ValueError(NO_EVENTS.format(type(self).__name__))


class Kvaerno5(Integrator):
    """diffrax's Kvaerno5 (ESDIRK, full Newton) with a PID step-size controller; the exact
    law runs it segment by segment between valve events located by diffrax
    (`cvsjax.solve.integrate`). Slower than `Rodas4` on this model (docs/numerics.md section 2).
    Saves at increasing times only (the beat's default grid).

    **Fields:** `rtol`, `atol`: controller (and Newton) tolerances; `max_steps`: steps
    allowed per solve (per event segment for the exact law).
    """

    any_save_times: ClassVar[bool] = False

    def diffrax_solver(self):
        newton = optx.Newton(rtol=self.rtol, atol=self.atol)  # tighter never converges at 1e-9
        return diffrax.Kvaerno5(root_finder=newton)

    def controller(self):
        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)

    def smooth_beat(self, params, smoothing, y0, ts, adjoint):
        period = params.period
        term = diffrax.ODETerm(lambda t, y, _: vector_field(t, y, params, "smooth", smoothing))
        sol = diffrax.diffeqsolve(
            term, self.diffrax_solver(), 0.0, period, 1e-4 * period, y0,
            saveat=diffrax.SaveAt(ts=ts), stepsize_controller=self.controller(),
            max_steps=self.max_steps, throw=False, adjoint=adjoint,
        )  # fmt: skip
        ok = sol.result == diffrax.RESULTS.successful
        return sol.ys[-1], sol.ys, sol.stats["num_steps"], ok

    def exact_segment(self, params, ts, adjoint):
        period = params.period
        term = diffrax.ODETerm(lambda t, y, modes: vector_field(t, y, params, "exact", None, modes))
        event = diffrax.Event(
            lambda t, y, args, **_: jnp.min(event_conditions(t, y, params, args)),
            root_finder=optx.Bisection(rtol=1e-12, atol=1e-9, flip=True),  # decreasing;
            # an explicit flip skips the bracket check that batched dead lanes (vmap) would
            # fail
            direction=False,
        )
        integrator, controller = self.diffrax_solver(), self.controller()

        def segment(tau, y, modes, h):
            sol = diffrax.diffeqsolve(
                term, integrator, tau, period, SEGMENT_H0 * period, y, args=modes,
                saveat=diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=jnp.clip(ts, tau, period)),
                                            diffrax.SubSaveAt(t1=True)]),
                stepsize_controller=controller, event=event, max_steps=self.max_steps,
                throw=False, adjoint=adjoint,
            )  # fmt: skip
            hit = sol.result == diffrax.RESULTS.event_occurred
            ok = hit | (sol.result == diffrax.RESULTS.successful)
            return sol.ts[1][0], sol.ys[1][0], sol.ys[0], sol.stats["num_steps"], ok, hit, h

        return segment


NO_EVENTS = (
    "solver = {} runs the smooth valve law only (it has no events): use cvsjax.Rodas4(...) "
    "for the exact law"
)

Solver = Integrator
"""The integrators a beat accepts: any `Integrator` (`Rodas4`, `Ros34PW2`, `NativeRodas4`,
`Kvaerno5`)."""

INTEGRATORS = {"rodas4": Rodas4, "native": NativeRodas4}
"""The integrators a command line or a sweep config names (`--integrator`, `integrator =`)."""


def named(integrator: str, **fields) -> Rodas4 | NativeRodas4:
    """The integrator called `integrator` (a key of `INTEGRATORS`) with `fields`."""
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator = {integrator!r}: expected one of {', '.join(INTEGRATORS)}")
    return INTEGRATORS[integrator](**fields)


INTEGRATOR_ENV = "CVSJAX_INTEGRATOR"
"""The one switch of the smooth law's default integrator: "native" or "rodas4" (a key of
`INTEGRATORS`), for every command and API that integrates without a `solver`; unset: as
`default_integrator` says."""


def _native_is_at_hand() -> bool:
    """numba can be imported and JAX computes on the CPU (a callback on an accelerator
    would copy every beat to the host and back)."""
    import importlib.util

    return importlib.util.find_spec("numba") is not None and jax.default_backend() == "cpu"


def default_integrator(valve_law: str) -> str:
    """The default integrator's name (a key of `INTEGRATORS`): "rodas4" for the exact law
    (events); for the smooth law `CVSJAX_INTEGRATOR` (`INTEGRATOR_ENV`), or if unset
    "native" on the CPU where numba is installed (a dependency), else "rodas4".

    On the CPU "native" runs the forward solves several times faster (RESULTS "native"), a
    recording's fit about twice as fast and a Jacobian alone at about the XLA one's cost
    (RESULTS "fit", "record", "native_derivatives"). A compiled program that holds its
    callback is not kept in JAX's persistent compilation cache: each process compiles it
    again, so a warm command line gains less (RESULTS "fit"). "rodas4" keeps everything
    in XLA: for accelerators, and wherever a program must be cached or exported whole."""
    check_valve_law(valve_law)
    if valve_law == "exact":
        return "rodas4"
    choice = os.environ.get(INTEGRATOR_ENV)
    if not choice:
        return "native" if _native_is_at_hand() else "rodas4"
    if choice not in INTEGRATORS:
        raise ValueError(f"{INTEGRATOR_ENV} = {choice!r}: expected one of "
                         f"{', '.join(INTEGRATORS)}")  # fmt: skip
    return choice


def default_solver(valve_law: str) -> Solver:
    """The default integrator of `valve_law` (`default_integrator`) at its default settings."""
    return INTEGRATORS[default_integrator(valve_law)]()


def check_valve_law(valve_law: str) -> None:
    if valve_law not in VALVE_LAWS:
        raise ValueError(f"valve_law = {valve_law!r}: expected one of {VALVE_LAWS}")


def resolve(solver: Solver | None, valve_law: str) -> Solver:
    """`solver`, or the law's default; `ValueError` for anything but an integrator."""
    if solver is None:
        return default_solver(valve_law)
    check_valve_law(valve_law)
    if not isinstance(solver, Integrator):
        raise ValueError(
            f"solver = {solver!r}: expected a cvsjax.solve.solver.Integrator: cvsjax.Rodas4(...), "
            "cvsjax.Ros34PW2(...), cvsjax.NativeRodas4(...) or cvsjax.Kvaerno5(...)"
        )
    if valve_law == "exact" and not solver.events:
        raise ValueError(NO_EVENTS.format(type(solver).__name__))
    return solver


def with_tolerance(solver: Solver, rtol, atol=None) -> Solver:
    """A copy of `solver` with new tolerances (`atol` defaults to `rtol`); traceable."""
    atol = rtol if atol is None else atol
    return eqx.tree_at(lambda s: (s.rtol, s.atol), solver, (_tolerance(rtol), _tolerance(atol)))


__all__ = ["Integrator", "Rodas4", "Ros34PW2", "NativeRodas4", "Kvaerno5", "Solver",
           "default_solver", "default_integrator", "INTEGRATOR_ENV",
           "resolve", "with_tolerance", "VALVE_LAWS", "INTEGRATORS", "named", "sparsity_of",
           "SEGMENT_H0"]  # fmt: skip
