"""Global sensitivity estimators on the unit cube: Sobol' indices and Morris screening.

Pure numpy/scipy. The functions build designs in [0, 1]^d and compute indices from model
outputs evaluated elsewhere (map the unit cube to parameter ranges before evaluating).
A failed evaluation is NaN (any non-finite output is treated the same): the estimators drop
what it touches and report how much was used.

Sobol': `saltelli_sample` -> evaluate -> `sobol_indices` (first order: Saltelli et al. 2010;
total: Jansen 1999; percentile bootstrap intervals).
Morris: `morris_sample` -> evaluate -> `morris_indices` (elementary effects of Morris 1991,
mu* of Campolongo et al. 2007).

SALib (1.6) computes the same: `saltelli_sample` is its `sample.sobol` design for the same
seed (rows reordered), and on the same outputs its indices are these to rounding (S1 once its
centring of y over all rows, not A and B, is allowed for); tests/test_against_salib.py, on the
Ishigami function and on a model study. These are kept because a study has members that fail:
SALib has no rule for a NaN output (its indices come out wrong), these drop the rows it
touches per output and report `n_used`; and they take many outputs in one call.
"""

from __future__ import annotations

import numbers
import warnings

import numpy as np
from scipy.stats import qmc

_BOOT_CELLS = 2**22
"""Entries of one bootstrap count matrix (bootstrap samples x rows), bounding memory."""


def _check_int(name, value, minimum=1):
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_levels(levels):
    levels = _check_int("levels", levels, minimum=2)
    if levels % 2:
        raise ValueError(f"levels must be even (step levels / (2 (levels - 1))), got {levels}")
    return levels


def _check_confidence(confidence):
    if not (isinstance(confidence, numbers.Real) and 0.0 < confidence < 1.0):
        raise ValueError(f"confidence must lie strictly between 0 and 1, got {confidence!r}")
    return float(confidence)


def _outputs(y, rows, what):
    """y as (rows, m) floats, and whether it was 1-D."""
    y = np.asarray(y, dtype=float)
    if y.ndim not in (1, 2):
        raise ValueError(f"y must be 1-D or 2-D (rows, outputs), got shape {y.shape}")
    if rows is not None and y.shape[0] != rows:
        raise ValueError(f"y has {y.shape[0]} rows; {what} needs {rows}")
    return (y[:, None] if y.ndim == 1 else y), y.ndim == 1


def _bootstrap_counts(rng, n, n_bootstrap):
    """Yield (k, n) matrices: how often each of n rows is drawn in k bootstrap resamples."""
    chunk = max(1, min(n_bootstrap, _BOOT_CELLS // n))
    for start in range(0, n_bootstrap, chunk):
        k = min(chunk, n_bootstrap - start)
        idx = rng.integers(0, n, size=(k, n)) + n * np.arange(k)[:, None]
        yield np.bincount(idx.ravel(), minlength=k * n).reshape(k, n).astype(float)


def _interval(boot, confidence):
    """Percentile interval over axis 0 of bootstrap replicates (NaN replicates ignored)."""
    alpha = 0.5 * (1.0 - confidence)
    return np.nanquantile(boot, [alpha, 1.0 - alpha], axis=0)


# --------------------------------------------------------------------------- Sobol'


def saltelli_sample(d: int, n: int, seed: int = 0) -> np.ndarray:
    """Saltelli design, shape (n (d + 2), d) in [0, 1)^d: blocks [A; B; AB_1; ...; AB_d] of n
    rows each, AB_i = A with column i from B. A and B are the two halves of a scrambled Sobol'
    sequence in 2 d dimensions; n need not be a power of 2 (balance is then slightly worse)."""
    d, n = _check_int("d", d), _check_int("n", n)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The balance properties", category=UserWarning)
        base = qmc.Sobol(d=2 * d, scramble=True, seed=seed).random(n)
    a, b = base[:, :d], base[:, d:]
    ab = np.repeat(a[None], d, axis=0)  # (d, n, d)
    ab[np.arange(d), :, np.arange(d)] = b.T
    return np.concatenate([a, b, ab.reshape(d * n, d)])


def _sobol_terms(fa, fb, fab):
    """Per-row terms whose means give V, S1 and ST: fa, fb (n,), fab (d, n) -> (n, 2 + 2 d)."""
    return np.column_stack([fa + fb, fa**2 + fb**2, (fb * (fab - fa)).T, ((fa - fab) ** 2).T])


def _sobol_from_means(means, d):
    """(..., 2 + 2 d) term means -> S1, ST of shape (..., d)."""
    var = 0.5 * means[..., 1:2] - (0.5 * means[..., 0:1]) ** 2
    return means[..., 2 : 2 + d] / var, means[..., 2 + d :] / (2.0 * var)


def sobol_indices(y, d, n_bootstrap=1000, confidence=0.95, seed=0) -> dict:
    """First-order and total Sobol' indices from outputs on a `saltelli_sample` design.

    y: (n (d + 2),) or (n (d + 2), m). S1_i = mean(f_B (f_ABi - f_A)) / V (Saltelli 2010),
    ST_i = mean((f_A - f_ABi)^2) / (2 V) (Jansen 1999), V = variance of [f_A; f_B]. Per
    output, a row j is dropped if any of A[j], B[j], AB_i[j] is non-finite. Outputs are
    centred and scaled first (the indices do not change; the S1 estimator is less noisy).
    Intervals: percentile bootstrap over the n rows, the same resample for all blocks.

    Returns "S1", "ST", "S1_low", "S1_high", "ST_low", "ST_high": (d,) for 1-D y, else (d, m);
    "n_used": rows used, int for 1-D y, else (m,).
    """
    d = _check_int("d", d)
    n_bootstrap = _check_int("n_bootstrap", n_bootstrap)
    confidence = _check_confidence(confidence)
    y2, flat = _outputs(y, None, "")
    rows = y2.shape[0]
    if rows == 0 or rows % (d + 2):
        raise ValueError(
            f"y has {rows} rows, which is not n * (d + 2) = n * {d + 2} for an integer n >= 1 "
            f"(d = {d}; expected blocks [A; B; AB_1..AB_{d}] of n rows each)"
        )
    n = rows // (d + 2)
    blocks = y2.reshape(d + 2, n, -1)  # (d + 2, n, m)
    m = blocks.shape[2]
    est = np.full((6, d, m), np.nan)  # S1, ST, S1_low, S1_high, ST_low, ST_high
    n_used = np.zeros(m, dtype=int)
    for k in range(m):
        f = blocks[:, :, k]
        f = f[:, np.isfinite(f).all(axis=0)]
        n_used[k] = f.shape[1]
        if n_used[k] < 2:
            raise ValueError(
                f"output {k}: only {n_used[k]} of {n} rows have finite A, B and AB values; "
                "at least 2 are needed"
            )
        ref = f[:2].ravel()
        mean, std = ref.mean(), ref.std()
        if not std > 8 * np.finfo(float).eps * abs(mean):
            raise ValueError(f"output {k} has zero variance over the sample: indices undefined")
        f = (f - mean) / std
        terms = _sobol_terms(f[0], f[1], f[2:])
        est[0, :, k], est[1, :, k] = _sobol_from_means(terms.mean(axis=0), d)
        rng = np.random.default_rng(seed)
        counts = _bootstrap_counts(rng, n_used[k], n_bootstrap)
        means = np.concatenate([c @ terms for c in counts]) / n_used[k]  # (n_bootstrap, .)
        with np.errstate(divide="ignore", invalid="ignore"):
            s1_boot, st_boot = _sobol_from_means(means, d)
        est[2:4, :, k] = _interval(s1_boot, confidence)
        est[4:6, :, k] = _interval(st_boot, confidence)
    if flat:
        est, n_used = est[..., 0], int(n_used[0])
    names = ("S1", "ST", "S1_low", "S1_high", "ST_low", "ST_high")
    return {**dict(zip(names, est)), "n_used": n_used}


# --------------------------------------------------------------------------- Morris


def morris_sample(d: int, r: int, levels: int = 4, seed: int = 0) -> np.ndarray:
    """Morris trajectories, shape (r (d + 1), d) on the grid {0, 1/(levels-1), ..., 1}.

    Each trajectory starts at a uniformly drawn grid point and moves one coordinate per step,
    in random order, by delta = levels / (2 (levels - 1)); the sign is the one that stays in
    [0, 1] (for an even number of levels exactly one does). Trajectory t is rows
    t (d + 1) ... t (d + 1) + d."""
    d, r, levels = _check_int("d", d), _check_int("r", r), _check_levels(levels)
    rng = np.random.default_rng(seed)
    half = levels // 2  # delta in grid steps
    start = rng.integers(0, levels, size=(r, d))
    step = np.where(start < half, half, -half)
    order = rng.permuted(np.tile(np.arange(d), (r, 1)), axis=1)  # (r, d): coordinate moved
    moved = np.zeros((r, d + 1, d), dtype=int)  # moved[t, k, i]: coordinate i moved by step k
    moved[np.arange(r)[:, None], np.arange(1, d + 1)[None], order] = 1
    grid = start[:, None] + step[:, None] * np.cumsum(moved, axis=1)
    return (grid / (levels - 1)).reshape(r * (d + 1), d)


def morris_indices(x, y, r, n_bootstrap=1000, seed=0, confidence=0.95) -> dict:
    """Morris screening from outputs on a `morris_sample` design.

    x: (r (d + 1), d) design; y: (r (d + 1),) or (r (d + 1), m). The elementary effect of
    the coordinate i changed between consecutive points of a trajectory (read from x) is
    (y_{k+1} - y_k) / (x_{k+1,i} - x_{k,i}): per unit of the unit-cube coordinate. Effects
    touching a non-finite output are dropped.

    Returns "mu", "mu_star" (mean |effect|), "sigma" (std, ddof 1; NaN with one effect),
    "mu_star_low", "mu_star_high" (percentile bootstrap over trajectories) and
    "n_used" (effects used): (d,) for 1-D y, else (d, m).
    """
    r = _check_int("r", r)
    n_bootstrap = _check_int("n_bootstrap", n_bootstrap)
    confidence = _check_confidence(confidence)
    x = np.asarray(x, dtype=float)
    if x.ndim != 2 or x.shape[0] != r * (x.shape[1] + 1) or not np.isfinite(x).all():
        raise ValueError(
            f"x must be a finite (r (d + 1), d) trajectory design with r = {r}, got shape {x.shape}"
        )
    d = x.shape[1]
    y2, flat = _outputs(y, r * (d + 1), f"x with r = {r} trajectories of d + 1 = {d + 1} points")
    dx = np.diff(x.reshape(r, d + 1, d), axis=1)  # (r, step, coordinate)
    changed = np.abs(dx) > 1e-12
    if not ((changed.sum(axis=2) == 1).all() and (changed.sum(axis=1) == 1).all()):
        raise ValueError(
            "x is not a trajectory design: each step must change exactly one coordinate and "
            "each trajectory must change every coordinate once"
        )
    coord = changed.argmax(axis=2)  # (r, d)
    t = np.arange(r)[:, None]
    dy = np.diff(y2.reshape(r, d + 1, -1), axis=1)  # (r, step, m)
    ee = np.empty_like(dy)
    ee[t, coord] = dy / dx[t, np.arange(d)[None], coord][..., None]  # (r, coordinate, m)
    ok = np.isfinite(ee)
    n_used = ok.sum(axis=0)
    if (n_used == 0).any():
        i, k = np.argwhere(n_used == 0)[0]
        raise ValueError(f"parameter {i}, output {k}: no finite elementary effects")
    e0 = np.where(ok, ee, 0.0)
    mu = e0.sum(axis=0) / n_used
    mu_star = np.abs(e0).sum(axis=0) / n_used
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.sqrt((np.where(ok, ee - mu, 0.0) ** 2).sum(axis=0) / (n_used - 1))
    sigma[n_used < 2] = np.nan
    rng = np.random.default_rng(seed)
    abs_flat, ok_flat = np.abs(e0).reshape(r, -1), ok.reshape(r, -1).astype(float)
    boot = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for counts in _bootstrap_counts(rng, r, n_bootstrap):
            boot.append((counts @ abs_flat) / (counts @ ok_flat))
    low, high = _interval(np.concatenate(boot), confidence).reshape(2, *mu.shape)
    out = {"mu": mu, "mu_star": mu_star, "sigma": sigma}
    out |= {"mu_star_low": low, "mu_star_high": high, "n_used": n_used}
    return {key: v[:, 0] for key, v in out.items()} if flat else out


__all__ = ["saltelli_sample", "sobol_indices", "morris_sample", "morris_indices"]
