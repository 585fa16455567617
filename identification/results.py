"""How a fit stops: `FIT_RESULTS` extends `cvsjax.results.RESULTS` (as `optimistix.RESULTS`
extends `lineax.RESULTS`) with the ways a fit ends besides "converged", and `classify` is
the one rule that names a fitted row's outcome: `fit` (its best start) and `fit_cohort`
(every patient) both use it.
"""

from __future__ import annotations

from typing import NamedTuple

from cvsjax.results import RESULTS, STEADY_RESULT_NAMES


class FIT_RESULTS(RESULTS):
    """Outcome of a fit (a fit returns `FIT_OUTCOMES`; the steady-state items are inherited)."""

    max_iter = "not converged within max_iter iterations (the last iterate is reported)"
    failed = (
        "the fit could not proceed: the steady state at the start failed, every trial step "
        "failed, or every trial step was rejected until the damping reached its cap"
    )


FIT_RESULT_NAMES = (*STEADY_RESULT_NAMES, "max_iter", "failed")
"""Every name of `FIT_RESULTS`, in order (for `cvsjax.results.names_of`)."""
FIT_OUTCOMES = ("converged", "max_iter", "failed")
"""The names a fit's `result` takes."""
DAMPING_CAP = 1e12
"""Levenberg-Marquardt damping at which a row gives up (every step rejected)."""


class Outcome(NamedTuple):
    """A fitted row's `result` (a name of `FIT_OUTCOMES`) and `detail` (why; "" if converged)."""

    result: str
    detail: str


def classify(*, converged, done, max_iter, first_ok=True, iterations=0, trial_failures=0,
             finite=True) -> Outcome:  # fmt: skip
    """The outcome of one fitted row: `first_ok` (steady state and Jacobian at the start
    finite), `iterations` and `trial_failures` (trials whose steady state failed) of the
    last stage, `converged` (the convergence test passed), `done` (the row stopped before
    `max_iter`), `finite` (its final loss is finite)."""
    if not first_ok:
        return Outcome("failed", "the steady state (or its Jacobian) at the start failed")
    if trial_failures == iterations > 0:
        return Outcome("failed", "every trial step failed (no periodic steady state)")
    if converged:
        return Outcome("converged", "")
    if not finite:
        return Outcome("failed", "no finite loss at the last iterate (its steady state failed)")
    if not done:
        return Outcome("max_iter", f"not converged in {max_iter} iterations")
    return Outcome("failed", "every trial step was rejected until the damping reached 1e12")


__all__ = ["FIT_RESULTS", "FIT_RESULT_NAMES", "FIT_OUTCOMES", "DAMPING_CAP", "Outcome", "classify"]
