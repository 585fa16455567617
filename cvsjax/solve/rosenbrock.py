"""A lean adaptive Rosenbrock integrator (Rodas4) for small stiff systems.

Why not diffrax here: a Kvaerno5 step through diffrax/optimistix/lineax costs ~190 us on
this 12-state model, of which the vector field is ~2 us x 15 evaluations; the rest is
machinery. Rodas4 (Hairer & Wanner, Solving ODEs II, section IV.7; stiffly accurate,
order 4 with an embedded order-3 error estimate and a continuous order-3 extension) needs
per step one Jacobian (forward mode, all 12 columns at once), one 12x12 LU factorisation
and six linear solves, with no Newton iterations. Written as one `lax.while_loop`, it is
traceable: jit, vmap and forward-mode differentiation (`jax.jvp`, `jax.jacfwd`) go
through it. Reverse mode does not (use the implicit-function-theorem rules of
`cvsjax.solve.steady`). It can stop at an event (`solve(event=...)`, the exact valve law's
switches), located by bisection on the event step's continuous extension.

`solve(method=ROS34PW2)` runs the Rosenbrock-W method ROS34PW2 (order 3) instead, whose
tangents hold each step's W fixed: forward sensitivities from first derivatives only.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

# Rodas4 in the form of Hairer's rodas.f (METH = 1): stage i solves
# (I / (gamma h) - J) k_i = f(t + c_i h, y + sum_j a_ij k_j) + h d_i f_t + sum_j C_ij k_j / h.
GAMMA = 0.25
C = (0.0, 0.386, 0.21, 0.63, 1.0, 1.0)
D = (0.25, -0.1043, 0.1035, -0.3620000000000023e-01, 0.0, 0.0)
A = (
    (),
    (1.544,),
    (0.9466785280815826, 0.2557011698983284),
    (3.314825187068521, 2.896124015972201, 0.9986419139977817),
    (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950),
    (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950, 1.0),
)
CC = (
    (),
    (-5.6688,),
    (-2.430093356833875, -0.2063599157091915),
    (-0.1073529058151375, -9.594562251023355, -20.47028614809616),
    (7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160),
    (8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
     -6.058818238834054),
)  # fmt: skip
DENSE = (
    (10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823,
     1.025137723295662),
    (-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386,
     -6.594389125716872),
)  # fmt: skip
SAFETY, GROW, SHRINK = 0.9, 5.0, 1.0 / 6.0


class Tableau(NamedTuple):
    """A Rosenbrock method in the transformed form of Hairer's rodas.f: stage i solves
    (I / (gamma h) - J) u_i = f(t + c_i h, y + sum_j a_ij u_j) + h d_i f_t
    + sum_j cc_ij u_j / h; y_new = y + sum_i m_i u_i, error estimate sum_i e_i u_i.

    `dense`: rows of the continuous extension over the stages (None: the cubic Hermite
    interpolant of y and f at the step's ends); `error_order`: the embedded estimate's order
    (the controller's exponent is 1 / (error_order + 1)); `frozen`: a W-method, whose tangents
    (jax.jvp, jacfwd) are taken with the step's own W and f_t held fixed: the forward
    sensitivity equations integrated by the same method, first derivatives of f only."""

    gamma: float
    c: tuple
    d: tuple
    a: tuple
    cc: tuple
    m: tuple
    e: tuple
    dense: tuple | None
    error_order: int
    frozen: bool


RODAS4 = Tableau(GAMMA, C, D, A, CC, A[5] + (1.0,), (0.0,) * 5 + (1.0,), DENSE, 3, False)
"""Rodas4: order 4, embedded order 3, its own order-3 continuous extension. Not a W-method:
its tangents differentiate the Jacobian inside each step (freezing it was measured at
0.3-1.6 % gradient error)."""


def _transformed(gamma, alpha, big_gamma, b, b_hat, error_order, frozen):
    """The transformed `Tableau` of a method given in the standard form of Hairer & Wanner
    (IV.7.4): alpha (strictly lower), Gamma (lower, diagonal gamma), weights b, b_hat."""
    alpha, big_gamma = np.asarray(alpha), np.asarray(big_gamma)
    inv = np.linalg.inv(big_gamma)
    a, cc = alpha @ inv, -np.tril(inv, -1)
    s = len(b)
    clean = lambda x: tuple(0.0 if abs(v) < 1e-14 else float(v) for v in x)  # noqa: E731
    rows = tuple(clean(a[i, :i]) for i in range(s)), tuple(clean(cc[i, :i]) for i in range(s))
    m = np.asarray(b) @ inv
    return Tableau(
        gamma, clean(alpha.sum(1)), clean(big_gamma.sum(1)), *rows, clean(m),
        clean(m - np.asarray(b_hat) @ inv), None, error_order, frozen,
    )  # fmt: skip


_G = 0.43586652150845900
ROS34PW2 = _transformed(
    _G,
    [[0, 0, 0, 0],
     [0.87173304301691801, 0, 0, 0],
     [0.84457060015369423, -0.11299064236484185, 0, 0],
     [0, 0, 1.0, 0]],
    [[_G, 0, 0, 0],
     [-0.87173304301691801, _G, 0, 0],
     [-0.90338057013044082, 0.054180672388095326, _G, 0],
     [0.24212380706095346, -1.2232505839045147, 0.54526025533510214, _G]],
    [0.24212380706095346, -1.2232505839045147, 1.5452602553351020, _G],
    [0.37810903145819369, -0.096042292212423178, 0.5, 0.21793326075422950],
    error_order=2,
    frozen=True,
)  # fmt: skip
"""ROS34PW2 (Rang & Angermann 2005, BIT 45:761): a Rosenbrock-W method, order 3 for any
matrix in W (embedded order 2), L-stable, stiffly accurate. Its order conditions are
checked in tests/test_rosenbrock.py."""


def _step(fn, t, y, h, sparsity=None, method=RODAS4):
    """One step of size `h`: returns (y_new, error estimate, dense coefficients)."""
    f0, (f_t, jac) = _value_and_jacobian(fn, t, y, sparsity)
    n = y.shape[-1]
    inverse = inverse_without_pivoting(jnp.eye(n) / (method.gamma * h) - jac)
    if method.frozen:  # the tangents' stage matrix is the step's own (a W-method)
        f_t, inverse = lax.stop_gradient((f_t, inverse))
    ks = []
    for i in range(len(method.m)):
        if i == 0:
            arg_f = f0
        else:
            y_i = y + sum(a * k for a, k in zip(method.a[i], ks))
            arg_f = fn(t + method.c[i] * h, y_i)
        rhs = arg_f + h * method.d[i] * f_t + sum(c * k for c, k in zip(method.cc[i], ks)) / h
        ks.append(inverse @ rhs)
    y_new = y + sum(m * k for m, k in zip(method.m[:-1], ks)) + method.m[-1] * ks[-1]
    y_err = sum(e * k for e, k in zip(method.e, ks) if e != 0.0)
    if method.dense is not None:
        dense = tuple(sum(d * k for d, k in zip(row, ks)) for row in method.dense)
    else:  # cubic Hermite on (y, f) at both ends
        slope = y_new - y
        f1 = fn(t + h, y_new)
        dense = (h * f0 - slope, 2.0 * slope - h * (f0 + f1))
    return y_new, y_err, dense


def _value_and_jacobian(fn, t, y, sparsity=None):
    """f(t, y), df/dt and df/dy by forward mode, all tangents in one pass.

    `sparsity`: a `Sparsity` of [df/dt, df/dy]; structurally orthogonal columns then share
    one tangent (fewer tangents, the same Jacobian)."""
    if sparsity is None:
        (f_t, jac), f0 = jax.jacfwd(lambda t, y: (fn(t, y),) * 2, argnums=(0, 1),
                                    has_aux=True)(t, y)  # fmt: skip
        return f0, (f_t, jac)
    seeds = jnp.asarray(sparsity.seeds, y.dtype)  # (n + 1, colours)

    def tangent(seed):
        return jax.jvp(fn, (t, y), (seed[0], seed[1:]))

    f0, compressed = jax.vmap(tangent, in_axes=1, out_axes=(None, 1))(seeds)
    full = compressed[:, sparsity.colour] * jnp.asarray(sparsity.pattern, y.dtype)
    return f0, (full[:, 0], full[:, 1:])


class Sparsity:
    """A structural pattern (n, n + 1) of [df/dt, df/dy] (True where an entry can be
    nonzero; a superset is safe) and its greedy column colouring."""

    def __init__(self, pattern):
        pattern = np.asarray(pattern, bool)
        colour = np.full(pattern.shape[1], -1)
        rows_of: list[np.ndarray] = []
        for j in range(pattern.shape[1]):
            for c, rows in enumerate(rows_of):
                if not (rows & pattern[:, j]).any():
                    colour[j], rows_of[c] = c, rows | pattern[:, j]
                    break
            else:
                colour[j] = len(rows_of)
                rows_of.append(pattern[:, j].copy())
        self.pattern, self.colour = pattern, colour
        self.seeds = (colour[:, None] == np.arange(len(rows_of))[None, :]).astype(float)


@jax.custom_jvp
def inverse_without_pivoting(w):
    """Inverse of W = I / (gamma h) - J by Gauss-Jordan elimination without pivoting.

    Why: in vmapped batches LAPACK's inverse (one call per lane) took ~40 % of a step;
    this elimination is plain array arithmetic vectorised across lanes (a 64-member chunk
    17 % faster, measured). Why it is safe here: as h shrinks W tends to I / (gamma h),
    whose pivots are exact; on the presets' steady beats for h from 1e-8 to 3 s the
    residual |W W^-1 - I| stayed below 1e-8 (at most ~180x LAPACK's, tests/test_rosenbrock.py).
    A breakdown gives non-finite stages, so a non-finite error estimate: the step is
    rejected and retried smaller, where the pivots are safe.
    """
    n = w.shape[-1]
    aug = jnp.concatenate([w, jnp.eye(n, dtype=w.dtype)], axis=-1)
    for k in range(n):
        row = aug[k] / aug[k, k]
        aug = (aug - aug[:, k : k + 1] * row[None, :]).at[k].set(row)
    return aug[:, n:]


@inverse_without_pivoting.defjvp
def _inverse_jvp(primals, tangents):
    """d(W^-1) = -W^-1 dW W^-1: two products per tangent, where differentiating the
    elimination costs a tangent of every one of its n rank-one updates."""
    (w,), (dw,) = primals, tangents
    inverse = inverse_without_pivoting(w)
    return inverse, -inverse @ dw @ inverse


def dense_value(y0, y1, dense, s):
    """The continuous extension at s = (t - t_n) / h in [0, 1]."""
    s1 = 1.0 - s
    return y0 * s1 + s * (y1 + s1 * (dense[0] + s * dense[1]))


EVENT_BISECTIONS = 40
"""Bisections of the event's step on its continuous extension: the event time to
2^-40 (~1e-12) of that step."""


class Integrated(NamedTuple):
    """What `solve` returns. `t`: where it stopped (t1, or the event time); `y`: the state
    there; `ys`: the states at the save times reached, (m, n) (zeros beyond `t`); `steps`:
    attempted steps (accepted and rejected); `ok`: `t1` or an event reached within
    `max_steps` (a collapsed step size, e.g. on a non-finite state, also fails); `event`:
    whether it stopped at an event; `h`: the last accepted step size (0 if none)."""

    t: jax.Array
    y: jax.Array
    ys: jax.Array
    steps: jax.Array
    ok: jax.Array
    event: jax.Array
    h: jax.Array


SAVE_WINDOW = 16
"""Save times an accepted step fills at a time, from the first not yet filled."""


def _fill_saves(ts_sorted, ys, saved, advance, t_end, value):
    """Fill the save times in (previous end, `t_end`] of an accepted (`advance`) step with
    `value(t)`: `ts_sorted` ascending, its first `saved` already filled. Windows of
    `SAVE_WINDOW` from the first not filled, as many as the step covers (none for most
    steps on a grid coarser than the steps): O(the step's own saves) per step, with or
    without tangents, instead of O(m). Under `vmap` too: the loop runs while any lane
    has saves due (`unvmap_any`), each lane masks its own, and only the window's rows are
    written (a batched while's predicate would select the whole of `ys` every pass).
    Returns (ys, saved)."""
    m = ts_sorted.shape[0]
    # a few (the steady-state loop's 2): one masked update, no loop; the window's loop made
    # an IMI steady state ~7 % slower (0.31 s against 0.29 s, one core of a 2-core Xeon)
    if m <= SAVE_WINDOW:
        due = advance & (jnp.arange(m) >= saved) & (ts_sorted <= t_end)
        return jnp.where(due[:, None], jax.vmap(value)(ts_sorted), ys), saved + jnp.sum(due)
    k = SAVE_WINDOW

    def more(carry):
        _, n = carry
        return advance & (n < m) & (ts_sorted[jnp.minimum(n, m - 1)] <= t_end)

    def window(carry):
        ys, n = carry
        start = jnp.minimum(n, m - k)
        t_w = lax.dynamic_slice_in_dim(ts_sorted, start, k)
        due = more(carry) & (start + jnp.arange(k) >= n) & (t_w <= t_end)
        old = lax.dynamic_slice_in_dim(ys, start, k)
        new = jnp.where(due[:, None], jax.vmap(value)(t_w), old)
        return lax.dynamic_update_slice_in_dim(ys, new, start, 0), n + jnp.sum(due)

    return lax.while_loop(lambda c: eqxi.unvmap_any(more(c)), window, (ys, saved))


def _with_end_time_derivative(fn, t1, y, reached):
    """`y` = y(t1), unchanged, with the derivative with respect to the end time that the
    step sizes (not differentiated) drop: dy(t1)/dt1 = f(t1, y(t1)), where the solve
    `reached` t1. (A beat's end is its period: without this, d/dHR of a beat was zero.)"""
    moved = t1 - lax.stop_gradient(t1)  # 0, with t1's tangent
    rate = fn(t1, y)
    return y + jnp.where(reached & jnp.all(jnp.isfinite(rate)), rate, 0.0) * moved


def solve(
    fn, t0, t1, y0, ts, *, rtol, atol, max_steps, h0=None, sparsity=None, event=None, method=RODAS4
):
    """Integrate dy/dt = fn(t, y) from `t0` to `t1` (t1 > t0) with adaptive Rodas4 (or
    `method`, a `Tableau`).

    Error control: RMS over the states of the embedded error scaled by
    atol + rtol max(|y_n|, |y_n+1|); step sizes by Gustafsson's predictive controller
    (as in rodas.f). `ts` (m,): save times in [t0, t1] (any order), filled from the
    continuous extension in time order, `SAVE_WINDOW` at a time (`_fill_saves`: a step
    costs O(its own saves), not O(m), batched or not). `event(t, y)`: a scalar
    condition; the solve stops at the first time it goes from > 0 to <= 0 (checked at
    each accepted step's end, as diffrax does), located by bisection on that step's
    continuous extension (`EVENT_BISECTIONS`). Under `vmap` the loop runs while any lane
    runs, and a stopped lane keeps its state.
    **Returns:** an `Integrated` (not `cvsjax.Solution`, the steady state's).
    """
    span = t1 - t0
    exponent = 1.0 / (method.error_order + 1)
    h0 = 1e-4 * span if h0 is None else h0
    h_min = 1e-14 * span
    order = jnp.argsort(ts)
    ts_sorted = ts[order]
    ys0 = jnp.where((ts_sorted <= t0)[:, None], y0, jnp.zeros((ts.shape[0], y0.shape[-1])))
    saved0 = jnp.sum(ts_sorted <= t0)
    g0 = event(t0, y0) if event is not None else jnp.zeros((), y0.dtype)

    def cond(carry):
        t, _, h, *_, steps, hit, _ = carry
        return (t < t1) & (steps < max_steps) & (h > h_min) & ~hit

    def body(carry):
        t, y, h, (ys, saved), h_old, err_old, rejected, g_old, steps, _, last = carry
        running = cond(carry)  # False for a lane of a batch that has stopped
        # derivatives are those of the scheme on the chosen step sequence (the controller
        # is not differentiated)
        h = lax.stop_gradient(jnp.minimum(h, t1 - t))
        y_new, y_err, dense = _step(fn, t, y, h, sparsity, method)
        scale = atol + rtol * jnp.maximum(jnp.abs(y), jnp.abs(y_new))
        err = jnp.sqrt(jnp.mean((y_err / scale) ** 2))
        err = jnp.where(jnp.isfinite(err), err, jnp.inf)
        accept = err <= 1.0
        fac = jnp.clip(err**exponent / SAFETY, SHRINK, GROW)
        predicted = (h_old / h) * (err**2 / err_old) ** exponent / SAFETY
        fac = jnp.where(
            accept & (h_old > 0), jnp.maximum(fac, jnp.clip(predicted, SHRINK, GROW)), fac
        )
        h_next = jnp.where(accept & rejected, jnp.minimum(h / fac, h), h / fac)
        t_end = jnp.where(t1 - (t + h) < 1e-12 * span, t1, t + h)
        if event is not None:
            g_new = event(t_end, y_new)
            hit = accept & (g_old > 0) & (g_new <= 0)
        else:
            g_new, hit = g_old, jnp.zeros((), bool)
        # an event's step is kept in `last` and located after
        advance = running & accept & ~hit

        def value(ti):
            return dense_value(y, y_new, dense, jnp.clip((ti - t) / h, 0.0, 1.0))

        ys, saved = _fill_saves(ts_sorted, ys, saved, advance, t_end, value)
        new = (
            jnp.where(advance, t_end, t),
            jnp.where(advance, y_new, y),
            h_next,
            jnp.where(accept, h, h_old),
            jnp.where(accept, jnp.maximum(err, 1e-2), err_old),
            ~accept,
            jnp.where(advance, g_new, g_old),
            steps + 1,
            hit,
            (y_new, dense, h),
        )
        # the loop runs while any lane runs (`unvmap_any`): a stopped lane keeps its carry,
        # and the saves (masked by `advance` already) are not selected whole every step
        kept = jax.tree.map(lambda a, b: jnp.where(running, a, b), new, carry[:3] + carry[4:])
        return kept[:3] + ((ys, saved),) + kept[3:]

    zero = jnp.zeros((), y0.dtype)
    last0 = (y0, (jnp.zeros_like(y0),) * 2, zero)
    carry = (zero + t0, y0, zero + h0, (ys0, saved0), zero, zero + 1.0, False, g0, 0, False,
             last0)  # fmt: skip
    t, y, _, (ys, _), h_acc, *_, steps, hit, last = lax.while_loop(
        lambda c: eqxi.unvmap_any(cond(c)), body, carry
    )
    y = _with_end_time_derivative(fn, t1, y, (t >= t1) & ~hit)
    ys = ys[jnp.argsort(order)]  # back to the order of `ts`
    if event is None:
        return Integrated(t, y, ys, steps, t >= t1, hit, h_acc)
    y_next, dense, h = last

    def located(s):
        return event(t + s * h, dense_value(y, y_next, dense, s))

    def bisect(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        below = located(mid) <= 0
        return jnp.where(below, lo, mid), jnp.where(below, mid, hi)

    # only a segment that hit an event bisects (the beat's last segment does not; under
    # vmap the cond becomes a select and every lane pays it)
    s_hit = lax.cond(
        hit,
        lambda: lax.fori_loop(0, EVENT_BISECTIONS, bisect, (zero, zero + 1.0))[1],
        lambda: zero,
    )
    t_hit = t + s_hit * h
    y_hit = dense_value(y, y_next, dense, s_hit)
    inside = hit & (ts > t) & (ts <= t_hit)
    s = jnp.clip((ts - t) / jnp.where(hit, h, 1.0), 0.0, s_hit)
    interp = jax.vmap(lambda si: dense_value(y, y_next, dense, si))(s)
    ys = jnp.where(inside[:, None], interp, ys)
    return Integrated(
        jnp.where(hit, t_hit, t),
        jnp.where(hit, y_hit, y),
        ys,
        steps,
        (t >= t1) | hit,
        hit,
        h_acc,
    )


__all__ = ["GAMMA", "C", "D", "A", "CC", "DENSE", "Tableau", "RODAS4", "ROS34PW2", "Sparsity",
           "inverse_without_pivoting", "dense_value", "EVENT_BISECTIONS", "Integrated",
           "SAVE_WINDOW", "solve", "SAFETY", "GROW", "SHRINK"]  # fmt: skip
