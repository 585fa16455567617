"""How a fit stops: `FIT_RESULTS` extends `cvsjax.solve.results.RESULTS` (as `optimistix.RESULTS`
extends `lineax.RESULTS`) with the ways a fit ends besides "converged", and `classify` is
the one rule that names a fitted row's outcome: `fit` (its best start) and `fit_cohort`
(every patient) both use it.
"""

from __future__ import annotations

from typing import NamedTuple

from cvsjax.solve.results import RESULTS, STEADY_RESULT_NAMES


class FIT_RESULTS(RESULTS):
    """Outcome of a fit (a fit returns `FIT_OUTCOMES`; the steady-state items are inherited)."""

    max_iter = "not converged within max_iter iterations (the last iterate is reported)"
    failed = (
        "the fit could not proceed: the steady state at the start failed, every trial step "
        "failed, or every trial step was rejected until the damping reached its cap"
    )
    misfit = (
        "the optimizer converged, but the residuals are far above the data's stated noise "
        "(or, with none stated, above a tenth of a signal's range): a misfit, not an answer"
    )


FIT_RESULT_NAMES = (*STEADY_RESULT_NAMES, "max_iter", "failed", "misfit")
"""Every name of `FIT_RESULTS`, in order (for `cvsjax.solve.results.names_of`)."""
FIT_OUTCOMES = ("converged", "max_iter", "failed", "misfit")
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


MISFIT_RATIO = 3.0
"""A converged fit whose residual RMS on a signal exceeds this multiple of the signal's
stated noise std is a misfit."""
MISFIT_FRACTION = 0.1
"""With no noise stated, a residual RMS above this fraction of a signal's range is a misfit."""


STRUCTURE_LIMIT = 0.3
"""A converged fit whose weighted residuals of a signal have a lag-1 autocorrelation within
beats above this is a misfit: what is left is a curve the model cannot make, not noise
(docs/numerics.md 8.3 says how it was calibrated)."""


def misfit(outcome: Outcome, rms: dict, stated_noise: dict, ranges: dict,
           structure: dict | None = None) -> Outcome:  # fmt: skip
    """`outcome`, or "misfit" when it converged with a signal's residual RMS (`rms`: name ->
    [unit]) above `MISFIT_RATIO` x its stated noise std (`stated_noise`), or, with none
    stated, above `MISFIT_FRACTION` x its range (`ranges`: max - min of its data), or with
    a signal of stated noise whose residuals are structured (`structure`:
    `identification.fitting.uncertainty.residual_structure`; lag-1 autocorrelation above
    `STRUCTURE_LIMIT`)."""
    if outcome.result != "converged":
        return outcome
    bad = []
    for s, stat in (structure or {}).get("signals", {}).items():
        # only where the noise is stated: without it the residuals' size is unknown, and
        # a fit of noise-free curves leaves the integrators' smooth error, correlated
        if s in stated_noise and stat["lag1"] > STRUCTURE_LIMIT:
            bad.append(f"{s}: residuals correlated from sample to sample (lag-1 "
                       f"autocorrelation {stat['lag1']:.2f} > {STRUCTURE_LIMIT:g}): a "
                       "curve the model does not make")  # fmt: skip
    for s, value in rms.items():
        if s in stated_noise and value > MISFIT_RATIO * stated_noise[s]:
            bad.append(f"{s}: residual RMS {value:.3g} is {value / stated_noise[s]:.1f}x the "
                       f"stated noise {stated_noise[s]:.3g}")  # fmt: skip
        elif s not in stated_noise and s in ranges and value > MISFIT_FRACTION * ranges[s]:
            bad.append(f"{s}: residual RMS {value:.3g} is {value / ranges[s]:.0%} of the "
                       f"signal's range {ranges[s]:.3g} (no noise stated)")  # fmt: skip
    if not bad:
        return outcome
    return Outcome("misfit", "; ".join(bad))


__all__ = [
    "FIT_RESULTS", "FIT_RESULT_NAMES", "FIT_OUTCOMES", "DAMPING_CAP", "Outcome", "classify",
    "MISFIT_RATIO", "MISFIT_FRACTION", "STRUCTURE_LIMIT", "misfit",
]  # fmt: skip
