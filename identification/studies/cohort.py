"""Cohorts: steady states and metrics of many parameter sets in one compiled, vmapped run.

`simulate_cohort` runs the members in fixed-size chunks (one compilation for the whole
cohort), each chunk one compiled loop of the Anderson steady state over `lanes` vmapped lanes
per device that a member leaves when it stops and the next waiting member takes
(`cvsjax.solve.steady.anderson_lanes`, smooth law), the members sharded over every JAX
device. After `jax.distributed.initialize()` each process solves its share of every chunk
on its own devices and the results are gathered on all. Each member gets a status:

- "converged": the steady state was reached (change < `tol`);
- "max_beats": `max_beats` beats without convergence (metrics of the last beat);
- "solver_failure": the integrator failed or produced non-finite values (metrics NaN);
- "invalid_parameters": the values are outside the model's ranges (not simulated;
  `detail` says which value);
- "nonphysical": steady, but a chamber volume <= 0 or an aperture outside [0, its Amax] in
  the beat (`detail` says which and when; metrics of that beat).

A failing member never takes the batch down. `run_sweep` is `cvsjax sweep`: a TOML
config, checkpoints per chunk and `--resume`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import sys
import tomllib
from collections.abc import Mapping
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
from jax.sharding import NamedSharding, PartitionSpec

import cvsjax
from cvsjax.files import atomic_write, atomic_write_text
from cvsjax.model.equations import signals_on_grid
from cvsjax.model.layout import layout_of
from cvsjax.model.metrics import (
    METRIC_NAMES,
    beat_metrics,
    event_metrics,
    event_signals,
    extremes,
    metric_names,
    nonphysical_detail,
    physical,
)
from cvsjax.model.parameters import (
    NAMES,
    OPTIONS,
    VALVES,
    check_names,
    initial_state,
    suggest,
    valve_parameter,
    with_values,
)
from cvsjax.model.smoothing import Smoothing
from cvsjax.solve.results import STEADY_RESULT_NAMES, names_of, with_physical_check
from cvsjax.solve.solver import (
    INTEGRATORS,
    NativeRodas4,
    Rodas4,
    Solver,
    default_integrator,
    named,
    resolve,
    with_tolerance,
)
from cvsjax.solve.steady import anderson_lanes, steady_state

from ..distributions import ConfigError, Distribution

STATUSES = STEADY_RESULT_NAMES
"""A member's `status`: a name of `cvsjax.RESULTS`."""
COHORT_RTOL = 1e-5
"""Integrator tolerance of cohorts (rtol = atol). Against rtol 1e-8 (IMI members) the
metrics agree within 1e-5 relative (worst Q_mt_peak, 7e-6; 1e-7 at rtol 1e-6; event
times within 1e-4 s, below the 1 ms grid) with 1.8x fewer steps per beat than at 1e-6;
at 3e-5 and above the integrator's noise stalls the steady state (measured). Near
160 bpm it stalls at 1e-5 too (a change of ~1e-4 after 80 beats; 33 beats at 1e-6):
members not steady within `FIRST_PASS_BEATS` are run again at `RETRY_RTOL`."""
RETRY_RTOL = 1e-6
FIRST_PASS_BEATS = 20
"""From the warm start a member steadies in 8-15 beats at `COHORT_RTOL` (IMI)."""
COHORT_METRICS = tuple(m for m in METRIC_NAMES if m != "pv_corners")
"""Metric columns of a cohort table of the paper's configurations: docs/model.md section 10
except the PV corners (any configuration's: `cohort_metrics`)."""
CHUNK_PER_DEVICE = 256
"""Default members per device in a chunk (one compiled call, one checkpoint)."""
LANES_PER_DEVICE = 64
"""Default members in flight per device (the chunk's loop refills a lane as its member
stops): past ~64 lanes a CPU gains little throughput."""


def cohort_metrics(base) -> tuple[str, ...]:
    """Metric columns of a cohort on `base`'s configuration: `cvsjax.model.metrics.metric_names`
    except the PV corners (`COHORT_METRICS` for the paper's configurations)."""
    return tuple(m for m in metric_names(base) if m != "pv_corners")


DESIGNS = ("random", "sobol", "lhs")


def unit_design(d: int, n: int, design: str = "random", seed: int = 0) -> np.ndarray:
    """n points in [0, 1)^d: "random" (numpy), "sobol" (scrambled) or "lhs" (scipy.stats.qmc)."""
    from scipy.stats import qmc

    if design == "random":
        return np.random.default_rng(seed).random((n, d))
    if design == "sobol":
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # n need not be a power of 2
            return qmc.Sobol(d, scramble=True, seed=seed).random(n)
    if design == "lhs":
        return qmc.LatinHypercube(d, seed=seed).random(n)
    raise ValueError(f"design = {design!r}: expected one of {', '.join(DESIGNS)}")


# --- the sweep configuration ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A parsed `cvsjax sweep` TOML file (see `load_sweep_config`)."""

    path: str
    preset: str
    n: int
    seed: int
    parameters: dict[str, Distribution]
    set_values: dict[str, float | str]
    design: str = "random"
    chunk_size: int | None = None
    tol: float = 1e-6
    rtol: float = COHORT_RTOL
    max_beats: int = 60
    members_csv: str | None = None
    text_sha256: str = ""
    integrator: str = dataclasses.field(default_factory=lambda: default_integrator("smooth"))

    def base(self):
        return with_values(cvsjax.preset(self.preset), **self.set_values)

    def members(self) -> pd.DataFrame:
        """The sampled parameter sets: one row per member, a column per parameter."""
        if self.members_csv is not None:
            return read_members_csv(self.members_csv)
        names = list(self.parameters)
        u = unit_design(len(names), self.n, self.design, self.seed)
        return pd.DataFrame({n: self.parameters[n].ppf(u[:, i]) for i, n in enumerate(names)})


_TOP_KEYS = ("preset", "n", "seed", "design", "chunk_size", "tol", "rtol", "max_beats",
             "integrator", "members", "parameters", "set")  # fmt: skip


def load_sweep_config(path) -> SweepConfig:
    """Read and check a sweep config; `ConfigError` names the file, key and value.

    Keys: `preset` (name), `n` (members), `seed`, `design` ("random", "sobol", "lhs"),
    optional `chunk_size`, `tol`, `rtol`, `max_beats`, `integrator` (`INTEGRATORS`: "native"
    runs `cvsjax.NativeRodas4`, needs numba), `members` (a CSV of parameter sets instead of
    sampling; columns are parameter names), a `[parameters]` table of distributions
    (`Distribution`) and a `[set]` table of fixed values replacing the preset's (numbers, or
    an option's string: `atria = "active"`).
    """
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw_bytes = f.read()
        raw = tomllib.loads(raw_bytes.decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    for key in raw:
        if key not in _TOP_KEYS:
            raise ConfigError(
                f"{path}: unknown key {key!r}{suggest(key, _TOP_KEYS)}; "
                f"expected {', '.join(_TOP_KEYS)}"
            )
    preset = raw.get("preset")
    if preset not in cvsjax.PRESETS:
        raise ConfigError(f"{path}: preset = {preset!r}{suggest(str(preset), cvsjax.PRESETS)}: "
                          f"expected one of {', '.join(cvsjax.PRESETS)}")  # fmt: skip

    def integer(key, default, low):
        value = raw.get(key, default)
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ConfigError(f"{path}: {key} = {value!r}: expected an integer >= {low}")
        return value

    members_csv = raw.get("members")
    if members_csv is not None:
        if not isinstance(members_csv, str):
            raise ConfigError(f"{path}: members = {members_csv!r}: expected a CSV file name")
        members_csv = os.path.join(os.path.dirname(os.path.abspath(path)), members_csv)
    n = integer("n", None if members_csv is None else 0, 1 if members_csv is None else 0)
    if n is None:
        raise ConfigError(f"{path}: n (the number of members) is missing")
    design = raw.get("design", "random")
    if design not in DESIGNS:
        raise ConfigError(f"{path}: design = {design!r}: expected one of {', '.join(DESIGNS)}")
    integrator = raw.get("integrator", default_integrator("smooth"))
    if integrator not in INTEGRATORS:
        raise ConfigError(f"{path}: integrator = {integrator!r}: expected one of "
                          f"{', '.join(INTEGRATORS)}")  # fmt: skip

    def fraction(key, default):
        value = raw.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 < value < 1:
            raise ConfigError(f"{path}: {key} = {value!r}: expected a number in (0, 1)")
        return float(value)

    tol, rtol = fraction("tol", 1e-6), fraction("rtol", COHORT_RTOL)
    params = raw.get("parameters", {})
    if not isinstance(params, Mapping) or (not params and members_csv is None):
        raise ConfigError(f"{path}: [parameters] must name at least one parameter to vary")
    dists = {}
    for name, spec in params.items():
        if name not in NAMES:
            raise ConfigError(
                f"{path}: [parameters] {name}: unknown parameter{suggest(name, NAMES)}"
            )
        dists[name] = Distribution.from_spec(spec, f"{path}: [parameters] {name}")
    set_values = raw.get("set", {})
    if not isinstance(set_values, Mapping):
        raise ConfigError(f"{path}: [set] must be a table of NAME = value")
    for name, value in set_values.items():
        if name in OPTIONS:
            if not isinstance(value, str):
                raise ConfigError(f"{path}: [set] {name} = {value!r}: expected one of "
                                  f"{', '.join(OPTIONS[name])}")  # fmt: skip
            continue
        if name not in NAMES:
            raise ConfigError(f"{path}: [set] {name}: unknown parameter"
                              f"{suggest(name, (*NAMES, *OPTIONS))}")  # fmt: skip
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: [set] {name} = {value!r}: expected a number")
    try:
        with_values(cvsjax.preset(preset), **set_values)
    except ValueError as err:
        raise ConfigError(f"{path}: [set]: {err}") from None
    return SweepConfig(
        path=path, preset=preset, n=n, seed=integer("seed", 0, 0), parameters=dists,
        set_values={k: v if k in OPTIONS else float(v) for k, v in set_values.items()},
        design=design,
        chunk_size=integer("chunk_size", None, 1), tol=tol, rtol=rtol,
        max_beats=integer("max_beats", 60, 5), members_csv=members_csv,
        text_sha256=hashlib.sha256(raw_bytes).hexdigest(), integrator=integrator,
    )  # fmt: skip


def read_members_csv(path) -> pd.DataFrame:
    """Parameter sets from a CSV whose columns are parameter names (one row per member)."""
    try:
        table = pd.read_csv(path)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as err:
        raise ConfigError(f"{path}: not a CSV of parameter sets ({err})") from None
    for col in table.columns:
        if col not in NAMES:
            raise ConfigError(f"{path}: column {col!r}: unknown parameter{suggest(col, NAMES)}")
        values = pd.to_numeric(table[col], errors="coerce")
        bad = np.flatnonzero(values.isna().to_numpy())
        if bad.size:
            row = int(bad[0])
            raise ConfigError(f"{path}: column {col!r}, row {row + 2}: {table[col].iloc[row]!r} "
                              "is not a number")  # fmt: skip
        table[col] = values.astype(float)
    if table.empty:
        raise ConfigError(f"{path}: no parameter sets (no rows)")
    return table


# --- the compiled chunk --------------------------------------------------------------------


def cohort_solver(rtol: float = COHORT_RTOL, max_steps: int = 20_000,
                  integrator: str | None = None) -> Rodas4 | NativeRodas4:  # fmt: skip
    """The cohorts' integrator (`integrator`: "rodas4" or "native", default the smooth law's
    `default_integrator`) at rtol = atol = `rtol`."""
    integrator = integrator or default_integrator("smooth")
    return named(integrator, rtol=rtol, atol=rtol, max_steps=max_steps)


def warm_start(y_ref, base, params):
    """A start state for `params` from `y_ref`, a (steady) state of `base`: volumes scaled
    to `params.V_total`, each aperture shifted with its dc, flows as they are."""
    lay = layout_of(base)
    volume = jnp.zeros(lay.n, bool).at[jnp.array(lay.volume_idx)].set(True)
    y = jnp.where(volume, y_ref * (params.V_total / base.V_total), y_ref)
    for valve in VALVES:
        if f"A_{valve}" in lay.idx:
            dc = valve_parameter("dc", valve)
            y = y.at[lay.idx[f"A_{valve}"]].add(getattr(params, dc) - getattr(base, dc))
    return y


class Reference(NamedTuple):
    """The members' common start: the base's steady state `y` (n,) at the base's values
    `theta` (d,) of the varied parameters, and the slope of the steady state along them
    `slope` (n, d) [state units per parameter unit]; `predict` False: no slope (then every
    member starts from `warm_start`)."""

    y: np.ndarray
    theta: np.ndarray
    slope: np.ndarray
    predict: np.ndarray


def predicted_start(ref: Reference, base, params, row):
    """A member's start: the base's steady state moved along its slope to the member's values
    `row` (d,), where that keeps every volume positive and every state finite; else
    `warm_start`."""
    lay = layout_of(base)
    y = ref.y + ref.slope @ (row - ref.theta)
    ok = ref.predict & jnp.all(jnp.isfinite(y)) & jnp.all(y[jnp.array(lay.volume_idx)] > 0)
    return jnp.where(ok, y, warm_start(ref.y, base, params))


@functools.partial(jax.jit, static_argnames=("names", "max_beats", "n_points", "lanes", "mesh"))
def _solve_chunk(base, theta, ref, starts, given, active, solver, tol, beat_limit, smoothing,
                 names, max_beats, n_points, lanes, mesh):  # fmt: skip
    """The chunk's `active` members, each from `predicted_start` or, where `given`, from
    `starts`, `lanes` at a time per device with lane refill (`anderson_lanes`). `solver` (its
    tolerances), `tol` and `beat_limit` are traced: a second pass reuses the compilation.
    Each member's `result` is classified as `cvsjax.simulate` classifies it; `lane_beats`
    are each device's loop's (its lanes x its iterations).

    Each device of `mesh` runs its own members in its own loop (`jax.shard_map`): sharding
    one vmapped loop over the devices instead makes every step's loop predicate a
    collective between them (measured: 2 devices 8-12x slower than 1 that way)."""

    def device(theta, starts, given, active):
        def params_of(i):
            return with_values(base, **{n: theta[i, j] for j, n in enumerate(names)})

        def start_of(i):
            predicted = predicted_start(ref, base, params_of(i), theta[i])
            return jnp.where(given[i], starts[i], predicted)

        def finish(i, found):
            p = params_of(i)
            last = found.last
            sig = signals_on_grid(p, last.ts, last.trace)
            ranges = extremes(last.ts, sig, p, xp=jnp)
            return dict(
                change=found.change, beats=found.beats, best_y=found.best_y,
                result=with_physical_check(found.result, physical(ranges, p)),
                metrics=beat_metrics(p, last.ts, last.trace),
                signals={k: sig[k] for k in event_signals(base)}, ranges=ranges,
            )  # fmt: skip

        order = jnp.argsort(~active, stable=True)  # the active members first, in order
        found, lane_beats = anderson_lanes(
            params_of, start_of, order, jnp.sum(active), lanes,
            smoothing=smoothing, solver=solver, tol=tol, max_beats=max_beats,
            n_points=n_points, beat_limit=beat_limit,
        )  # fmt: skip
        out = jax.vmap(finish)(jnp.arange(len(active)), found)
        return dict(out, lane_beats=lane_beats[None])

    spec = PartitionSpec("members")
    per_device = jax.shard_map(device, mesh=mesh, in_specs=spec, out_specs=spec,
                               check_vma=False)  # fmt: skip
    return per_device(theta, starts, given, active)


def _solve_lanes(base_np, theta, ref, starts, given, active, solver, tol, beat_limit, sm_np,
                 names, max_beats, n_points, lanes, mesh):  # fmt: skip
    """`_solve_chunk` on this process's share of the chunk's members (numpy arrays),
    gathered: the whole chunk's outputs on every process. `lanes` per device."""
    shares = [_sharded(_share(a), mesh) for a in (theta, starts, given, active)]
    return _gather(_solve_chunk(base_np, shares[0], ref, *shares[1:], solver, tol, beat_limit,
                                sm_np, names, max_beats, n_points, lanes, mesh))  # fmt: skip


def _mesh():
    """This process's devices. Each process solves its own share of a chunk's lanes: over
    a mesh of every process's devices each step's while-loop predicate is a collective
    between processes (measured, 4 members in two local processes: 8 min that way, 1.7 min
    this way, one process 45 s)."""
    if jax.device_count() != jax.process_count() * jax.local_device_count():
        raise RuntimeError("cohorts on several processes need the same number of devices "
                           "on each process")  # fmt: skip
    return jax.sharding.Mesh(np.array(jax.local_devices()), ("members",))


def _share(a: np.ndarray) -> np.ndarray:
    """This process's rows of a chunk's array (contiguous, in process order)."""
    k = len(a) // jax.process_count()
    return a[jax.process_index() * k : (jax.process_index() + 1) * k]


def _sharded(theta: np.ndarray, mesh):
    """`theta` (lanes, k) split along the members over `mesh`."""
    sharding = NamedSharding(mesh, PartitionSpec("members"))
    return jax.make_array_from_callback(theta.shape, sharding, lambda index: theta[index])


def _gather(tree):
    """Every process's share as the whole chunk (numpy), on every process."""
    tree = jax.tree.map(np.asarray, tree)
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        tree = multihost_utils.process_allgather(tree, tiled=True)
    return tree


def _check_members(base, names, values: np.ndarray):
    """Host-side validation: (valid mask, detail per member)."""
    valid = np.ones(len(values), bool)
    detail = [""] * len(values)
    try:  # all at once (leaves with a member axis); member by member only to find the bad
        with_values(base, **{n: values[:, i] for i, n in enumerate(names)})
        return valid, detail
    except ValueError:
        pass
    for i in range(len(values)):
        try:
            with_values(base, **{n: float(v) for n, v in zip(names, values[i])})
        except ValueError as err:
            valid[i], detail[i] = False, str(err)
    return valid, detail


def default_chunk_size(n: int) -> int:
    """Members per chunk: at most `CHUNK_PER_DEVICE` per device, the chunks as even as
    possible (the last one is padded with copies of the base member, wasted work)."""
    devices = jax.device_count()
    chunks = max(1, math.ceil(n / (CHUNK_PER_DEVICE * devices)))
    return math.ceil(n / (chunks * devices)) * devices


def _whole_devices(chunk_size: int) -> int:
    """`chunk_size` rounded up to a multiple of the device count (each device a share)."""
    devices = jax.device_count()
    return math.ceil(int(chunk_size) / devices) * devices


@functools.partial(jax.jit, static_argnames=("max_beats",))
def _base_steady_state(base, smoothing, solver, tol, max_beats):
    return steady_state(base, smoothing=smoothing, solver=solver, tol=tol, max_beats=max_beats)


def _reference_state(base, smoothing, solver, tol, max_beats):
    """The base's steady state (Smith's start if that fails).
    From it a cohort member needs ~11 beats instead of ~13, and the slowest of a chunk
    (which all its lanes wait for) 12-13 instead of 15-19 (measured, IMI)."""
    found = _base_steady_state(base, smoothing, solver, tol, max_beats)
    y = np.asarray(found.y_start)
    ok = bool(found.converged) and np.isfinite(y).all()
    return y if ok else np.asarray(initial_state(base))


def _reference(base, names, values, smoothing, solver, tol, max_beats, n_points, chunk_size,
               lanes, mesh) -> Reference:  # fmt: skip
    """The `Reference` of a cohort: the base's steady state, and the slope of the steady
    state along each varied parameter by a secant over the members' spread (its standard
    deviation; 1e-3 of the value where they do not spread), solved in one chunk (the base
    and one lane per parameter, from the base's steady state). No slope if a lane fails.
    From the slope a member needs fewer beats than from `warm_start` (IMI, 128 members:
    9.4 beats instead of 10.9 on average, 13 at most either way)."""
    y_ref = _reference_state(base, smoothing, solver, tol, max_beats)
    theta0 = np.array([float(getattr(base, n)) for n in names])
    d = len(names)
    none = Reference(y_ref, theta0, np.zeros((len(y_ref), d)), np.asarray(False))
    if d + 1 > chunk_size:
        return none
    spread = np.nanstd(values, axis=0) if len(values) > 1 else np.zeros(d)
    step = np.where(np.isfinite(spread) & (spread > 0), spread, 1e-3 * np.abs(theta0))
    step = np.where(step > 0, step, 1e-3)
    theta = np.tile(theta0, (chunk_size, 1))
    theta[np.arange(d), np.arange(d)] += step
    if not _check_members(base, names, theta[:d])[0].all():
        return none
    base_np, sm_np = (jax.tree.map(np.asarray, x) for x in (base, smoothing))
    active = np.arange(chunk_size) <= d
    found = _solve_lanes(base_np, theta, none, np.tile(y_ref, (chunk_size, 1)), active,
                         active, solver, tol, max_beats, sm_np, names, max_beats, n_points,
                         lanes, mesh)  # fmt: skip
    if not (names_of(found["result"])[: d + 1] == "converged").all():
        return none
    y = found["best_y"]
    slope = (y[:d] - y[d]).T / step
    return Reference(y[d], theta0, slope, np.asarray(True))


def _run_chunk(base, names, values, ref, smoothing, solver, tol, max_beats, n_points,
               chunk_size, lanes, mesh):  # fmt: skip
    """(rows of the cohort table for `values` (m <= chunk_size members, padded to fixed
    shape; the padding is not run), the lane-beats its loops ran (`anderson_lanes`)).

    Above `RETRY_RTOL` the chunk runs at most `FIRST_PASS_BEATS` beats; its unconverged
    members run again, from their best state, at `RETRY_RTOL` with all `max_beats` (their `beats`
    count both runs)."""
    m = len(values)
    valid, detail = _check_members(base, names, values)
    base_row = np.array([float(getattr(base, n)) for n in names])
    theta = np.tile(base_row, (chunk_size, 1))
    theta[:m][valid] = values[valid]
    base_np = jax.tree.map(np.asarray, base)
    sm_np = jax.tree.map(np.asarray, smoothing)
    lane_beats = 0

    def solve(theta, starts, given, active, solver, beat_limit):
        nonlocal lane_beats
        out = _solve_lanes(base_np, theta, ref, starts, given, active, solver, tol, beat_limit,
                           sm_np, names, max_beats, n_points, lanes, mesh)  # fmt: skip
        lane_beats += int(out.pop("lane_beats").sum())
        return out

    first_rtol = float(solver.rtol)
    retrying = first_rtol > RETRY_RTOL
    active = np.zeros(chunk_size, bool)
    active[:m] = valid
    no_starts = np.zeros((chunk_size, len(ref.y))), np.zeros(chunk_size, bool)
    out = solve(theta, *no_starts, active, solver, FIRST_PASS_BEATS if retrying else max_beats)
    retry = active & (names_of(out["result"]) == "max_beats")
    if retrying and retry.any():  # from the best state of the first pass
        again = solve(theta, out["best_y"], retry, retry, with_tolerance(solver, RETRY_RTOL),
                      max_beats)  # fmt: skip
        first_beats = out["beats"]
        out = jax.tree.map(lambda a, b: np.where(_lanes(retry, a), b, a), out, again)
        out["beats"] = np.where(retry, first_beats + out["beats"], out["beats"])
    results = names_of(out["result"])
    rows = []
    for i in range(m):
        row = {n: float(v) for n, v in zip(names, values[i])}
        metrics = dict.fromkeys(cohort_metrics(base), math.nan)
        status, note = "invalid_parameters", detail[i]
        if valid[i]:
            status = str(results[i])
            if status == "solver_failure":
                note = "the integrator failed or a state was not finite"
            else:
                member = _member(base_np, names, values[i])
                metrics.update({k: float(v[i]) for k, v in out["metrics"].items()})
                metrics.update(_event_metrics(member, out, i, n_points, smoothing))
                missing = [k for k, v in metrics.items() if not math.isfinite(v)]
                if status == "max_beats":
                    note = f"not steady after {int(out['beats'][i])} beats; last beat's metrics"
                elif status == "nonphysical":
                    ranges = {k: tuple(x[i] for x in v) for k, v in out["ranges"].items()}
                    note = nonphysical_detail(ranges, member)
                elif missing:
                    note = "no value (event not found): " + ", ".join(missing)
                if retry[i]:
                    rerun = f"run again at rtol {RETRY_RTOL:g} (not steady at {first_rtol:g})"
                    note = f"{rerun}; {note}" if note else rerun
        rows.append(
            dict(row, **metrics, status=status, beats=int(out["beats"][i]) if valid[i] else 0,
                 change=float(out["change"][i]) if valid[i] else math.nan, detail=note)
        )  # fmt: skip
    return rows, lane_beats


def _member(base_np, names, values):
    """A member's `Parameters` for the host's metrics: the base (numpy leaves) with the
    member's `values` of `names` (validated by `_check_members`, so not again)."""
    return eqx.tree_at(lambda p: [getattr(p, n) for n in names], base_np,
                       [np.asarray(v, np.float64) for v in values])  # fmt: skip


def _lanes(mask, a):
    """`mask` (chunk,) shaped to broadcast against `a` (chunk, ...)."""
    return mask.reshape(mask.shape + (1,) * (a.ndim - 1))


def _event_metrics(member, out, i, n_points, smoothing):
    """The located metrics of member `i` (its `Parameters`) from its sampled signals."""
    ts = np.linspace(0.0, float(member.period), n_points)
    traces = {k: v[i] for k, v in out["signals"].items()}
    events = event_metrics(ts, traces, member, "smooth", smoothing)
    return {k: float(events[k]) for k in cohort_metrics(member) if k in events}


def simulate_cohort(
    base,
    members,
    *,
    chunk_size: int | None = None,
    lanes: int = LANES_PER_DEVICE,
    tol: float = 1e-6,
    max_beats: int = 60,
    solver: Solver | None = None,
    smoothing: Smoothing | None = None,
    n_points: int = 1001,
    progress: bool = True,
    on_chunk=None,
    skip_chunks=(),
) -> pd.DataFrame:
    """Steady states and metrics of a cohort (smooth valve law).

    **Arguments:**
    - `base`: `Parameters` for everything not varied (e.g. `cvsjax.preset("imi")`).
    - `members`: a DataFrame (or mapping name -> array) of parameter values, one row per
      member, columns flat parameter names.
    - `chunk_size`: members per compiled call and checkpoint (default
      `default_chunk_size`); the last chunk is padded (the padding is not run), so the whole
      cohort compiles once.
    - `lanes`: members in flight per device; a lane whose member stops takes the chunk's
      next waiting member in the same loop (`cvsjax.solve.steady.anderson_lanes`).
    - `tol`, `max_beats`: steady-state tolerance and beat limit (Anderson, as `simulate`).
      Every member starts from the base's steady state moved along its slope
      (`predicted_start`; `warm_start` where that fails).
    - `solver`: the integrator, default `cohort_solver()` (the default integrator at rtol =
      atol = `COHORT_RTOL`, which says why 1e-5); a member that needs more than its `max_steps`
      steps in a beat is a solver failure.
    - `n_points`: samples of the beat from which the metrics are located.
    - `on_chunk(index, rows)`: called after each chunk (checkpoints); chunks whose index
      is in `skip_chunks` are not run (already done).

    **Returns:** a DataFrame: `member`, the parameters, every metric of `cohort_metrics(base)`
    (units `cvsjax.METRIC_UNITS`), `status` (`STATUSES`), `beats`, `change`, `detail`;
    `attrs["lane_utilisation"]`: the members' beats over the lane-beats the loops ran (the
    chunks run by this call; NaN if none).
    """
    table = pd.DataFrame(members)
    names = tuple(table.columns)
    check_names(dict.fromkeys(names))
    values = table.to_numpy(dtype=float)
    smoothing = Smoothing.or_default(smoothing)
    chunk_size = _whole_devices(chunk_size or default_chunk_size(len(values)))
    solver = cohort_solver() if solver is None else resolve(solver, "smooth")
    mesh = _mesh()
    ref = None
    n_chunks = math.ceil(len(values) / chunk_size)
    rows: list[dict] = []
    lane_beats = 0
    bar = _progress_bar(len(values), progress)
    skip = set(skip_chunks)
    for c in range(n_chunks):
        lo, hi = c * chunk_size, min((c + 1) * chunk_size, len(values))
        if c in skip:
            bar.update(hi - lo)
            continue
        if ref is None:
            ref = _reference(base, names, values, smoothing, solver, tol, max_beats, n_points,
                             chunk_size, lanes, mesh)  # fmt: skip
        chunk_rows, chunk_lane_beats = _run_chunk(
            base, names, values[lo:hi], ref, smoothing, solver, tol, max_beats, n_points,
            chunk_size, lanes, mesh,
        )  # fmt: skip
        lane_beats += chunk_lane_beats
        for j, r in enumerate(chunk_rows):
            r["member"] = lo + j
        rows.extend(chunk_rows)
        if on_chunk is not None:
            on_chunk(c, chunk_rows)
        bar.update(hi - lo)
        bar.set_postfix(failed=sum(r["status"] != "converged" for r in rows))
    bar.close()
    table = _ordered(pd.DataFrame(rows), names, base)
    used = table["beats"].sum() / lane_beats if lane_beats else math.nan
    table.attrs["lane_utilisation"] = used
    return table


def _ordered(df: pd.DataFrame, names, base) -> pd.DataFrame:
    cols = ["member", *names, *cohort_metrics(base), "status", "beats", "change", "detail"]
    if df.empty:
        return pd.DataFrame(columns=cols)
    return df[cols].sort_values("member").reset_index(drop=True)


def _progress_bar(total, show):
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="member", desc="cohort", disable=not show, file=sys.stderr,
                dynamic_ncols=True, mininterval=1.0)  # fmt: skip


# --- cvsjax sweep ------------------------------------------------------------------------


STATE_FILE = "sweep_state.json"
CHUNK_DIR = "chunks"


def run_sweep(config_path, out, *, resume: bool = False, progress: bool = True) -> pd.DataFrame:
    """`cvsjax sweep`: sample the config's cohort, simulate it chunk by chunk, write
    `out/cohort.csv` and `out/cohort.png`.

    Each finished chunk is saved (atomically) to `out/chunks/`; `resume=True` continues
    a killed run of the same config, running only the chunks not saved, so the final
    table has every member exactly once and equals an uninterrupted run's. On several
    processes (`jax.distributed`), every process runs this; process 0 alone reads and writes
    `out` (it need not be shared) and tells the others which chunks are done.
    """
    config = load_sweep_config(config_path)
    base = config.base()
    members = config.members()
    chunk_size = _whole_devices(config.chunk_size or default_chunk_size(len(members)))
    state = {"config_sha256": config.text_sha256, "members": len(members),
             "chunk_size": chunk_size, "columns": list(members.columns)}  # fmt: skip
    state_path = os.path.join(out, STATE_FILE)
    chunk_dir = os.path.join(out, CHUNK_DIR)
    writer = jax.process_index() == 0  # on several processes, process 0 alone reads and writes
    progress = progress and writer
    found = None
    if writer:
        try:
            found = {"done": sorted(_saved_chunks(out, state, resume, progress))}
        except ConfigError as err:
            found = {"error": str(err)}
        found["config_sha256"] = config.text_sha256
    found = _from_process_0(found)
    if "error" in found:
        raise ConfigError(found["error"])
    if found["config_sha256"] != config.text_sha256:
        raise ConfigError(f"{config_path}: process {jax.process_index()} read a different config "
                          "from process 0's")  # fmt: skip
    done = set(found["done"])  # chunks saved by an earlier run
    if writer:
        os.makedirs(chunk_dir, exist_ok=True)
        atomic_write_text(state_path, json.dumps(state, indent=2) + "\n")
    if progress:
        sys.stderr.write(
            f"sweep: {len(members)} members of {config.preset}, {chunk_size} per chunk on "
            f"{jax.device_count()} device(s); {len(done)} chunk(s) done\n"
        )

    def save(index, rows):
        if not writer:
            return
        frame = _ordered(pd.DataFrame(rows), tuple(members.columns), base)
        atomic_write(os.path.join(chunk_dir, f"chunk_{index:05d}.csv"),
                     lambda tmp: frame.to_csv(tmp, index=False))  # fmt: skip

    try:
        ours = simulate_cohort(
            base, members, chunk_size=chunk_size, tol=config.tol, max_beats=config.max_beats,
            solver=cohort_solver(config.rtol, integrator=config.integrator), progress=progress,
            on_chunk=save,
            skip_chunks=tuple(done),
        )  # fmt: skip
    except KeyboardInterrupt:
        if not writer:
            raise
        n_done = len([n for n in os.listdir(chunk_dir) if n.endswith(".csv")])
        sys.stderr.write(f"\nsweep: interrupted; {n_done} chunk(s) saved in {chunk_dir}: "
                         "run again with --resume to finish\n")  # fmt: skip
        raise
    if not writer:
        return ours  # the chunks run now (every process gets all their rows)
    frames = [pd.read_csv(os.path.join(chunk_dir, n), keep_default_na=False, na_values=[""])
              for n in sorted(os.listdir(chunk_dir)) if n.endswith(".csv")]  # fmt: skip
    cohort = pd.concat(frames).sort_values("member").reset_index(drop=True)
    if list(cohort["member"]) != list(range(len(members))):
        raise RuntimeError(f"sweep: {chunk_dir} does not hold every member exactly once")
    cohort["detail"] = cohort["detail"].astype(object).fillna("")  # all empty: read as NaN
    cohort.attrs.update(ours.attrs)  # the lane utilisation of the chunks run now
    write_cohort(cohort, out)
    return cohort


def _saved_chunks(out, state, resume, progress) -> set[int]:
    """Indices of the chunks an earlier run of the same sweep saved in `out` (`ConfigError`
    when `out` holds another sweep, or this one without `resume`)."""
    state_path = os.path.join(out, STATE_FILE)
    chunk_dir = os.path.join(out, CHUNK_DIR)
    if not os.path.exists(state_path):
        if resume and progress:
            sys.stderr.write(f"sweep: nothing to resume in {out}; starting\n")
        return set()
    if not resume:
        raise ConfigError(f"{out} holds a sweep already ({state_path}): pass --resume to "
                          "continue it, or choose another --out")  # fmt: skip
    with open(state_path) as f:
        old = json.load(f)
    if old != state:
        what = [k for k in state if old.get(k) != state[k]]
        raise ConfigError(f"{out}: --resume with a different sweep ({', '.join(what)} "
                          f"changed since {state_path} was written)")  # fmt: skip
    names = sorted(os.listdir(chunk_dir)) if os.path.isdir(chunk_dir) else []
    return {int(n[6:-4]) for n in names if n.startswith("chunk_") and n.endswith(".csv")}


def _from_process_0(value):
    """Process 0's `value` (JSON-ready) on every process: what it read from `--out`, so
    that all run the same chunks whether or not `--out` is on a shared file system."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    data = np.frombuffer(json.dumps(value).encode(), np.uint8)
    n = int(multihost_utils.broadcast_one_to_all(np.int64(len(data))))
    buf = np.zeros(n, np.uint8)
    if jax.process_index() == 0:
        buf[:] = data
    return json.loads(bytes(multihost_utils.broadcast_one_to_all(buf)).decode())


def write_cohort(cohort: pd.DataFrame, out) -> None:
    """`out/cohort.csv` (atomic) and the summary figure `out/cohort.png`."""
    atomic_write(os.path.join(out, "cohort.csv"), lambda tmp: cohort.to_csv(tmp, index=False))
    plot_cohort(cohort, os.path.join(out, "cohort.png"))


SUMMARY_METRICS = ("EF", "SV_forward", "regurgitant_fraction", "CO", "P_ao_sys", "EDP")


def plot_cohort(cohort: pd.DataFrame, path) -> None:
    """Histograms of the main metrics over the converged members, with status counts."""
    from cvsjax.analysis.plotting import new_figure, save_figure

    ok = cohort[cohort["status"] == "converged"]
    fig, axes = new_figure(2, 3, figsize=(11, 6.2))
    for ax, m in zip(axes.flat, SUMMARY_METRICS):
        values = ok[m].to_numpy(dtype=float)
        values = values[np.isfinite(values)]
        ax.hist(values, bins=max(5, min(40, int(np.sqrt(max(len(values), 1))) * 2)),
                color="#3b75af", edgecolor="white")  # fmt: skip
        ax.set_xlabel(f"{m} [{cvsjax.METRIC_UNITS[m]}]")
        ax.set_ylabel("members")
        if len(values):
            ax.set_title(f"median {np.median(values):.3g}", fontsize=9)
    counts = ", ".join(f"{s} {int((cohort['status'] == s).sum())}" for s in STATUSES
                       if (cohort["status"] == s).any())  # fmt: skip
    fig.suptitle(f"Cohort of {len(cohort)} members: {counts}")
    save_figure(fig, path, dpi=110)


__all__ = [
    "STATUSES", "COHORT_RTOL", "RETRY_RTOL", "FIRST_PASS_BEATS", "COHORT_METRICS",
    "CHUNK_PER_DEVICE", "LANES_PER_DEVICE", "cohort_metrics", "DESIGNS", "unit_design",
    "SweepConfig", "load_sweep_config", "read_members_csv", "cohort_solver", "warm_start",
    "Reference", "predicted_start",
    "default_chunk_size", "simulate_cohort", "STATE_FILE", "CHUNK_DIR", "run_sweep",
    "write_cohort", "SUMMARY_METRICS", "plot_cohort",
]  # fmt: skip
