"""Identifiability: Fisher information, verdicts per parameter, profile likelihoods.

One Jacobian (six parameters, five signals, imi preset) serves every measurement set: the
Fisher matrix of a set of signals is the sum of their blocks. A Fisher matrix built by
central finite differences of `Problem.residuals` (no jacfwd) checks the verdicts.
"""

import dataclasses
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

import cvsjax

SIX = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
MITRAL = ("Ks", "omega", "D", "Amax", "dc")
ALL = ("P_lv", "P_ao", "P_pu", "Q_mt", "A_mt")
SETS = {
    "aortic pressure": ("P_ao",),
    "pressures and flow": ("P_lv", "P_pu", "Q_mt"),
    "with the aperture": ("P_lv", "P_pu", "Q_mt", "A_mt"),
}
FD_STEP = 1e-2
"""Central-difference step in ln(theta): truncation ~1e-4 relative, integrator noise
(~1e-8 per beat) / step well below the Amax-dc degeneracy."""

PROFILE_ITER = 6
"""Solver steps per profile point: noise-free data leave the loss ~0 at the optimum, where
the relative stopping tests may not fire; a few steps from extrapolated starts suffice."""


# ---------------------------------------------------------------- the rules, no model


def _fisher(columns):
    jac = np.column_stack(columns)
    return jac.T @ jac


def test_assess_names_a_pair_that_only_a_product_determines():
    """w's column equals x's: ln x + t, ln w - t leaves every residual unchanged, so only
    the product w*x is identifiable (rank 3 of 4); y and z stay identifiable."""
    from identification.studies.identifiability import assess

    rng = np.random.default_rng(0)
    x, y, z = 10.0 * rng.standard_normal((3, 200))
    result = assess(_fisher([x, y, z, x]), ("x", "y", "z", "w"))
    assert result.rank == 3
    assert result.kinds == {"x": "correlated", "y": "identifiable", "z": "identifiable",
                            "w": "correlated"}  # fmt: skip
    assert "correlated with w: only w*x is identifiable" in result.verdicts["x"]
    assert result.correlation[0, 3] == pytest.approx(-1.0, abs=1e-6)
    (pair,) = result.null_combinations
    assert pair["identifiable"] == "w*x" and pair["structural"]
    assert result.condition_number > 1e14
    assert set(assess(_fisher([x, y]), ("x", "y")).kinds.values()) == {"identifiable"}


def test_assess_a_parameter_without_effect_is_not_identifiable():
    from identification.studies.identifiability import assess

    x = np.random.default_rng(2).standard_normal(100)
    result = assess(_fisher([x, np.zeros(100)]), ("x", "idle"), theta={"x": 2.0, "idle": 1.0})
    assert result.rank == 1 and result.condition_number == math.inf
    assert result.kinds == {"x": "identifiable", "idle": "not identifiable"}
    assert "hardly depend on it" in result.verdicts["idle"]
    assert result.stderr["x"] == pytest.approx(2.0 / math.sqrt(x @ x))
    assert result.to_dict()["condition_number"] is None  # JSON has no inf


def test_assess_ratio_exponent_and_practical_weakness():
    """Columns a and 2a: the residuals depend on ln a + 2 ln b only, the null direction is
    (2, -1), and what the data fix is b * a^0.5. A parameter that is merely weakly
    determined (stderr 250 %) is not identifiable, but not structurally so."""
    from identification.studies.identifiability import assess

    rng = np.random.default_rng(1)
    a, c = rng.standard_normal((2, 400))
    result = assess(_fisher([a, 2 * a + 1e-9 * c, 30 * c]), ("a", "b", "c"))
    (combo,) = [x for x in result.null_combinations if x["identifiable"]]
    assert combo["identifiable"] == "b*a^0.5" and combo["structural"]
    assert result.kinds["c"] == "identifiable"
    weak = assess(_fisher([0.5 * a, 30 * c]), ("a", "c"))  # stderr of ln a ~ 0.1: fine
    assert weak.kinds["a"] == "identifiable"
    weaker = assess(_fisher([0.02 * a, 30 * c]), ("a", "c"))  # ~2.5: practical
    assert weaker.kinds["a"] == "not identifiable" and weaker.rank == 2
    assert not weaker.null_combinations[0]["structural"]


def test_bad_requests_are_named():
    from identification.studies.identifiability import assess, observation_jacobian

    p = cvsjax.preset("imi")
    with pytest.raises(ValueError, match="unknown parameter 'Kss'"):
        observation_jacobian(p, ("Kss",), ("P_lv",))
    with pytest.raises(ValueError, match="dc = 0.0.*positive"):
        observation_jacobian(cvsjax.preset("healthy"), ("dc",), ("P_lv",))
    with pytest.raises(ValueError, match="noise = 0"):
        observation_jacobian(p, ("Ks",), ("P_lv",), noise=0)
    with pytest.raises(ValueError, match="EDP.*no derivative"):
        observation_jacobian(p, ("Ks",), ("P_lv",), scalars=("EDP",))
    with pytest.raises(ValueError, match="shape"):
        assess(np.eye(2), ("a", "b", "c"))


# ------------------------------------------------------ the model: one Jacobian, all sets


@pytest.fixture(scope="module")
def sens():
    from identification.studies.identifiability import observation_jacobian

    return observation_jacobian(cvsjax.preset("imi"), SIX, ALL)


@pytest.fixture(scope="module")
def fd(sens):
    """The same sensitivities by central differences of `Problem.residuals` in ln(theta),
    the truth and all 2k perturbed points in one batched (vmapped) evaluation. Returns
    the finite-difference `Sensitivity` and the residuals at the truth."""
    from identification.fitting.problem import STARTS, batched

    k = len(SIX)
    steps = np.concatenate([np.zeros((1, k)), FD_STEP * np.eye(k), -FD_STEP * np.eye(k)])
    r, (_, ok) = batched(STARTS).residuals(
        sens.problem, jnp.asarray(sens.u + steps), jnp.tile(sens.y_guess, (2 * k + 1, 1)),
        sens.observations, sens.smoothing,
    )  # fmt: skip
    r = np.asarray(r)
    assert np.asarray(ok).all() and np.isfinite(r).all()
    jac = ((r[1 : k + 1] - r[k + 1 :]) / (2 * FD_STEP)).T
    n = sens.data.n
    blocks = {s: jac[i * n : (i + 1) * n] for i, s in enumerate(ALL)}
    return dataclasses.replace(sens, jacobian=blocks), r[0]


def test_sensitivity_data_are_the_models_curves(sens, fd):
    _, r_truth = fd
    assert np.max(np.abs(r_truth)) < 1e-2  # in sigmas: the truth fits its own curves
    for s in ALL:
        assert sens.sigma[s] == pytest.approx(0.02 * np.ptp(sens.data.signals[s]))
        assert sens.jacobian[s].shape == (sens.data.n, len(SIX))
    assert sens.data.noise == sens.sigma and sens.data.scalars == {"HR": 60.0}


def test_aortic_pressure_alone_identifies_no_mitral_parameter(sens):
    result = sens.identifiability(SETS["aortic pressure"])
    for n in MITRAL:
        assert result.kinds[n] == "not identifiable", result.summary()
        assert result.rel_stderr[n] > 10
    assert result.kinds["Ees_lvf"] == "identifiable"
    assert result.rank <= 4
    assert sum(c["structural"] for c in result.null_combinations) == 6 - result.rank


def test_pressures_and_flow_identify_dc_over_amax_only(sens):
    """Without A_mt the scaled R/L form depends on Amax and dc through dc / Amax alone
    (eps breaks the symmetry below the rank tolerance): rank 5, and the verdict names
    the combination; the other four parameters are identifiable."""
    result = sens.identifiability(SETS["pressures and flow"])
    assert result.rank == 5, result.summary()
    for n in ("Ks", "omega", "D", "Ees_lvf"):
        assert result.kinds[n] == "identifiable", result.summary()
        assert result.rel_stderr[n] < 0.5
    for n, partner in (("Amax", "dc"), ("dc", "Amax")):
        assert result.kinds[n] == "correlated"
        assert result.verdicts[n].startswith(f"correlated with {partner}: only dc/Amax")
    (null,) = result.null_combinations
    assert null["structural"] and null["identifiable"] == "dc/Amax"
    assert sorted(null["parameters"]) == ["Amax", "dc"]
    i, j = SIX.index("Amax"), SIX.index("dc")
    assert result.correlation[i, j] > 0.999


def test_adding_the_aperture_makes_all_six_identifiable(sens):
    result = sens.identifiability(SETS["with the aperture"])
    assert result.rank == 6 and result.null_combinations == []
    assert set(result.kinds.values()) == {"identifiable"}, result.summary()
    assert max(result.rel_stderr.values()) < 0.2
    assert result.condition_number < 1e7
    # omega and D remain strongly correlated, which the verdict notes
    assert "correlated with D" in result.verdicts["omega"]


@pytest.mark.parametrize("label", list(SETS))
def test_verdicts_agree_with_a_finite_difference_fisher(sens, fd, label):
    exact = sens.identifiability(SETS[label])
    approx = fd[0].identifiability(SETS[label])
    assert approx.rank == exact.rank
    assert approx.kinds == exact.kinds, (exact.summary(), approx.summary())
    assert np.max(np.abs(approx.fisher - exact.fisher)) < 1e-3 * np.max(np.abs(exact.fisher))
    # well-determined errors agree; where a near-null direction (which finite differences
    # resolve poorly) contributes to them, only roughly
    rel = 1e-2 if exact.rank == len(SIX) else 0.15
    for n in SIX:
        if exact.kinds[n] == "identifiable":
            assert approx.rel_stderr[n] == pytest.approx(exact.rel_stderr[n], rel=rel), n


def test_analyse_reuses_the_jacobian_and_writes_json_and_png(sens, tmp_path):
    """`analyse` with the fixture's signals hits the compiled Jacobian (seconds)."""
    from identification.studies.identifiability import analyse, write

    result = analyse(cvsjax.preset("imi"), SIX, ALL)
    expected = sens.identifiability()
    assert result.kinds == expected.kinds and result.signals == ALL
    np.testing.assert_allclose(result.fisher, expected.fisher, rtol=1e-6)
    paths = write(sens.identifiability(SETS["pressures and flow"]), tmp_path / "out")
    out = json.loads((tmp_path / "out" / "identifiability.json").read_text())
    for key in ("names", "signals", "fisher", "singular_values", "rank", "condition_number",
                "rel_stderr", "stderr", "correlation", "verdicts", "kinds", "null_combinations",
                "units", "thresholds"):  # fmt: skip
        assert key in out, key
    assert out["rank"] == 5 and out["null_combinations"][0]["identifiable"] == "dc/Amax"
    assert out["stderr"]["Ks"] == pytest.approx(out["rel_stderr"]["Ks"] * 0.05)
    assert out["units"]["Amax"] == "cm^2" and out["signals"] == list(SETS["pressures and flow"])
    assert (tmp_path / "out" / "identifiability.png").stat().st_size > 20_000
    assert paths["png"].endswith("identifiability.png")


# ------------------------------------------------------------- profile likelihood (slow)


def _subset(data, signals):
    from cvsjax.io.data import Dataset

    return Dataset(
        path=data.path, t=data.t, signals={s: data.signals[s] for s in signals},
        units={s: data.units[s] for s in signals}, noise={s: data.noise[s] for s in signals},
        scalars=data.scalars,
    )  # fmt: skip


@pytest.mark.slow
def test_profile_likelihood_brackets_the_truth_like_the_fisher_interval(sens):
    """Amax profiled, dc refitted, on the noise-free curves with the aperture: the 95 %
    interval holds the truth, and its half-widths match 1.96 Fisher standard errors."""
    from identification.studies.identifiability import profile_likelihood

    signals = SETS["with the aperture"]
    data = _subset(sens.data, signals)
    idx = [SIX.index("Amax"), SIX.index("dc")]
    fisher = sens.fisher(signals)[np.ix_(idx, idx)]  # the others held at the truth
    se = math.sqrt(np.linalg.inv(fisher)[0, 0])  # of ln Amax
    truth = 1.3
    values = truth * np.exp(se * np.array([-2.5, -1.25, 0.0, 1.25, 2.5]))
    prof = profile_likelihood(data, cvsjax.preset("imi"), ("Amax", "dc"), "Amax", values,
                              fit_shift=False, max_iter=PROFILE_ITER)  # fmt: skip
    assert prof["bounded"] == [True, True], prof
    lo, hi = prof["interval"]
    assert lo < truth < hi
    # the residuals are nearly linear here: the profile is the Fisher parabola
    for end, sign in ((lo, -1), (hi, 1)):
        assert math.log(end / truth) == pytest.approx(sign * 1.96 * se, rel=0.1)
    np.testing.assert_allclose(prof["chi2"][1], 1.25**2, rtol=0.05)
    assert prof["best"] == pytest.approx(truth)


@pytest.mark.slow
def test_profile_of_dc_without_the_aperture_is_flat(sens):
    """From P_lv, P_pu and Q_mt, Amax follows dc (ratio kept): the profile never rises
    to the threshold from -20 % to +25 %, so the interval is unbounded on both sides."""
    from identification.studies.identifiability import profile_likelihood

    data = _subset(sens.data, SETS["pressures and flow"])
    values = 0.2 * np.array([0.8, 1.0, 1.25])
    prof = profile_likelihood(data, cvsjax.preset("imi"), ("Amax", "dc"), "dc", values,
                              fit_shift=False, max_iter=PROFILE_ITER)  # fmt: skip
    assert prof["interval"] == [None, None] and prof["bounded"] == [False, False]
    assert max(prof["chi2"]) < 0.5, prof["chi2"]
    for value, est in zip(prof["values"], prof["estimates"]):
        assert value / est["Amax"] == pytest.approx(0.2 / 1.3, rel=1e-3)


@pytest.mark.slow
def test_scalar_observations_enter_the_fisher_matrix():
    """ESV and SV (2 % sigma) determine Ees_lvf and dc (as a fit of them does); their
    Jacobian rows match central differences of the residuals."""
    from identification.fitting.problem import STARTS, batched
    from identification.studies.identifiability import observation_jacobian

    names = ("Ees_lvf", "dc")
    s = observation_jacobian(cvsjax.preset("imi"), names, ("P_ao",), scalars=("ESV", "SV"))
    assert set(s.jacobian) == {"P_ao", "ESV", "SV"} and s.jacobian["ESV"].shape == (1, 2)
    assert s.sigma["ESV"] == pytest.approx(0.02 * s.data.scalars["ESV"])
    scalars_only = s.identifiability(("ESV", "SV"))
    assert scalars_only.rank == 2 and set(scalars_only.kinds.values()) == {"identifiable"}
    k = len(names)
    us = np.concatenate([s.u + FD_STEP * np.eye(k), s.u - FD_STEP * np.eye(k)])
    r, _ = batched(STARTS).residuals(s.problem, jnp.asarray(us), jnp.tile(s.y_guess, (2 * k, 1)),
                                     s.observations, s.smoothing)  # fmt: skip
    jac = ((np.asarray(r)[:k] - np.asarray(r)[k:]) / (2 * FD_STEP)).T
    np.testing.assert_allclose(jac[-2:], np.vstack([s.jacobian["ESV"], s.jacobian["SV"]]),
                               rtol=1e-3, atol=1e-3 * np.abs(jac[-2:]).max())  # fmt: skip
