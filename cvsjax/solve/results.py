"""One vocabulary of outcomes, in the style of `diffrax.RESULTS` and `optimistix.RESULTS`.

Traced code (the steady state inside `jit`/`vmap`) returns `RESULTS` items; host-side
results (`Solution.result`, a cohort row's `status`, a fit's `result`) carry the item's
name, a plain string such as "converged". `classify` is the one rule that turns what the
steady-state iteration saw into a result, and `with_physical_check` applies the one range
check of a steady beat (`cvsjax.model.metrics.physical`): `cvsjax.simulate`, cohorts and fits
all use them, so the same inputs get the same result everywhere.
`identification.fitting.results.FIT_RESULTS` extends `RESULTS` with the ways a fit stops.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np


class RESULTS(eqx.Enumeration):
    """Outcome of a steady-state simulation (names are the host-side strings)."""

    converged = "converged: the beat changes its start state by less than tol"
    max_beats = "not steady within the beat limit (the last beat's values are reported)"
    solver_failure = (
        "the integrator failed (step limit, collapsed step size) or a state was not finite"
    )
    invalid_parameters = "a parameter value outside the model's ranges (not simulated)"
    nonphysical = (
        "steady, but a chamber volume <= 0 or a valve aperture outside [0, its Amax] in the beat"
    )


STEADY_RESULT_NAMES = (
    "converged", "max_beats", "solver_failure", "invalid_parameters", "nonphysical",
)  # fmt: skip
"""Every name of `RESULTS`, in order."""


def names_of(item, enumeration=RESULTS, names=STEADY_RESULT_NAMES):
    """The name (str) of a concrete `enumeration` item, or an array of names for a batch."""
    hits = [np.asarray(item == getattr(enumeration, name)) for name in names]
    out = np.full(hits[0].shape, "", dtype=object)
    for name, hit in zip(names, hits):
        out = np.where(hit, name, out)
    return str(out) if out.ndim == 0 else out.astype(str)


def classify(converged, succeeded) -> RESULTS:
    """The result of a steady-state iteration (traceable, batchable): `converged` if it
    converged, `solver_failure` if no beat succeeded (the start state itself fails),
    `max_beats` otherwise."""
    failed = RESULTS.where(succeeded, RESULTS.max_beats, RESULTS.solver_failure)
    return RESULTS.where(converged, RESULTS.converged, failed)


def with_physical_check(result: RESULTS, physical) -> RESULTS:
    """`nonphysical` where a converged beat is not `physical` (traceable)."""
    return RESULTS.where((result == RESULTS.converged) & ~jnp.asarray(physical),
                         RESULTS.nonphysical, result)  # fmt: skip


__all__ = ["RESULTS", "STEADY_RESULT_NAMES", "names_of", "classify", "with_physical_check"]
