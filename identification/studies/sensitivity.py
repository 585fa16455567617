"""Which parameters drive which metric: local (forward-mode) and global (Sobol', Morris).

- `local`: normalised sensitivities d log(metric) / d log(parameter) at a parameter point,
  and semi-normalised waveform sensitivities theta * d signal(t) / d theta, by forward-mode
  derivatives through the periodic steady state (implicit function theorem; smooth law).
- `sobol`, `morris`: global indices over uniform ranges (default +-30 % of each value),
  every design point a member of one vmapped cohort (`identification.studies.cohort`); members
  that do not converge are NaN and dropped by the estimators
  (`identification.studies.global_sensitivity`), with the count reported.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from cvsjax.analysis.plotting import new_figure, save_figure
from cvsjax.files import atomic_write
from cvsjax.model.equations import SIGNAL_UNITS, signals_on_grid
from cvsjax.model.metrics import METRIC_UNITS, WAVEFORM_METRICS, beat_metrics, waveform_metric_names
from cvsjax.model.parameters import check_names, suggest, with_values
from cvsjax.model.smoothing import Smoothing
from cvsjax.solve.integrate import beat
from cvsjax.solve.solver import resolve
from cvsjax.solve.steady import steady_state

from . import global_sensitivity as gsa
from .cohort import COHORT_METRICS, cohort_metrics, simulate_cohort

METHODS = ("local", "sobol", "morris")
DIFFERENTIABLE_METRICS = WAVEFORM_METRICS
"""Metrics with a derivative (extrema and integrals); valve timings and EDP have none."""
WAVEFORM_SIGNALS = ("P_lv", "P_ao", "V_lv", "Q_mt", "A_mt")


def check_request(names, metrics, method, params=None):
    """`ValueError` naming an unknown parameter, metric or method (with a suggestion); the
    metrics valid for `params`' configuration (default: the paper's)."""
    if method not in METHODS:
        raise ValueError(f"method {method!r}{suggest(method, METHODS)}: expected one of "
                         f"{', '.join(METHODS)}")  # fmt: skip
    if not names:
        raise ValueError("no parameters given: name at least one, e.g. Ks,dc")
    check_names(dict.fromkeys(names))
    located = COHORT_METRICS if params is None else cohort_metrics(params)
    differentiable = DIFFERENTIABLE_METRICS if params is None else waveform_metric_names(params)
    valid = differentiable if method == "local" else located
    for m in metrics:
        if m not in valid:
            why = " (no derivative: use --method sobol or morris)" if m in located else ""
            raise ValueError(f"metric {m!r}{why or suggest(m, valid)}: expected one of "
                             f"{', '.join(valid)}")  # fmt: skip


@functools.partial(jax.jit, static_argnames=("names", "metrics", "signals", "n_points"))
def _local_jacobian(base, theta, smoothing, solver, tol, names, metrics, signals, n_points):
    def outputs(theta):
        p = with_values(base, **dict(zip(names, theta)))
        steady = steady_state(p, smoothing=smoothing, solver=solver, tol=tol)
        b = beat(p, steady.y_start, smoothing=smoothing, solver=solver, n_points=n_points)
        m = beat_metrics(p, b.ts, b.trace)
        sig = signals_on_grid(p, b.ts, b.trace)
        out = (jnp.stack([m[k] for k in metrics]), jnp.stack([sig[s] for s in signals]))
        return out, (out, steady.converged, b.ts)

    jac, (values, ok, ts) = jax.jacfwd(outputs, has_aux=True)(theta)
    return values, jac, ok, ts


def local(params, names, metrics=DIFFERENTIABLE_METRICS, *, smoothing=None, n_points=501,
          signals=WAVEFORM_SIGNALS, solver=None, tol=1e-6):  # fmt: skip
    """Local sensitivities at `params` (smooth law, steady state to `tol`, integrator
    `solver`, default Rodas4 at 1e-6).

    **Returns:** `(table, waveforms)`: `table` a DataFrame indexed by metric with a column
    per parameter, d log(metric) / d log(parameter) (NaN where the metric is 0);
    `waveforms` a DataFrame with `t` [s] and, per signal and parameter,
    `SIGNAL:PARAMETER` = parameter * d signal / d parameter [the signal's unit].
    """
    names, metrics, signals = tuple(names), tuple(metrics), tuple(signals)
    check_request(names, metrics, "local", params)
    smoothing = Smoothing.or_default(smoothing)
    theta = jnp.asarray([float(getattr(params, n)) for n in names])
    values, (d_metrics, d_signals), ok, ts = _local_jacobian(
        params, theta, smoothing, resolve(solver, "smooth"), tol, names, metrics, signals,
        n_points,
    )  # fmt: skip
    if not bool(ok):
        raise RuntimeError("sensitivity: the steady state did not converge at this point")
    values, theta_np = np.asarray(values[0]), np.asarray(theta)
    d_metrics = np.asarray(d_metrics)
    with np.errstate(divide="ignore", invalid="ignore"):
        norm = np.where(values[:, None] != 0, d_metrics * theta_np / values[:, None], np.nan)
    table = pd.DataFrame(norm, index=pd.Index(metrics, name="metric"), columns=list(names))
    wave = {"t": np.asarray(ts)}
    d_signals = np.asarray(d_signals)
    for i, s in enumerate(signals):
        for j, n in enumerate(names):
            wave[f"{s}:{n}"] = d_signals[i, :, j] * theta_np[j]
    return table, pd.DataFrame(wave)


def _bounds(params, names, spread, bounds):
    bounds = dict(bounds or {})
    out = []
    for n in names:
        v = float(getattr(params, n))
        lo, hi = bounds.get(n, (v * (1 - spread), v * (1 + spread)))
        out.append((lo, hi))
    return np.array(out)


def _evaluate(params, names, unit, spread, bounds, progress, chunk_size, solver, tol):
    b = _bounds(params, names, spread, bounds)
    members = pd.DataFrame(b[:, 0] + unit * (b[:, 1] - b[:, 0]), columns=list(names))
    return simulate_cohort(params, members, progress=progress, chunk_size=chunk_size,
                           solver=solver, tol=tol)  # fmt: skip


def _outputs(cohort, metrics):
    y = cohort[list(metrics)].to_numpy(float)
    return np.where((cohort["status"] == "converged").to_numpy()[:, None], y, np.nan)


def _tidy(idx, names, metrics, keys, n_used) -> pd.DataFrame:
    """One row per (metric, parameter) from estimator arrays of shape (parameters, metrics)."""
    return pd.DataFrame(
        dict(metric=m, parameter=p, **{k: float(idx[k][i, j]) for k in keys},
             n_used=int(n_used[i, j]))
        for j, m in enumerate(metrics) for i, p in enumerate(names)
    )  # fmt: skip


def sobol(params, names, metrics, *, n=64, spread=0.3, bounds=None, seed=0, progress=True,
          chunk_size=None, solver=None, tol=1e-6):  # fmt: skip
    """First-order and total Sobol' indices with 95 % bootstrap intervals (the design points
    a cohort: `solver`, `tol` as `simulate_cohort`'s).

    Parameters uniform on [v (1 - spread), v (1 + spread)] (or `bounds`: name -> (lo, hi));
    n (d + 2) model runs (Saltelli design, `n` base rows). **Returns:** `(table, cohort)`:
    one row per (metric, parameter) with S1, S1_low, S1_high, ST, ST_low, ST_high, n_used;
    and the cohort of design points.
    """
    names, metrics = tuple(names), tuple(metrics)
    check_request(names, metrics, "sobol", params)
    unit = gsa.saltelli_sample(len(names), n, seed)
    cohort = _evaluate(params, names, unit, spread, bounds, progress, chunk_size, solver, tol)
    idx = gsa.sobol_indices(_outputs(cohort, metrics), len(names), seed=seed)
    n_used = np.broadcast_to(idx["n_used"], (len(names), len(metrics)))
    return _tidy(idx, names, metrics, ("S1", "S1_low", "S1_high", "ST", "ST_low", "ST_high"),
                 n_used), cohort  # fmt: skip


def morris(params, names, metrics, *, r=20, levels=4, spread=0.3, bounds=None, seed=0,
           progress=True, chunk_size=None, solver=None, tol=1e-6):  # fmt: skip
    """Morris screening: mu, mu* (with 95 % bootstrap interval) and sigma of the elementary
    effects, per unit of each parameter's range [metric unit], r (d + 1) model runs
    (`solver`, `tol` as `simulate_cohort`'s).

    **Returns:** `(table, cohort)` as `sobol`.
    """
    names, metrics = tuple(names), tuple(metrics)
    check_request(names, metrics, "morris", params)
    unit = gsa.morris_sample(len(names), r, levels, seed)
    cohort = _evaluate(params, names, unit, spread, bounds, progress, chunk_size, solver, tol)
    idx = gsa.morris_indices(unit, _outputs(cohort, metrics), r, seed=seed)
    keys = ("mu", "mu_star", "mu_star_low", "mu_star_high", "sigma")
    return _tidy(idx, names, metrics, keys, idx["n_used"]), cohort


# --- figures and files ---------------------------------------------------------------------


def plot_local(table: pd.DataFrame, path) -> None:
    """Heatmap of d log(metric) / d log(parameter)."""
    values = table.to_numpy(float)
    lim = max(float(np.nanmax(np.abs(values))), 1e-12)
    fig, ax = new_figure(figsize=(1.2 * table.shape[1] + 3, 0.45 * table.shape[0] + 1.8))
    im = ax.imshow(values, cmap="RdBu_r", vmin=-lim, vmax=lim, aspect="auto")
    ax.set_xticks(range(table.shape[1]), table.columns)
    ax.set_yticks(range(table.shape[0]), [f"{m} [{METRIC_UNITS[m]}]" for m in table.index])
    for (i, j), v in np.ndenumerate(values):
        ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=8,
                color="white" if abs(v) > 0.6 * lim else "black")  # fmt: skip
    fig.colorbar(im, ax=ax, label="d log(metric) / d log(parameter)")
    ax.set_title("Local sensitivities at the steady state")
    save_figure(fig, path, dpi=110)


def plot_waveforms(waves: pd.DataFrame, names, path, signals=WAVEFORM_SIGNALS) -> None:
    """theta * d signal / d theta over the beat, a panel per signal."""
    signals = [s for s in signals if f"{s}:{names[0]}" in waves]
    fig, axes = new_figure(len(signals), 1, figsize=(8, 2.1 * len(signals)), sharex=True)
    for ax, s in zip(np.atleast_1d(axes), signals):
        for n in names:
            ax.plot(waves["t"], waves[f"{s}:{n}"], label=n, lw=1.3)
        ax.set_ylabel(f"{s} [{SIGNAL_UNITS[s]}]", fontsize=9)
        ax.axhline(0, color="0.7", lw=0.6)
    np.atleast_1d(axes)[0].legend(ncol=3, fontsize=8, loc="upper right")
    np.atleast_1d(axes)[0].set_title("theta * d signal / d theta (change per 100 % change)")
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    save_figure(fig, path, dpi=110)


def plot_global(table: pd.DataFrame, method: str, path) -> None:
    """Bars per metric: S1 and ST (Sobol') or mu* (Morris), with 95 % intervals."""
    metrics = list(dict.fromkeys(table["metric"]))
    fig, axes = new_figure(1, len(metrics), figsize=(3.4 * len(metrics) + 0.5, 3.6),
                             squeeze=False)  # fmt: skip
    for ax, m in zip(axes[0], metrics):
        t = table[table["metric"] == m]
        x = np.arange(len(t))
        if method == "sobol":
            for k, (key, dx) in enumerate((("S1", -0.2), ("ST", 0.2))):
                err = np.abs([t[key] - t[f"{key}_low"], t[f"{key}_high"] - t[key]])
                ax.bar(x + dx, t[key], 0.4, yerr=err, capsize=2, label=key,
                       color=("#3b75af", "#ef8636")[k])  # fmt: skip
            ax.set_ylim(min(0.0, float(t["S1_low"].min())), max(1.0, float(t["ST_high"].max())))
        else:
            err = np.abs([t["mu_star"] - t["mu_star_low"], t["mu_star_high"] - t["mu_star"]])
            ax.bar(x, t["mu_star"], 0.6, yerr=err, capsize=2, color="#3b75af", label="mu*")
            ax.plot(x, t["sigma"], "o", color="#ef8636", label="sigma")
            ax.set_ylabel(f"[{METRIC_UNITS[m]}] per range")
        ax.set_xticks(x, t["parameter"], rotation=45)
        ax.set_title(m)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Sobol' indices (95 % bootstrap)" if method == "sobol"
                 else "Morris screening (95 % bootstrap)")  # fmt: skip
    save_figure(fig, path, dpi=110)


def run(params, names, metrics, method, out, *, n=64, spread=0.3, seed=0,
        progress=True) -> dict:  # fmt: skip
    """`cvsjax sensitivity`: compute and write `out/sensitivity.csv` and `.png` (local also
    `waveforms.csv`, `waveforms.png`; global also `cohort.csv` of the design points).
    Returns name -> path of what was written."""
    check_request(tuple(names), tuple(metrics), method, params)
    os.makedirs(out, exist_ok=True)
    path = lambda name: os.path.join(out, name)  # noqa: E731
    written = {"table": path("sensitivity.csv"), "figure": path("sensitivity.png")}
    if method == "local":
        table, waves = local(params, names, metrics)
        atomic_write(written["table"], lambda tmp: table.to_csv(tmp))
        plot_local(table, written["figure"])
        written.update(waveforms=path("waveforms.csv"), waveform_figure=path("waveforms.png"))
        atomic_write(written["waveforms"], lambda tmp: waves.to_csv(tmp, index=False))
        plot_waveforms(waves, names, written["waveform_figure"])
        return written
    if method == "sobol":
        table, cohort = sobol(params, names, metrics, n=n, spread=spread, seed=seed,
                              progress=progress)  # fmt: skip
    else:
        table, cohort = morris(params, names, metrics, r=n, spread=spread, seed=seed,
                               progress=progress)  # fmt: skip
    atomic_write(written["table"], lambda tmp: table.to_csv(tmp, index=False))
    written["cohort"] = path("cohort.csv")
    atomic_write(written["cohort"], lambda tmp: cohort.to_csv(tmp, index=False))
    plot_global(table, method, written["figure"])
    return written


__all__ = ["local", "sobol", "morris", "run", "check_request", "METHODS"]
