"""Synthetic patients: model curves with known parameters, sampled like a measurement."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from cvsjax.data import write_csv
from cvsjax.files import atomic_write_text
from cvsjax.integrate import beat
from cvsjax.model import SIGNAL_NAMES, signals_on_grid
from cvsjax.parameters import Parameters, suggest
from cvsjax.smoothing import Smoothing
from cvsjax.solver import Solver, resolve
from cvsjax.steady import steady_state

DEFAULT_SIGNALS = ("P_lv", "P_ao", "P_pu", "Q_mt")


SYNTH_TOL = 1e-8
"""Steady-state tolerance of synthetic data (below any fit's noise floor)."""


@jax.jit
def _curves(params, smoothing, ts, solver, tol):
    steady = steady_state(params, smoothing=smoothing, solver=solver, tol=tol, max_beats=60)
    tau = jnp.mod(ts, params.period)
    trace = beat(params, steady.y_start, smoothing=smoothing, solver=solver, ts=tau).trace
    return signals_on_grid(params, tau, trace), steady.converged


def synthesize(
    params: Parameters,
    *,
    signals=DEFAULT_SIGNALS,
    noise: float = 0.0,
    rate: float = 500.0,
    beats: int = 1,
    seed: int = 0,
    smoothing: Smoothing | None = None,
    solver: Solver | None = None,
    tol: float = SYNTH_TOL,
):
    """Steady-state curves of `params` (smooth law) sampled at `rate` [Hz] over `beats`
    beats, with Gaussian noise of std `noise` x (max - min) of each clean signal.
    `solver`: the integrator (default Rodas4 at 1e-6); `tol`: steady-state tolerance.

    **Returns:** `(t, values, noise_std)`: times [s], signal -> values in model units, and
    signal -> the noise std used [model unit].
    """
    for s in signals:
        if s not in SIGNAL_NAMES:
            raise ValueError(f"synth: unknown signal {s!r}{suggest(s, SIGNAL_NAMES)}")
    if not rate > 0 or beats < 1 or noise < 0:
        raise ValueError(
            f"synth: rate = {rate}, beats = {beats}, noise = {noise}: expected rate > 0, "
            "beats >= 1, noise >= 0"
        )
    smoothing = Smoothing() if smoothing is None else smoothing
    period = float(params.period)
    t = np.arange(int(round(beats * period * rate))) / rate
    curves, ok = _curves(params, smoothing, jnp.asarray(t), resolve(solver, "smooth"), tol)
    if not bool(ok):
        raise RuntimeError("synth: the model did not reach a periodic steady state")
    rng = np.random.default_rng(seed)
    values, std = {}, {}
    for s in signals:
        clean = np.asarray(curves[s])
        std[s] = float(noise * np.ptp(clean))
        values[s] = clean + std[s] * rng.standard_normal(clean.shape)
    return t, values, std


def write_synthetic(path, params: Parameters, *, how: str = "", **kwargs) -> dict:
    """Write `path` (CSV), its sidecar (`.json`: noise std and HR) and `.truth.json` (every
    parameter value, and `how` it was made). Returns the paths written."""
    t, values, std = synthesize(params, **kwargs)
    stem = os.path.splitext(path)[0]
    sidecar = {
        "noise": {s: v for s, v in std.items() if v > 0},
        "scalars": {"HR": float(params.HR)},
    }
    truth = {
        "parameters": params.to_dict(),
        "made_by": how,
        **{k: _plain(v) for k, v in kwargs.items()},
    }
    write_csv(path, t, values)
    atomic_write_text(stem + ".json", json.dumps(sidecar, indent=2) + "\n")
    atomic_write_text(stem + ".truth.json", json.dumps(truth, indent=2) + "\n")
    return {"data": path, "sidecar": stem + ".json", "truth": stem + ".truth.json"}


def _plain(v):
    if isinstance(v, tuple | list):
        return list(v)
    if isinstance(v, Smoothing):
        return {k: float(getattr(v, k)) for k in ("pressure", "flow", "area", "offset", "relax")}
    return v
