"""NUTS chains (blackjax) on a log density whose expensive part is computed outside the
sampler's compiled loop: one host call per leapfrog step for all chains at once.

The log density of a position z (chains, d) is `log_prior(z)` (JAX, differentiated by JAX)
plus a likelihood made of sums of squares: `Likelihood.sums(z, y)` returns, per chain and
per part (a signal, or the scalar observations), S_j = sum of squared standardised
residuals and its gradient dS_j/dz, and a state y (the chain's warm start; the periodic
steady state in a fit). A part j of free noise has its noise scale exp(z[scale_index[j]])
times the stated one, so its log likelihood is -exp(-2 v) S_j / 2 - n_j v; the others
-S_j / 2. The host call sits inside a `jax.custom_jvp` whose tangent is the returned
gradient, so reverse mode (blackjax's `jax.value_and_grad`) never differentiates the model:
the model's own derivatives (forward mode through the steady state) give it.

Warmup: dual averaging of one step size for all chains (their mean acceptance, target 0.8;
vmapped chains move in lockstep, so a chain of smaller step would set the pace of all),
with the inverse mass matrix given (a Gauss-Newton covariance, its axes' widths measured
on the density by `axis_corrected`), re-estimated once from the
pooled first half of warmup (shrunk towards the given one; kept from fewer than
`MIN_DRAWS_PER_DIM` d draws) when `adapt_mass`. Draws are
made in blocks of `block` (one compiled `lax.scan`); after each block the state is
checkpointed, and a resumed run gives the same draws as one never stopped.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import os
import sys
import time
from collections.abc import Callable

import blackjax
import jax
import jax.numpy as jnp
import numpy as np

from cvsjax.files import atomic_write

TARGET_ACCEPT = 0.8
"""Mean acceptance probability the step size is tuned to (Stan's default)."""
MAX_DOUBLINGS = 8
"""At most 2^8 - 1 leapfrog steps per draw."""
MIN_DRAWS_PER_DIM = 10
"""The mass matrix is re-estimated only from at least 10 d pooled warmup draws: a covariance
of fewer, autocorrelated early draws in d dimensions is noise (20 draws of a chained record's
13 unknowns shrank the step until a block of 10 draws took over 40 min)."""
AXIS_RATIO_RANGE = (0.5, 1e4)
"""`axis_corrected` narrows an axis by at most 100x (1e4 in variance) and widens it by at
most 1.4x."""
SHRINK = 5.0
"""The re-estimated inverse mass matrix is (n S + SHRINK M0) / (n + SHRINK): n pooled warmup
draws of covariance S, shrunk towards the given M0."""


@dataclasses.dataclass(frozen=True)
class Likelihood:
    """The host side of a log likelihood made of sums of squares (module docstring).

    `sums(z, y) -> (S (chains, parts), dS (chains, parts, d), ok (chains,))` and
    `advance(z, y) -> y_new (chains, m)`, both numpy in and out; `counts[j]`: the number of
    residuals of part j (for its free noise term); `scale_index[j]`: the coordinate of z
    holding part j's log noise scale, or -1 for a stated noise."""

    sums: Callable
    advance: Callable
    counts: tuple[float, ...]
    scale_index: tuple[int, ...]
    state_size: int


@dataclasses.dataclass
class Chains:
    """Draws of every chain after warmup. Arrays: positions (chains, draws, d), states
    (chains, draws, m), and per draw (chains, draws): lp (log density), accept (mean
    acceptance probability), diverging, n_steps (leapfrog steps), depth (tree doublings),
    energy; step_size (chains,), inverse_mass (d, d); `seconds` sampling time."""

    positions: np.ndarray
    states: np.ndarray
    lp: np.ndarray
    accept: np.ndarray
    diverging: np.ndarray
    n_steps: np.ndarray
    depth: np.ndarray
    energy: np.ndarray
    step_size: np.ndarray
    inverse_mass: np.ndarray
    warmup_divergences: int
    seconds: float


def _host(fn, *shapes):
    """`fn` as a pure callback returning float64 arrays of `shapes` (batched over chains)."""
    out = tuple(jax.ShapeDtypeStruct(s, jnp.float64) for s in shapes)

    def call(*args):
        return jax.pure_callback(fn, out, *args, vmap_method="expand_dims")

    return call


def log_density_fn(likelihood: Likelihood, log_prior: Callable, d: int):
    """(z (d,), y (m,)) -> log density: `log_prior(z)` + the likelihood (module docstring),
    reverse-differentiable in z through the host gradient. Called under `jax.vmap`."""
    parts = len(likelihood.counts)
    counts = jnp.asarray(likelihood.counts)
    index = np.asarray(likelihood.scale_index)
    free = jnp.asarray(index >= 0)

    def host(z, y):
        z, y = np.asarray(z), np.asarray(y)
        lead = z.shape[:-1]
        s, ds, ok = likelihood.sums(z.reshape(-1, d), y.reshape(-1, y.shape[-1]))
        s = np.where(np.asarray(ok)[:, None], s, np.inf)
        ds = np.where(np.asarray(ok)[:, None, None], ds, 0.0)
        return s.reshape(*lead, parts), ds.reshape(*lead, parts, d)

    call = _host(host, (parts,), (parts, d))

    @jax.custom_jvp
    def sums(z, y):
        return call(z, y)[0]

    @sums.defjvp
    def _sums_jvp(primals, tangents):
        z, y = primals
        dz, _ = tangents
        s, ds = call(z, y)
        return s, ds @ dz

    def log_density(z, y):
        s = sums(z, y)
        v = jnp.where(free, z[np.maximum(index, 0)], 0.0)
        ll = jnp.sum(-0.5 * jnp.exp(-2 * v) * s - jnp.where(free, counts * v, 0.0))
        lp = log_prior(z) + ll
        return jnp.where(jnp.isnan(lp), -jnp.inf, lp)

    return log_density


def axis_corrected(likelihood: Likelihood, log_prior: Callable, z, y, cov) -> np.ndarray:
    """`cov` (d, d) with each principal axis's variance divided by the log density's measured
    fall at +-1 of the axis's sd (the mean of the two sides) over a Gaussian's 1/2: a
    covariance whose widths are those of the density, for the mass matrix. A Laplace
    covariance is too wide along an axis where the likelihood is flat to first order but
    curved beyond (a chained record's start volumes: their prior's 50 ml where the data
    allow a few ml), and the step size then shrinks until the trees reach their depth
    limit. The ratios are clipped to `AXIS_RATIO_RANGE`; a failed evaluation counts as
    its top. Costs 2 d + 1 evaluations of the likelihood, made at once."""
    z, y = np.asarray(z, float), np.asarray(y, float)
    d = len(z)
    w, vectors = np.linalg.eigh(cov)
    steps = (vectors * np.sqrt(np.maximum(w, 0.0))).T
    points = np.concatenate([z[None], z + steps, z - steps])
    density = log_density_fn(likelihood, log_prior, d)
    lp = np.asarray(jax.vmap(density)(jnp.asarray(points), jnp.asarray(np.tile(y, (2 * d + 1, 1)))))
    fall = lp[0] - 0.5 * (lp[1 : d + 1] + lp[d + 1 :])
    low, high = AXIS_RATIO_RANGE
    ratio = np.clip(np.where(np.isfinite(fall), fall / 0.5, high), low, high)
    corrected = (vectors * (w / ratio)) @ vectors.T
    return 0.5 * (corrected + corrected.T)


def _fingerprint(*items) -> str:
    h = hashlib.sha256()
    for x in items:
        h.update(np.ascontiguousarray(np.asarray(x, dtype=float)).tobytes())
    return h.hexdigest()[:16]


def xla_cpu_threads() -> int | None:
    """The threads of XLA's CPU intra-op pool in this process (Linux: the threads named
    tf_XLAEigen), None where that cannot be read. XLA sizes the pool from the cores the
    process may use when its backend starts."""
    jax.devices()  # the backend (and its pool) starts here if it has not yet
    try:
        names = [open(f).read().strip() for f in glob.glob("/proc/self/task/*/comm")]
    except OSError:
        return None
    return names.count("tf_XLAEigen") or None


def check_threads() -> None:
    """`RuntimeError` where XLA's CPU pool has one thread: the model call runs on that
    thread, inside the sampler's compiled loop, and its own computation would wait for a
    free thread forever."""
    threads = xla_cpu_threads()
    if threads == 1:
        raise RuntimeError(
            "posterior: XLA's CPU thread pool has 1 thread in this process (it started on one "
            "core: taskset -c N, CVSJAX_ONE_CORE=1 or a 1-CPU cpuset); the sampler calls the "
            "model from inside its compiled loop and needs a second thread for it, or it "
            "would wait forever. Start the process with at least 2 cores allowed (it may be "
            "pinned to one core after JAX has started: docs/posterior.md)"
        )


def check_lengths(chains: int, warmup: int, draws: int, block: int = 10) -> None:
    """`ValueError` naming the argument unless there is at least one chain, `warmup` and
    `draws` are multiples of `block` and the warmup spans at least two blocks (the mass
    matrix is re-estimated after the first half)."""
    if chains < 1 or draws < block:
        raise ValueError(
            f"posterior: chains = {chains}, draws = {draws}: expected at least 1 chain and "
            f"{block} draws"
        )
    if warmup % block or draws % block:
        raise ValueError(
            f"posterior: warmup = {warmup} and draws = {draws} must be multiples "
            f"of the block of {block} draws"
        )
    if warmup < 2 * block:
        raise ValueError(f"posterior: warmup = {warmup}: expected at least {2 * block}")


def sample(
    likelihood: Likelihood,
    log_prior: Callable,
    z0: np.ndarray,
    y0: np.ndarray,
    inverse_mass: np.ndarray,
    *,
    warmup: int = 100,
    draws: int = 150,
    seed: int = 0,
    block: int = 10,
    adapt_mass: bool = True,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    fingerprint: str = "",
) -> Chains:
    """NUTS from `z0` (chains, d) with warm starts `y0` (chains, m) and inverse mass matrix
    `inverse_mass` (d, d): `warmup` adaptation draws, then `draws` kept, per chain; keys from
    `seed`. `checkpoint`: an .npz written (atomically) after every block of `block` draws;
    `resume=True` continues from it (it must come from the same arguments and
    `fingerprint`, a string naming the problem). Progress: a bar on stderr (draws,
    divergences, time left)."""
    z0, y0 = np.asarray(z0, float), np.asarray(y0, float)
    chains, d = z0.shape
    check_lengths(chains, warmup, draws, block)
    check_threads()
    density = log_density_fn(likelihood, log_prior, d)
    advance = _host(likelihood.advance, (likelihood.state_size,))
    kernel = blackjax.nuts.build_kernel()
    da_init, da_update, da_final = blackjax.adaptation.step_size.dual_averaging_adaptation(
        TARGET_ACCEPT
    )
    key = _fingerprint(z0, y0, inverse_mass, [warmup, draws, seed, block, adapt_mass]) + (
        fingerprint
    )

    @jax.jit
    def init(z, y):
        return jax.vmap(lambda zi, yi: blackjax.nuts.init(zi, lambda q: density(q, yi)))(z, y)

    def one_chain(k, state, y, step, inv_mass):
        state, info = kernel(
            k, state, lambda q: density(q, y), step, inv_mass, max_num_doublings=MAX_DOUBLINGS
        )
        y = jnp.where(jnp.isfinite(state.logdensity), advance(state.position, y)[0], y)
        stats = (
            info.acceptance_rate,
            info.is_divergent,
            info.num_integration_steps,
            info.num_trajectory_expansions,
            info.energy,
        )
        return state, y, stats

    def run_block(keys, state, y, da, step, inv_mass, adapt):
        def body(carry, k):
            state, y, da, step = carry
            state, y, stats = jax.vmap(one_chain, in_axes=(0, 0, 0, 0, None))(
                k, state, y, step, inv_mass
            )
            if adapt:  # one step size for all chains: the slowest chain sets a block's pace
                da = da_update(da, jnp.mean(stats[0]))
                step = jnp.full_like(step, jnp.exp(da.log_step_size))
            return (state, y, da, step), (state.position, y, state.logdensity, *stats)

        return jax.lax.scan(body, (state, y, da, step), keys)

    blocks = {a: jax.jit(run_block, static_argnums=6) for a in (True, False)}
    root = jax.random.key(seed)

    def keys_for(start):
        return jax.vmap(lambda i: jax.random.split(jax.random.fold_in(root, i), chains))(
            jnp.arange(start, start + block)
        )

    total = warmup + draws
    half = block * max(1, warmup // (2 * block))  # the first warmup window
    step0 = np.full(chains, 1.0 / d**0.25)  # one value, per chain for the kernel
    state = dict(
        done=0,
        z=z0,
        y=y0,
        inv_mass=np.asarray(inverse_mass, float),
        step=step0,
        da=_da_array(da_init, step0),
        warm_div=0,
        record=np.zeros((chains, draws, d)),
        record_y=np.zeros((chains, draws, y0.shape[1])),
        stats=np.zeros((6, chains, draws)),  # lp, accept, diverging, n_steps, depth, energy
        first=np.zeros((chains, half, d)),
        seconds=0.0,
    )
    if resume and checkpoint is not None and os.path.exists(checkpoint):
        with np.load(checkpoint) as f:
            if str(f["key"]) != key:
                raise ValueError(
                    f"posterior: {checkpoint} comes from another run (other "
                    "data, settings or seed); remove it or drop --resume"
                )
            state.update({k: f[k] for k in state if k in f})
            state["done"] = int(state["done"])
            state["warm_div"] = int(state["warm_div"])
            state["seconds"] = float(state["seconds"])
    hmc = init(jnp.asarray(state["z"]), jnp.asarray(state["y"]))
    bar = _Progress(total, state["done"], progress)
    t0 = time.perf_counter() - state["seconds"]
    while state["done"] < total:
        i = state["done"]
        adapt = i < warmup
        if adapt_mass and i == half:
            state["inv_mass"] = _shrunk(state["first"], state["inv_mass"])
            state["da"] = _da_array(da_init, state["step"])
        da = type(da_init(step0))(*[jnp.asarray(x) for x in state["da"]])
        try:
            (hmc, y, da, step), out = blocks[adapt](
                keys_for(i),
                hmc,
                jnp.asarray(state["y"]),
                da,
                jnp.asarray(state["step"]),
                jnp.asarray(state["inv_mass"]),
                adapt,
            )
        except Exception as err:  # Ctrl-C inside the host call reaches us wrapped by XLA
            if "KeyboardInterrupt" not in str(err):
                raise
            bar.close()
            where = f"; {i} draws saved in {checkpoint}: --resume goes on" if checkpoint else ""
            sys.stderr.write(f"\nposterior: interrupted{where}\n")
            raise KeyboardInterrupt from None
        pos, ys, lp, acc, div, n, depth, energy = (np.asarray(x) for x in out)
        if adapt and i + block == warmup:  # the averaged step of dual averaging from now on
            step = jnp.full(chains, da_final(da))
        state.update(
            y=np.asarray(y),
            step=np.asarray(step),
            z=np.asarray(hmc.position),
            da=np.stack([np.asarray(x) for x in da]),
        )
        if adapt:
            state["warm_div"] += int(div.sum())
            if i < half:
                state["first"][:, i : i + block] = np.swapaxes(pos, 0, 1)
        else:
            j = i - warmup
            state["record"][:, j : j + block] = np.swapaxes(pos, 0, 1)
            state["record_y"][:, j : j + block] = np.swapaxes(ys, 0, 1)
            for r, x in enumerate((lp, acc, div, n, depth, energy)):
                state["stats"][r, :, j : j + block] = x.T
        state["done"] = i + block
        state["seconds"] = time.perf_counter() - t0
        if checkpoint is not None:
            _save(checkpoint, key, state)
        kept = state["stats"][2, :, : max(state["done"] - warmup, 0)]
        bar.update(block, int(kept.sum()) + state["warm_div"], adapt)
    bar.close()
    st = state["stats"]
    return Chains(
        positions=state["record"],
        states=state["record_y"],
        lp=st[0],
        accept=st[1],
        diverging=st[2].astype(bool),
        n_steps=st[3].astype(int),
        depth=st[4].astype(int),
        energy=st[5],
        step_size=np.asarray(state["step"]),
        inverse_mass=state["inv_mass"],
        warmup_divergences=state["warm_div"],
        seconds=state["seconds"],
    )


def _da_array(da_init, step) -> np.ndarray:
    """Dual averaging started at the chains' (common) `step`, as a (fields,) float array."""
    return np.array([float(x) for x in da_init(float(np.asarray(step).reshape(-1)[0]))])


def _shrunk(first: np.ndarray, given: np.ndarray) -> np.ndarray:
    """The pooled covariance of the first warmup draws (chains, n, d), shrunk towards
    `given` (`SHRINK`); `given` itself from fewer than `MIN_DRAWS_PER_DIM` d draws."""
    x = first.reshape(-1, first.shape[-1])
    n = x.shape[0]
    if n < MIN_DRAWS_PER_DIM * x.shape[1]:
        return given
    cov = np.cov(x, rowvar=False).reshape(given.shape)
    out = (n * cov + SHRINK * given) / (n + SHRINK)
    return 0.5 * (out + out.T)


def _save(path, key, state) -> None:
    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, key=key, **state)

    atomic_write(path, write)


class _Progress:
    """A tqdm bar over all draws (warmup, then kept), divergences in its postfix."""

    def __init__(self, total, done, show):
        self.bar = None
        if show:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=done, desc="NUTS", unit="draw", file=sys.stderr)

    def update(self, n, divergences, warmup):
        if self.bar is not None:
            self.bar.set_postfix_str(
                f"{'warmup' if warmup else 'sampling'}, {divergences} divergent"
            )
            self.bar.update(n)

    def close(self):
        if self.bar is not None:
            self.bar.close()


__all__ = [
    "TARGET_ACCEPT",
    "MAX_DOUBLINGS",
    "Likelihood",
    "Chains",
    "axis_corrected",
    "log_density_fn",
    "check_lengths",
    "check_threads",
    "xla_cpu_threads",
    "sample",
]
