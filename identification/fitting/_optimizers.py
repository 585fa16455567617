"""The other optimizers of a fit: optimistix's Levenberg-Marquardt and optax's adam and
lbfgs, each over a batch of starts that share one dataset (vmapped), and `run_optimizer`,
which runs the one named."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import optimistix as optx

from .levenberg_marquardt import Run, record_best, run_levenberg_marquardt

OPTIMIZERS = ("lm", "optimistix", "adam", "lbfgs")


def run_optimistix(problem, us, ys, observations, smoothing, *, max_iter, rtol, progress,
                   history, it0=0) -> Run:  # fmt: skip
    """`optimistix.LevenbergMarquardt` per start (vmapped), `max_iter` steps at most;
    `converged` where its termination test fired."""
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=1e-10)
    tags = frozenset()

    def fn(u, args):
        return problem.residuals(u, **args)

    def args_of(y):
        return dict(y_guess=y, observations=observations, smoothing=smoothing)

    f_struct, aux_struct = jax.eval_shape(lambda: fn(jnp.asarray(us[0]), args_of(ys[0])))
    init = eqx.filter_jit(
        eqx.filter_vmap(lambda u, a: solver.init(fn, u, a, {}, f_struct, aux_struct, tags))
    )
    step = eqx.filter_jit(eqx.filter_vmap(lambda u, s, a: solver.step(fn, u, a, {}, s, tags)))
    term = eqx.filter_jit(eqx.filter_vmap(lambda u, s, a: solver.terminate(fn, u, a, {}, s, tags)))
    batch_args = lambda ys: jax.vmap(args_of)(ys)  # noqa: E731
    us = jnp.asarray(us)
    state = init(us, batch_args(ys))
    done = np.zeros(us.shape[0], bool)
    it = it0
    losses = np.full(us.shape[0], np.inf)
    for _ in range(max_iter):
        new_us, new_state, (y_eval, ok) = step(us, state, batch_args(ys))
        keep = jnp.asarray(done)
        us = jnp.where(keep[:, None], us, new_us)
        state = jax.tree.map(
            lambda a, b: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
            if isinstance(a, jax.Array) and a.ndim >= 1 and a.shape[0] == us.shape[0] else b,
            state, new_state,
        )  # fmt: skip
        ys = jnp.where((jnp.asarray(ok) & ~keep)[:, None], y_eval, ys)  # warm start
        finished, _ = term(us, state, batch_args(ys))
        done = done | np.asarray(finished)
        it += 1
        losses = np.asarray(0.5 * jnp.sum(state.f_info.residual**2, axis=-1))
        record_best(history, progress, it, losses, done)
        if done.all():
            break
    return Run(us=np.asarray(us), ys=ys, losses=losses, iterations=it, converged=done)


@functools.lru_cache
def _optax_solver(name, learning_rate):
    """One optax transformation per (name, rate), so its compiled steps are reused."""
    if name == "adam":
        return optax.adam(learning_rate)
    # a backtracking line search needs values only (optax's default zoom search
    # differentiates in reverse mode, which the steady state's loops do not allow)
    return optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(max_backtracking_steps=15))


def _loss(problem, u, y, observations, smoothing):
    r, (y_star, ok) = problem.residuals(u, y, observations, smoothing)
    return 0.5 * jnp.sum(r**2), (y_star, ok)


@eqx.filter_jit
@eqx.filter_vmap(in_axes=(None, 0, 0, None, None))
def _optax_value_and_grad(problem, u, y, observations, smoothing):
    """Loss, its gradient by forward mode (the steady state has no reverse mode), aux."""
    value, aux = _loss(problem, u, y, observations, smoothing)
    grad = jax.jacfwd(lambda v: _loss(problem, v, y, observations, smoothing)[0])(u)
    return value, grad, aux


@eqx.filter_jit
@eqx.filter_vmap(in_axes=(None, None, 0, 0, 0, 0, 0, None, None))
def _optax_update(opt, problem, u, y, g, value, state, observations, smoothing):
    value_fn = lambda v: _loss(problem, v, y, observations, smoothing)[0]  # noqa: E731
    upd, state = opt.update(g, state, u, value=value, grad=g, value_fn=value_fn)
    return optax.apply_updates(u, upd), state


def run_optax(problem, us, ys, observations, smoothing, *, optimizer, max_iter, rtol,
              learning_rate, progress, history, it0=0) -> Run:  # fmt: skip
    """optax's `optimizer` ("adam" at `learning_rate`, or "lbfgs") per start (vmapped), on
    forward-mode gradients; `converged` where the loss changed by <= `rtol` (relative)."""
    opt = _optax_solver(optimizer, learning_rate)
    us = jnp.asarray(us)
    state = jax.vmap(opt.init)(us)
    done = np.zeros(us.shape[0], bool)
    it = it0
    last = np.full(us.shape[0], np.inf)
    losses = last
    for _ in range(max_iter):
        losses_j, grads, (y_star, ok) = _optax_value_and_grad(problem, us, ys, observations,
                                                              smoothing)  # fmt: skip
        losses = np.asarray(losses_j)
        bad = ~np.isfinite(losses) | ~np.all(np.isfinite(np.asarray(grads)), axis=-1)
        grads = jnp.where(jnp.asarray(bad)[:, None], 0.0, grads)
        ys = jnp.where((ok & ~jnp.asarray(bad))[:, None], y_star, ys)
        value = jnp.where(jnp.asarray(bad), 0.0, losses_j)
        new_us, new_state = _optax_update(
            opt, problem, us, ys, grads, value, state, observations, smoothing
        )
        freeze = jnp.asarray(done | bad)
        us = jnp.where(freeze[:, None], us, new_us)
        state = new_state
        done = done | (np.abs(last - losses) <= rtol * np.abs(losses))
        last = losses
        it += 1
        record_best(history, progress, it, losses, done)
        if done.all():
            break
    return Run(us=np.asarray(us), ys=ys, losses=losses, iterations=it, converged=done)


def run_optimizer(optimizer, problem, us, ys, observations, smoothing, *, max_iter, rtol,
                  learning_rate, progress, history, it0=0, **lm_options) -> Run:  # fmt: skip
    """Run `optimizer` (one of `OPTIMIZERS`) from the starts `us` (warm starts `ys`);
    `lm_options` (checkpoint `save`, `resume`) go to Levenberg-Marquardt."""
    common = dict(max_iter=max_iter, rtol=rtol, progress=progress, history=history, it0=it0)
    if optimizer == "lm":
        return run_levenberg_marquardt(problem, us, ys, observations, smoothing, **common,
                                       **lm_options)  # fmt: skip
    if optimizer == "optimistix":
        return run_optimistix(problem, us, ys, observations, smoothing, **common)
    return run_optax(problem, us, ys, observations, smoothing, optimizer=optimizer,
                     learning_rate=learning_rate, **common)  # fmt: skip


__all__ = ["OPTIMIZERS", "run_optimistix", "run_optax", "run_optimizer"]
