"""identification.studies.global_sensitivity against SALib (the field's library): the same
designs, the same indices from the same outputs, and both at the Ishigami function's exact
values; then a model study (`identification.studies.sensitivity.sobol` / `morris` on a cohort)
re-analysed by SALib."""

import itertools
import warnings

import numpy as np
import pytest
from test_global_sensitivity import S1_ISH, ST_ISH, ishigami

import cvsjax
from identification.studies import sensitivity
from identification.studies.global_sensitivity import (
    morris_indices,
    morris_sample,
    saltelli_sample,
    sobol_indices,
)

pytest.importorskip("SALib")
from SALib.analyze import morris as salib_morris  # noqa: E402
from SALib.analyze import sobol as salib_sobol  # noqa: E402
from SALib.sample import morris as salib_morris_sample  # noqa: E402
from SALib.sample import sobol as salib_sobol_sample  # noqa: E402

D = 3
UNIT = {"num_vars": D, "names": ["x1", "x2", "x3"], "bounds": [[0.0, 1.0]] * D}
N_SOBOL = 2**13
R_MORRIS = 1000
LEVELS = 4


def to_salib(y, d):
    """Rows of our block layout [A; B; AB_1; ...; AB_d] in SALib's order: per base row j,
    A_j, AB_1j, ..., AB_dj, B_j (SALib's `sample.sobol` without second order)."""
    blocks = np.asarray(y).reshape(d + 2, -1, *np.shape(y)[1:])
    return np.stack([blocks[0], *blocks[2:], blocks[1]], axis=1).reshape(np.shape(y))


def salib_s1_shift(y, d):
    """S1 (ours) - S1 (SALib) on the same outputs y (block layout): SALib centres y on the
    mean m of all rows, ours on the mean m_AB of A and B, and the S1 numerator
    mean(f_B (f_ABi - f_A)) moves by (m - m_AB) mean(f_ABi - f_A); V is the same."""
    f = np.asarray(y, dtype=float).reshape(d + 2, -1)
    ab = f[:2].ravel()
    return (f.mean() - ab.mean()) * (f[2:] - f[0]).mean(axis=1) / ab.var()


def half_width(res, key):
    return 0.5 * (res[f"{key}_high"] - res[f"{key}_low"])


# --------------------------------------------------------------------------- Sobol'


@pytest.mark.parametrize("n", [64, 100])  # a power of 2 and not
def test_saltelli_design_is_salibs(n):
    """Same seed, same scrambled Sobol' sequence: our design is SALib's, reordered."""
    ours = saltelli_sample(D, n, seed=3)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The balance properties", category=UserWarning)
        theirs = salib_sobol_sample.sample(UNIT, n, calc_second_order=False, seed=3)
    np.testing.assert_array_equal(to_salib(ours, D), theirs)


@pytest.mark.parametrize("seed", range(3))
def test_sobol_ishigami_agrees_with_salib_and_the_exact_values(seed):
    x = saltelli_sample(D, N_SOBOL, seed=seed)
    y = ishigami(x)
    ours = sobol_indices(y, D, seed=seed)
    theirs = salib_sobol.analyze(
        UNIT, to_salib(y, D), calc_second_order=False, num_resamples=1000, seed=seed + 1
    )
    # The same estimators (Saltelli 2010 S1, Jansen ST, V of [A; B]) up to where y is centred
    # (`salib_s1_shift`, <= 1e-9 here): equal to rounding once that is accounted for.
    shift = salib_s1_shift(y, D)
    assert np.abs(shift).max() < 1e-8
    np.testing.assert_allclose(ours["S1"] - shift, theirs["S1"], rtol=0, atol=1e-13)
    np.testing.assert_allclose(ours["ST"], theirs["ST"], rtol=0, atol=1e-13)
    # Both at the exact values: errors here are <= 1.7e-3, the 95 % half-widths ~0.02.
    np.testing.assert_allclose(ours["S1"], S1_ISH, atol=0.006)
    np.testing.assert_allclose(ours["ST"], ST_ISH, atol=0.006)
    # Interval widths: our percentile bootstrap against SALib's normal bootstrap (its own
    # resamples), within 30 % (measured ratios 0.85-1.15).
    for key in ("S1", "ST"):
        np.testing.assert_allclose(half_width(ours, key), theirs[f"{key}_conf"], rtol=0.3)
        assert 0.005 < half_width(ours, key).min() and half_width(ours, key).max() < 0.05


def test_sobol_salib_pipeline_on_its_own_seed_within_monte_carlo_error():
    """SALib end to end on another design against ours: both near the exact values, the
    two apart by less than their intervals' half-widths combined."""
    ours = sobol_indices(ishigami(saltelli_sample(D, N_SOBOL, seed=10)), D, seed=10)
    xs = salib_sobol_sample.sample(UNIT, N_SOBOL, calc_second_order=False, seed=11)
    theirs = salib_sobol.analyze(UNIT, ishigami(xs), calc_second_order=False, seed=11)
    for key, exact in (("S1", S1_ISH), ("ST", ST_ISH)):
        np.testing.assert_allclose(theirs[key], exact, atol=0.006)
        np.testing.assert_allclose(ours[key], exact, atol=0.006)
        gap = np.abs(ours[key] - theirs[key])
        assert (gap < half_width(ours, key) + theirs[f"{key}_conf"]).all(), (key, gap)


def test_a_failed_run_is_dropped_by_ours_but_not_by_salib():
    """The reason the project keeps its estimators: a member that did not converge is NaN;
    ours drop the row it touches and count what is left, SALib has no such rule (1.6
    returns 0 for every index)."""
    x = saltelli_sample(D, 2**10, seed=0)
    y = ishigami(x)
    clean = sobol_indices(y, D, n_bootstrap=100)
    y[[7, 2**10 + 300]] = np.nan  # row 7 of A and row 300 of B
    ours = sobol_indices(y, D, n_bootstrap=100)
    assert ours["n_used"] == 2**10 - 2
    np.testing.assert_allclose(ours["S1"], clean["S1"], atol=0.01)
    np.testing.assert_allclose(ours["ST"], clean["ST"], atol=0.01)
    theirs = salib_sobol.analyze(UNIT, to_salib(y, D), calc_second_order=False, seed=1)
    assert not np.allclose(theirs["S1"], clean["S1"], atol=0.05)


# --------------------------------------------------------------------------- Morris


def exact_morris(f, d, levels=LEVELS):
    """Population mu*, sigma and the sd of |EE| of the elementary effects of f: a trajectory
    moves coordinate i by delta from a level in the lower half, the others on the grid, all
    uniform (the distribution both designs sample). Enumerated on the grid."""
    grid = np.arange(levels) / (levels - 1)
    delta = levels / (2 * (levels - 1))
    out = []
    for i in range(d):
        low = [np.insert(np.array(rest), i, g) for g in grid[: levels // 2]
               for rest in itertools.product(grid, repeat=d - 1)]  # fmt: skip
        low = np.array(low)
        high = low.copy()
        high[:, i] += delta
        ee = (f(high) - f(low)) / delta
        dev2 = (ee - ee.mean()) ** 2
        out.append((np.abs(ee).mean(), ee.std(), np.abs(ee).std(), dev2.std()))
    return np.array(out).T  # mu*, sigma, sd |EE|, sd (EE - mu)^2


MU_STAR_ISH, SIGMA_ISH, SD_ABS_ISH, SD_DEV2_ISH = exact_morris(ishigami, D)


def test_exact_morris_values():
    np.testing.assert_allclose(MU_STAR_ISH, [7.7041, 7.875, 6.2488], atol=1e-4)
    np.testing.assert_allclose(SIGMA_ISH, [6.2488, 7.875, 8.8371], atol=1e-4)


@pytest.mark.parametrize("design", ["ours", "salib"])
def test_morris_ishigami_agrees_with_salib_on_the_same_trajectories(design):
    if design == "ours":
        x = morris_sample(D, R_MORRIS, LEVELS, seed=1)
    else:
        x = salib_morris_sample.sample(UNIT, R_MORRIS, num_levels=LEVELS, seed=1)
    y = ishigami(x)
    ours = morris_indices(x, y, R_MORRIS)
    theirs = salib_morris.analyze(UNIT, x, y, num_levels=LEVELS, num_resamples=1000, seed=1)
    for key in ("mu", "mu_star", "sigma"):
        np.testing.assert_allclose(ours[key], theirs[key], rtol=1e-12, atol=1e-12)
    # Bootstrap of mu*: percentile against SALib's normal interval, 10 % (x2's |EE| is constant)
    np.testing.assert_allclose(half_width(ours, "mu_star"), theirs["mu_star_conf"],
                               rtol=0.1, atol=1e-9)  # fmt: skip
    # Both designs sample the exact distribution: within 4 standard errors of the exact values
    np.testing.assert_array_less(
        np.abs(ours["mu_star"] - MU_STAR_ISH), 4 * SD_ABS_ISH / np.sqrt(R_MORRIS) + 1e-9
    )
    # sigma: the delta method's standard error, plus 2 % for x1 and x2, whose squared
    # deviations from mu are constant (their sigma errs only through the estimated mean)
    se_sigma = SD_DEV2_ISH / (2 * SIGMA_ISH * np.sqrt(R_MORRIS))
    np.testing.assert_array_less(np.abs(ours["sigma"] - SIGMA_ISH), 4 * se_sigma + 0.02 * SIGMA_ISH)


# --------------------------------------------------------------------------- a model study

NAMES = ("dc", "Ees_lvf")
SPREAD = 0.3


@pytest.fixture(scope="module")
def imi_problem():
    """SALib's problem in the study's own units: each parameter on +-SPREAD of its value."""
    params = cvsjax.preset("imi")
    values = [float(getattr(params, n)) for n in NAMES]
    bounds = [[v * (1 - SPREAD), v * (1 + SPREAD)] for v in values]
    return params, {"num_vars": len(NAMES), "names": list(NAMES), "bounds": bounds}


def test_model_study_reanalysed_by_salib(imi_problem):
    """Sobol' (n = 8: 32 members) and Morris (r = 4: 12 members) of the IMI preset over
    dc and Ees_lvf, one compiled cohort chunk: SALib's design and analysis of the same
    members' outputs give our tables' numbers."""
    params, problem = imi_problem
    d = len(NAMES)
    metrics = ("EF", "ESV")
    table, cohort = sensitivity.sobol(params, NAMES, metrics, n=8, spread=SPREAD,
                                      progress=False, chunk_size=16)  # fmt: skip
    assert (cohort["status"] == "converged").all() and (table["n_used"] == 8).all()
    x = cohort[list(NAMES)].to_numpy()
    design = salib_sobol_sample.sample(problem, 8, calc_second_order=False, seed=0)
    np.testing.assert_allclose(to_salib(x, d), design, rtol=1e-14)
    t = table.set_index(["metric", "parameter"])
    for m in metrics:
        y = cohort[m].to_numpy()
        theirs = salib_sobol.analyze(problem, to_salib(y, d), calc_second_order=False, seed=1)
        shift = {"S1": salib_s1_shift(y, d), "ST": 0.0}  # ~1e-5 at n = 8
        for key in ("S1", "ST"):
            ours = np.array([t.loc[(m, p), key] for p in NAMES])
            np.testing.assert_allclose(ours - shift[key], theirs[key], rtol=0, atol=1e-12)
            assert np.isfinite(ours).all() and ours.max() > 0.1

    metrics = ("EF", "t_mv_open")
    table, cohort = sensitivity.morris(params, NAMES, metrics, r=4, spread=SPREAD,
                                       progress=False, chunk_size=16)  # fmt: skip
    assert (cohort["status"] == "converged").all() and (table["n_used"] == 4).all()
    x = cohort[list(NAMES)].to_numpy()  # physical units: SALib divides by delta of the range
    t = table.set_index(["metric", "parameter"])
    for m in metrics:
        theirs = salib_morris.analyze(problem, x, cohort[m].to_numpy(), num_levels=LEVELS)
        for key in ("mu", "mu_star", "sigma"):
            ours = [t.loc[(m, p), key] for p in NAMES]
            np.testing.assert_allclose(ours, theirs[key], rtol=1e-9, atol=1e-12)
            assert np.all(np.asarray(ours) != 0)
