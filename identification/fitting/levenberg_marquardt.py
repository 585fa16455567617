"""Levenberg-Marquardt over a batch of rows (starts sharing a dataset, or patients), with
its state saved to a checkpoint after every iteration so that a stopped fit resumes bit
for bit.

The rows' residuals and Jacobians are one vmapped call each (`identification.fitting.problem.
batched`); the damped normal equations are solved on the host, per row. The residuals the
loop keeps are always those of the plain residual call: the derivative pass computes its
own, which for chained beats differ by round-off (its program takes other steps), and the
loss that accepts a step and the gradient must be of one residual vector.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

import cvsjax
from cvsjax.files import atomic_write

from .problem import STARTS, BatchAxes, batched
from .results import DAMPING_CAP, Outcome, classify

NOISE_FLOOR = 1e-6
"""Relative change of the loss below which two evaluations cannot be told apart: a
steady state at tol 1e-6 moves a recording's loss by ~2e-8 to 4e-7 of itself between
evaluations at one point (the flat phase of a chained fit: docs/numerics.md 8.1)."""
COUNTS = ("iterations", "trial_failures", "gradient_failures", "accepted")
"""Per-row counters of the loop (saved as `count_NAME` in a checkpoint)."""


@dataclasses.dataclass(frozen=True)
class RowInfo:
    """Per row of a Levenberg-Marquardt run (the row is each array's first axis)."""

    first_ok: np.ndarray
    """(rows,) bool: the steady state and Jacobian at the start were finite."""
    iterations: np.ndarray
    """(rows,) int: iterations while the row was active (one trial each)."""
    trial_failures: np.ndarray
    """(rows,) int: trials with non-finite residuals (the steady state failed)."""
    gradient_failures: np.ndarray
    """(rows,) int: accepted trials rejected for a non-finite Jacobian."""
    accepted: np.ndarray
    """(rows,) int: accepted trials."""
    lam: np.ndarray
    """(rows,) the damping at the end (dimensionless)."""
    done: np.ndarray
    """(rows,) bool: the row stopped (converged, or its damping reached the cap)."""
    converged: np.ndarray
    """(rows,) bool: the convergence test passed."""
    r: np.ndarray
    """(rows, residuals) at the returned u (NaN for a row whose first steady state failed)."""
    jac: np.ndarray
    """(rows, residuals, unknowns) dr/du there."""

    def outcome(self, i: int, max_iter: int) -> Outcome:
        """Row `i`'s result and detail (`identification.fitting.results.classify`)."""
        return classify(
            first_ok=bool(self.first_ok[i]), iterations=int(self.iterations[i]),
            trial_failures=int(self.trial_failures[i]), converged=bool(self.converged[i]),
            done=bool(self.done[i]), max_iter=max_iter,
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Run:
    """What a solver run returns, per row: `us` (rows, unknowns), `ys` (rows, states) the
    steady states at `us`, `losses` (rows,) 0.5 sum r^2, `converged` (rows,) bool;
    `iterations` the iteration counter after the run (it counts on from the previous
    stage's); `info` the Levenberg-Marquardt loop's `RowInfo` (None for other solvers)."""

    us: np.ndarray
    ys: jax.Array
    losses: np.ndarray
    iterations: int
    converged: np.ndarray
    info: RowInfo | None = None


def best_loss(losses) -> float:
    """The best finite loss over the rows (NaN if none)."""
    finite = np.isfinite(losses)
    return float(np.min(losses[finite])) if finite.any() else float("nan")


def record_best(history, progress, it, losses, done):
    """Append the best finite loss over the rows to `history`; print a progress line."""
    best = best_loss(losses)
    history.append(best)
    if progress:
        sys.stderr.write(
            f"  iteration {it:3d}  loss {best:.6e}  converged {int(np.sum(done))}/{len(done)}\n"
        )
        sys.stderr.flush()


def call_rows(fn, axes: BatchAxes, problem, us, y_guess, observations, smoothing, active):
    """`fn(problem, us, y_guess, observations, smoothing)`, batched over `axes`, with every
    inactive row a copy of the first active one (its outputs are the copy's: discard
    them). Rows of a vmapped loop all wait for the slowest, and a row whose steady state
    fails would run it to `max_beats` in every call; a copy costs what the active row costs."""
    n = us.shape[0]
    inputs = (problem, jnp.asarray(us), y_guess, observations, smoothing)
    if active.all() or not active.any():
        return fn(*inputs)
    idx = np.where(active, np.arange(n), np.flatnonzero(active)[0])

    def rows(tree, axis):
        return tree if axis is None else jax.tree.map(lambda x: jnp.asarray(x)[idx], tree)

    return fn(*(rows(x, axis) for x, axis in zip(inputs, axes)))


def _first_point(calls, axes, problem, us, ys, observations, sm):
    """Residuals and Jacobian at the starts: (ys, r, jac, losses, ok)."""
    n = us.shape[0]
    every = np.ones(n, bool)
    r0, (y0, ok0) = call_rows(calls.residuals, axes, problem, us, ys, observations, sm, every)
    r0 = np.asarray(r0)
    ok = np.asarray(ok0) & np.isfinite(r0).all(axis=1)
    ys = jnp.where(jnp.asarray(ok)[:, None], y0, ys)
    if ok.any():
        r_jac, jac, (y_star, ok_jac) = call_rows(
            calls.jacobian, axes, problem, us, ys, observations, sm, ok
        )
        r, jac = r0, np.asarray(jac)  # the residuals of the plain pass (module docstring)
        finite = np.isfinite(r_jac).all(axis=1) & np.isfinite(jac).all(axis=(1, 2))
        ok &= np.asarray(ok_jac) & finite
        ys = jnp.where(jnp.asarray(ok)[:, None], y_star, ys)
    else:
        r, jac = r0, np.full((n, r0.shape[1], us.shape[1]), np.nan)
    r = np.where(ok[:, None], r, np.nan)  # a failed (or copied) row carries nothing
    jac = np.where(ok[:, None, None], jac, np.nan)
    losses = np.where(ok, 0.5 * np.sum(np.where(ok[:, None], r, 0.0) ** 2, axis=1), np.inf)
    return ys, r, jac, losses, ok


def run_levenberg_marquardt(
    problem, us, ys, observations, smoothing, *, max_iter, rtol, progress=False, history=None,
    it0=0, axes: BatchAxes = STARTS, record=record_best, save=None, resume=None,
) -> Run:  # fmt: skip
    """Levenberg-Marquardt with Marquardt's diagonal scaling, one problem per row of `us`.

    The rows are starts that share one dataset (`axes` = `STARTS`: `problem` and
    `observations` unbatched) or, with other `axes`, e.g. `PATIENTS`, each with its own
    base parameters and data (batched along axis 0 where `axes` says); `ys` are the rows'
    warm starts, `smoothing` the valve law's widths.
    Per iteration: residuals at the trial point (a warm-started steady state); the
    Jacobian (jax.jacfwd, all columns in one pass) only where the trial was accepted. The
    first Jacobian starts from the steady state of a first residual call at the same
    point (the same state, so the same result): a row whose steady state fails is known
    before any Jacobian, and the cold start's beats run in the cheaper program (on a busy
    2-core machine the Jacobian's ran them up to ~15x slower). A trial with a non-finite
    residual (the steady state failed) is rejected like one that raises the loss, and so is
    an accepted trial whose Jacobian is not finite; a row
    whose first steady state fails is abandoned, and a finished row is not computed again
    (its lane copies an active row's). Converged when the step is below `rtol` (u is
    log-scaled: relative), the loss stops falling (relative change < 1e-12), the step's
    predicted reduction is below 1e-10 of the loss, or the loop sits at the loss's noise
    floor: a rejected trial raised the loss by less than `NOISE_FLOOR` of it and by more
    than the step's predicted reduction.

    `record(history, progress, it, losses, done)` is called after each iteration, then
    `save(state)` (a dict of arrays: the whole loop state); `resume=state` goes on from a
    saved state exactly as the run that saved it would have. The returned `Run.info`
    holds the rows' `RowInfo`, with the residuals and Jacobian at the returned `us`.
    """
    calls = batched(axes)
    history = [] if history is None else history
    us = np.asarray(us, float)
    n = us.shape[0]
    if resume is not None:  # the saved loop state: the run goes on as if never stopped
        keys = ("us", "r", "jac", "losses", "lam", "done", "ok")
        us, r, jac, losses, lam, done, ok = (np.asarray(resume[k]) for k in keys)
        ys = jnp.asarray(resume["ys"])
        counts = {k: np.asarray(resume[f"count_{k}"]) for k in COUNTS}
        it, left = int(resume["it"]), 0 if done.all() else int(resume["left"])
    else:
        ys, r, jac, losses, ok = _first_point(calls, axes, problem, us, ys, observations, smoothing)
        lam = np.full(n, 1e-3)
        done = ~ok  # a row whose first steady state fails is abandoned
        counts = {k: np.zeros(n, int) for k in COUNTS}
        it, left = it0, max_iter
    for _ in range(left):
        left -= 1
        active = ~done
        a = np.einsum("bij,bik->bjk", jac, jac)
        g = np.einsum("bij,bi->bj", jac, np.where(np.isfinite(r), r, 0.0))
        diag = np.maximum(np.diagonal(a, axis1=1, axis2=2), 1e-12)
        step = np.zeros_like(us)
        for b in range(n):
            if not done[b]:
                m = a[b] + lam[b] * np.diag(diag[b])
                step[b] = -np.linalg.lstsq(m, g[b], rcond=None)[0]
        # Gauss-Newton's predicted loss reduction of the step: ~0 at a minimum
        predicted = -np.einsum("bj,bj->b", g, step) - 0.5 * np.einsum("bj,bjk,bk->b", step, a, step)
        trial = us + step
        if active.any():
            r_try, (y_try, ok_try) = call_rows(
                calls.residuals, axes, problem, trial, ys, observations, smoothing, active
            )
            r_try = np.asarray(r_try)
            ok_try = np.asarray(ok_try) & np.isfinite(r_try).all(axis=1)
        else:
            r_try, y_try, ok_try = np.full_like(r, np.nan), ys, np.zeros(n, bool)
        loss_try = np.where(
            ok_try, 0.5 * np.sum(np.where(ok_try[:, None], r_try, 0.0) ** 2, axis=1), np.inf
        )
        accept = ~done & ok_try & (loss_try <= losses)
        gain = np.subtract(losses, loss_try, out=np.zeros(n), where=accept)  # no inf - inf
        bad_gradient = np.zeros(n, bool)
        if accept.any():
            y_new = jnp.where(jnp.asarray(accept)[:, None], y_try, ys)
            u_new = np.where(accept[:, None], trial, us)
            r_jac, jac_new, _ = call_rows(
                calls.jacobian, axes, problem, u_new, y_new, observations, smoothing, accept
            )
            r_new, jac_new = np.where(np.isfinite(r_jac), r_try, np.nan), np.asarray(jac_new)
            finite = np.isfinite(r_new).all(axis=1) & np.isfinite(jac_new).all(axis=(1, 2))
            bad_gradient = accept & ~finite
            accept &= finite  # a non-finite Jacobian rejects the step: nothing of it is kept
            ys = jnp.where(jnp.asarray(accept)[:, None], y_new, ys)
            us = np.where(accept[:, None], u_new, us)
            r = np.where(accept[:, None], r_new, r)
            jac = np.where(accept[:, None, None], jac_new, jac)
            losses = np.where(accept, loss_try, losses)
        small = np.max(np.abs(step), axis=1) < rtol
        flat = accept & (gain <= 1e-12 * losses)
        lam = np.where(accept, np.maximum(lam / 3.0, 1e-12), np.minimum(lam * 4.0, DAMPING_CAP))
        counts["iterations"] += active
        counts["trial_failures"] += active & ~ok_try
        counts["gradient_failures"] += bad_gradient
        counts["accepted"] += accept
        # a tiny step (or predicted reduction) is convergence only if its trial could be
        # evaluated: one that fails only because damping shrank it is not
        stalled = ok_try & ~bad_gradient & (small | (predicted <= 1e-10 * losses))
        # at the noise floor: a rejected trial that lost less than the floor, more than the
        # model predicted it would gain (steady states at their tolerance move the loss by
        # that much from one evaluation to the next: trials only walk the noise from here)
        worse = loss_try - losses
        noise = ok_try & ~accept & (worse <= NOISE_FLOOR * losses) & (predicted < worse)
        stalled |= noise
        done = done | stalled | flat | (lam >= DAMPING_CAP)
        it += 1
        if save is not None:  # before the progress line: a line seen is an iteration saved
            save(dict(us=us, ys=np.asarray(ys), r=r, jac=jac, losses=losses, lam=lam, done=done,
                      ok=ok, it=it, left=left, history=np.asarray([*history, best_loss(losses)]),
                      **{f"count_{k}": v for k, v in counts.items()}))  # fmt: skip
        record(history, progress, it, losses, done)
        if done.all():
            break
    converged = np.isfinite(losses) & done & (lam < DAMPING_CAP)
    info = RowInfo(first_ok=ok, **counts, lam=lam, done=done, converged=converged, r=r, jac=jac)
    return Run(us=us, ys=ys, losses=losses, iterations=it, converged=converged, info=info)


# --- checkpoints ------------------------------------------------------------------------


def fingerprint(*parts) -> str:
    """A digest of what a fit is (its problem first, then data, settings, starts): a
    checkpoint of another fit is refused."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(parts):
        digest.update(np.asarray(leaf).tobytes() if not isinstance(leaf, str) else leaf.encode())
    digest.update(repr(parts[0].names).encode())
    digest.update(f"jax {jax.__version__} cvsjax {cvsjax.__version__}".encode())  # the code too
    return digest.hexdigest()


def save_checkpoint(path, key: str, stage: int, state: dict) -> None:
    """Write the loop `state` of stage `stage` of the fit `key` to `path` (.npz), atomically."""

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, key=key, stage=stage, **state)

    atomic_write(path, write)


def load_checkpoint(path, key: str) -> dict | None:
    """The saved loop state of the fit `key` (with its `stage`), or None if there is no
    checkpoint yet."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as f:
            state = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError) as err:
        raise ValueError(f"fit: checkpoint {path} cannot be read ({err}); remove it") from None
    if str(state.get("key")) != key:
        raise ValueError(f"fit: checkpoint {path} belongs to another fit (data, parameters or "
                         "settings differ); remove it or choose another file")  # fmt: skip
    return state


__all__ = [
    "COUNTS", "RowInfo", "Run", "best_loss", "record_best", "call_rows",
    "NOISE_FLOOR", "run_levenberg_marquardt", "fingerprint", "save_checkpoint", "load_checkpoint",
]  # fmt: skip
