"""Sobol' indices and Morris screening (identification.studies.global_sensitivity) on known
functions."""

import warnings

import numpy as np
import pytest

from identification.studies.global_sensitivity import (
    morris_indices,
    morris_sample,
    saltelli_sample,
    sobol_indices,
)

A_ISH, B_ISH = 7.0, 0.1


def ishigami(u, a=A_ISH, b=B_ISH):
    """Ishigami on [-pi, pi]^3 from unit-cube points u (rows, >= 3); extra columns are dummies."""
    x = -np.pi + 2.0 * np.pi * u
    return np.sin(x[:, 0]) + a * np.sin(x[:, 1]) ** 2 + b * x[:, 2] ** 4 * np.sin(x[:, 0])


def ishigami_indices(a=A_ISH, b=B_ISH):
    v = a**2 / 8 + b * np.pi**4 / 5 + b**2 * np.pi**8 / 18 + 0.5
    v1, v2 = 0.5 * (1 + b * np.pi**4 / 5) ** 2, a**2 / 8
    v13 = b**2 * np.pi**8 * (1 / 18 - 1 / 50)
    return np.array([v1, v2, 0.0]) / v, np.array([v1 + v13, v2, v13]) / v


S1_ISH, ST_ISH = ishigami_indices()


def iid_saltelli(d, n, rng):
    """The Saltelli block layout on iid uniform A and B (where the bootstrap is calibrated)."""
    a, b = rng.random((n, d)), rng.random((n, d))
    ab = [np.where(np.arange(d) == i, b, a) for i in range(d)]
    return np.concatenate([a, b, *ab])


def covers(res, s1, st):
    lo = np.r_[res["S1_low"], res["ST_low"]]
    hi = np.r_[res["S1_high"], res["ST_high"]]
    return (lo <= np.r_[s1, st]) & (np.r_[s1, st] <= hi)


def test_analytic_ishigami_values():
    np.testing.assert_allclose(S1_ISH, [0.3139, 0.4424, 0.0], atol=1e-4)
    np.testing.assert_allclose(ST_ISH, [0.5576, 0.4424, 0.2437], atol=1e-4)


# --------------------------------------------------------------------------- Saltelli design


@pytest.mark.parametrize("n", [8, 100])  # a power of 2 and not
def test_saltelli_sample_layout(n):
    d = 3
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # scipy's balance warning is silenced inside
        x = saltelli_sample(d, n, seed=4)
    assert x.shape == (n * (d + 2), d)
    assert (x >= 0).all() and (x < 1).all()
    a, b, ab = x[:n], x[n : 2 * n], x[2 * n :].reshape(d, n, d)
    for i in range(d):
        np.testing.assert_array_equal(ab[i][:, i], b[:, i])
        others = np.arange(d) != i
        np.testing.assert_array_equal(ab[i][:, others], a[:, others])
    np.testing.assert_array_equal(x, saltelli_sample(d, n, seed=4))
    assert not np.array_equal(x, saltelli_sample(d, n, seed=5))


# --------------------------------------------------------------------------- Sobol' indices

N_ISH = 2**13


@pytest.mark.parametrize("seed", range(5))
def test_sobol_ishigami(seed):
    x = saltelli_sample(3, N_ISH, seed=seed)
    assert x.shape[0] == N_ISH * 5
    res = sobol_indices(ishigami(x), 3, seed=seed)
    assert res["n_used"] == N_ISH
    np.testing.assert_allclose(res["S1"], S1_ISH, atol=0.02)
    np.testing.assert_allclose(res["ST"], ST_ISH, atol=0.02)
    # On a QMC design the iid bootstrap is conservative (errors here ~1e-3, half-widths ~0.02),
    # so containment is expected every time; calibration is tested on iid designs below.
    assert covers(res, S1_ISH, ST_ISH).all()
    assert (res["S1_high"] - res["S1_low"] < 0.1).all()
    assert (res["ST_high"] - res["ST_low"] < 0.1).all()


def test_sobol_bootstrap_coverage_iid():
    """Percentile intervals at 95 %: 100 independent iid designs x 6 indices. Across 1000 designs
    the coverage is 0.939 (per index 0.931-0.945); batches of 100 lie in 0.930-0.948."""
    rng = np.random.default_rng(2024)
    hits = [
        covers(sobol_indices(ishigami(iid_saltelli(3, 256, rng)), 3, 400, seed=s), S1_ISH, ST_ISH)
        for s in range(100)
    ]
    coverage = np.mean(hits)
    assert 0.90 <= coverage <= 0.98, coverage


def test_sobol_linear_and_confidence_level():
    c = np.array([1.0, 2.0, 3.0])
    x = saltelli_sample(3, 2**12, seed=1)
    res = sobol_indices(x @ c + 100.0, 3, seed=1)  # an offset leaves the indices unchanged
    np.testing.assert_allclose(res["S1"], c**2 / (c**2).sum(), atol=5e-3)
    np.testing.assert_allclose(res["ST"], c**2 / (c**2).sum(), atol=5e-3)
    narrow = sobol_indices(x @ c, 3, confidence=0.5, seed=1)
    assert (narrow["S1_high"] - narrow["S1_low"] < res["S1_high"] - res["S1_low"]).all()


def test_sobol_multiple_outputs_match_single():
    x = saltelli_sample(3, 1000, seed=2)
    y = np.column_stack([ishigami(x), x @ [1.0, -2.0, 0.5]])
    both = sobol_indices(y, 3, n_bootstrap=200, seed=3)
    assert both["S1"].shape == (3, 2) and both["n_used"].shape == (2,)
    for k in range(2):
        alone = sobol_indices(y[:, k], 3, n_bootstrap=200, seed=3)
        for key in ("S1", "ST", "S1_low", "S1_high", "ST_low", "ST_high"):
            assert alone[key].shape == (3,)
            np.testing.assert_allclose(both[key][:, k], alone[key], rtol=1e-12, atol=1e-15)
        assert both["n_used"][k] == alone["n_used"] == 1000


def test_sobol_nan_rows_dropped():
    d, n = 3, 2**12
    x = saltelli_sample(d, n, seed=6)
    clean = ishigami(x)
    y = np.column_stack([clean, clean])
    rng = np.random.default_rng(0)
    bad = rng.choice(y.shape[0], size=int(0.05 * y.shape[0]), replace=False)
    y[bad, 0] = np.nan  # only output 0 fails
    expected_used = n - np.unique(bad % n).size  # row j of any block drops index j
    res = sobol_indices(y, d, n_bootstrap=200)
    np.testing.assert_array_equal(res["n_used"], [expected_used, n])
    assert 0.7 * n < expected_used < 0.85 * n  # ~1 - 0.95^5 of the indices touched
    ref = sobol_indices(clean, d, n_bootstrap=200)
    np.testing.assert_allclose(res["S1"][:, 1], ref["S1"])
    np.testing.assert_allclose(res["S1"][:, 0], ref["S1"], atol=0.02)
    np.testing.assert_allclose(res["ST"][:, 0], ref["ST"], atol=0.02)
    assert np.isfinite([res[k] for k in ("S1_low", "S1_high", "ST_low", "ST_high")]).all()


def test_sobol_too_few_rows():
    y = np.full(4 * 5, np.nan)  # d = 2: 4 blocks of n = 5 rows
    y[[0, 5, 10, 15]] = 1.0  # index 0 complete in every block; 1 row is not enough
    with pytest.raises(ValueError, match="output 0: only 1 of 5 rows"):
        sobol_indices(y, 2)


def test_sobol_zero_variance_names_output():
    x = saltelli_sample(2, 64)
    y = np.column_stack([x[:, 0], x[:, 1], np.full(len(x), 3.0)])
    with pytest.raises(ValueError, match="output 2 has zero variance"):
        sobol_indices(y, 2)


def test_sobol_shape_errors():
    with pytest.raises(ValueError, match=r"y has 21 rows.*n \* 5.*d = 3"):
        sobol_indices(np.zeros(21), 3)
    with pytest.raises(ValueError, match="1-D or 2-D"):
        sobol_indices(np.zeros((10, 1, 1)), 3)


# --------------------------------------------------------------------------- Morris


@pytest.mark.parametrize("levels", [2, 4, 6])
def test_morris_sample_design(levels):
    d, r = 5, 30
    x = morris_sample(d, r, levels=levels, seed=1)
    assert x.shape == (r * (d + 1), d)
    assert (x >= 0).all() and (x <= 1).all()
    np.testing.assert_allclose(x * (levels - 1), np.round(x * (levels - 1)), atol=1e-12)
    delta = levels / (2 * (levels - 1))
    steps = np.diff(x.reshape(r, d + 1, d), axis=1)  # (r, step, coordinate)
    changed = np.abs(steps) > 1e-12
    assert (changed.sum(axis=2) == 1).all() and (changed.sum(axis=1) == 1).all()
    np.testing.assert_allclose(np.abs(steps[changed]), delta)
    assert len({tuple(o) for o in changed.argmax(axis=2)}) > 1  # random order
    assert (steps[changed] > 0).any() and (steps[changed] < 0).any()  # both signs


def test_morris_linear_exact():
    c = np.array([3.0, -2.0, 0.5, 0.0])
    r = 20
    x = morris_sample(4, r, seed=3)
    res = morris_indices(x, x @ c + 7.0, r)
    np.testing.assert_allclose(res["mu_star"], np.abs(c), rtol=1e-12, atol=0)
    np.testing.assert_allclose(res["mu"], c, rtol=1e-12, atol=0)
    np.testing.assert_allclose(res["sigma"], 0.0, atol=1e-12)
    np.testing.assert_allclose(res["mu_star_low"], np.abs(c), rtol=1e-12, atol=0)
    np.testing.assert_allclose(res["mu_star_high"], np.abs(c), rtol=1e-12, atol=0)
    assert res["mu_star"][3] == 0.0
    np.testing.assert_array_equal(res["n_used"], r)


def test_morris_ishigami_with_dummy():
    r = 200
    x = morris_sample(4, r, seed=0)  # x4 is a dummy
    res = morris_indices(x, ishigami(x), r, seed=0)
    assert (res["mu_star"][:3] > 0).all()
    assert res["mu_star"][3] == 0.0 and res["sigma"][3] == 0.0
    # x3 acts only through its interaction with x1 (S1_3 = 0, ST_3 = 0.24): Morris flags it,
    # with a spread of effects at least as large as their mean size.
    assert res["mu_star"][2] > 0.25 * res["mu_star"].max()
    assert res["sigma"][2] > res["mu_star"][2]
    assert (res["mu_star_low"] <= res["mu_star"]).all()
    assert (res["mu_star"] <= res["mu_star_high"]).all()
    assert (res["mu_star_low"][:3] < res["mu_star_high"][:3]).all()


def test_morris_multiple_outputs_and_nan():
    d, r = 4, 10
    c = np.array([1.0, 2.0, -3.0, 0.0])
    x = morris_sample(d, r, seed=5)
    y = np.column_stack([x @ c, ishigami(x)])
    y[d + 2, 0] = np.nan  # trajectory 1, point 1: its first two steps lose their effect
    res = morris_indices(x, y, r, n_bootstrap=200)
    assert res["mu_star"].shape == (d, 2)
    lost = np.diff(x[d + 1 : 2 * d + 2], axis=0)[:2] != 0  # (2 steps, d): coordinates moved
    np.testing.assert_array_equal(res["n_used"][:, 0], r - lost.sum(axis=0))
    np.testing.assert_array_equal(res["n_used"][:, 1], r)
    np.testing.assert_allclose(res["mu_star"][:, 0], np.abs(c), rtol=1e-12)
    alone = morris_indices(x, y[:, 1], r, n_bootstrap=200)
    for key, value in alone.items():
        np.testing.assert_allclose(res[key][:, 1], value, rtol=1e-12)


def test_morris_detects_changed_coordinate_from_x():
    # one hand-made trajectory in d = 2: x2 moves first, then x1
    x = np.array([[0.0, 0.0], [0.0, 2 / 3], [2 / 3, 2 / 3]])
    res = morris_indices(x, x @ [5.0, 1.0], 1, n_bootstrap=10)
    np.testing.assert_allclose(res["mu"], [5.0, 1.0])
    assert np.isnan(res["sigma"]).all()  # one effect each: spread undefined


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda: saltelli_sample(0, 8), "d must be an integer >= 1, got 0"),
        (lambda: saltelli_sample(2.0, 8), "d must be an integer >= 1, got 2.0"),
        (lambda: saltelli_sample(True, 8), "d must be an integer >= 1, got True"),
        (lambda: saltelli_sample(2, -3), "n must be an integer >= 1, got -3"),
        (lambda: sobol_indices(np.zeros(12), 0), "d must be an integer >= 1, got 0"),
        (lambda: sobol_indices(np.arange(12.0), 2, n_bootstrap=0), "n_bootstrap .* got 0"),
        (lambda: sobol_indices(np.arange(12.0), 2, confidence=1.5), "confidence .* got 1.5"),
        (lambda: morris_sample(0, 4), "d must be an integer >= 1, got 0"),
        (lambda: morris_sample(3, 0), "r must be an integer >= 1, got 0"),
        (lambda: morris_sample(3, 2.5), "r must be an integer >= 1, got 2.5"),
        (lambda: morris_sample(3, 4, levels=1), "levels must be an integer >= 2, got 1"),
        (lambda: morris_sample(3, 4, levels=5), "levels must be even .* got 5"),
        (lambda: morris_indices(np.zeros((8, 3)), np.zeros(8), 0), "r must be .* got 0"),
        (lambda: morris_indices(np.zeros((8, 3)), np.zeros(8), 3), r"r = 3, got shape \(8, 3\)"),
        (lambda: morris_indices(morris_sample(3, 2), np.zeros(7), 2), "y has 7 rows.* needs 8"),
        (lambda: morris_indices(np.zeros((8, 3)), np.zeros(8), 2), "not a trajectory design"),
        (lambda: morris_indices(morris_sample(2, 2), np.zeros(6), 2, n_bootstrap=-1), "n_boot"),
    ],
)
def test_validation_errors(call, pattern):
    with pytest.raises(ValueError, match=pattern):
        call()
