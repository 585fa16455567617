"""Property tests (hypothesis): random parameter sets either reach a steady state whose
signals are finite, volumes positive and blood volume conserved, or say why not.

Drawn: every parameter of a preset scaled by a factor in [0.6, 1.4]: 8 sets through
`cvsjax.simulate` (every signal checked) and 50 (imi) through the vmapped cohort (statuses
and metrics checked) by default, 500 through `simulate` in the slow suite; and, slow, the
valve and ventricle parameters log-uniform over [1/4, 4] x the preset. Allowed outcomes:
`ValueError` naming a parameter (the set is outside the model's ranges), or a result
"converged" (then everything finite and physical) or "max_beats" / "solver_failure" /
"nonphysical" with a reason (never NaN or a negative volume passed off as a result).
"""

import math

import numpy as np
import pandas as pd
import pytest
from configurations import slow_beyond
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cvsjax
from cvsjax.model.layout import layout_of
from cvsjax.model.metrics import WAVEFORM_METRICS
from cvsjax.model.parameters import NAMES
from cvsjax.solve.simulate import RESULT_NAMES

SETTINGS = dict(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])  # fmt: skip
MAX_BEATS = 60
WIDE = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf", "Ees_rvf", "R_sys", "HR", "V_total")


def _scaled(preset, factors):
    base = cvsjax.preset(preset)
    values = {n: float(getattr(base, n)) * f for n, f in factors.items()}
    return base, values


def _check(preset, factors):
    base, values = _scaled(preset, factors)
    try:
        params = cvsjax.with_values(base, **values)
    except ValueError as err:  # documented: the message names the parameter
        assert any(n in str(err) for n in values), str(err)
        return "invalid"
    sol = cvsjax.simulate(params, max_beats=MAX_BEATS)
    assert sol.result in RESULT_NAMES
    if sol.result != "converged":
        assert sol.result != "nonphysical" or sol.detail
        return sol.result
    traces = np.array([sol[k] for k in sol.traces])
    assert np.isfinite(traces).all()
    volumes = np.array([sol[v] for v in layout_of(params).volumes])  # atria included
    assert (volumes > 0).all(), "a chamber volume went negative"
    v_total = float(params.V_total)
    np.testing.assert_allclose(volumes.sum(axis=0), v_total, rtol=1e-9)  # every sample
    assert math.isclose(sol.total_volume, v_total, rel_tol=1e-9)
    m = cvsjax.metrics(sol)
    assert all(math.isfinite(m[k]) for k in WAVEFORM_METRICS), m
    return "converged"


def _factors(names, low, high, log=False):
    draw = (st.floats(math.log(low), math.log(high)).map(math.exp) if log
            else st.floats(low, high))  # fmt: skip
    return st.fixed_dictionaries({n: draw for n in names})


PRESET = st.sampled_from(cvsjax.PRESETS)
ALL = _factors(NAMES, 0.6, 1.4)


@settings(max_examples=8, **SETTINGS)
@given(preset=PRESET, factors=ALL)
def test_random_sets_within_40_percent(preset, factors):
    _check(preset, factors)


def test_a_negative_volume_is_reported_not_converged():
    """Found by the test above: Smith's model with 62.5 % of the blood volume and R_tc at
    75 % reaches a steady beat in which the vena cava volume goes below zero."""
    base = cvsjax.preset("smith2004")
    params = cvsjax.with_values(base, V_total=0.625 * float(base.V_total),
                                R_tc=0.75 * float(base.R_tc))  # fmt: skip
    sol = cvsjax.simulate(params, max_beats=MAX_BEATS)
    assert sol.result == "nonphysical", (sol.result, sol.detail)
    assert sol.detail.startswith("V_vc = -") and "<= 0" in sol.detail


@pytest.mark.slow
@settings(max_examples=500, **SETTINGS)
@given(preset=PRESET, factors=ALL)
def test_many_random_sets_within_40_percent(preset, factors):
    _check(preset, factors)


@pytest.mark.slow
@settings(max_examples=100, **SETTINGS)
@given(preset=PRESET, factors=_factors(WIDE, 0.25, 4.0, log=True))
def test_random_sets_log_uniform_over_a_factor_4(preset, factors):
    _check(preset, factors)


def _cohort_check(preset, seed, n=50):
    """n sets, every parameter times U(0.6, 1.4) (numpy, from hypothesis's seed), in one
    vmapped cohort: every member has a status, NaN metrics only with a failure status,
    and a reason whenever it is not converged."""
    from identification.studies.cohort import COHORT_METRICS, STATUSES, simulate_cohort

    base = cvsjax.preset(preset)
    factors = np.random.default_rng(seed).uniform(0.6, 1.4, (n, len(NAMES)))
    values = np.array([float(getattr(base, name)) for name in NAMES]) * factors
    members = pd.DataFrame(values, columns=list(NAMES))
    df = simulate_cohort(base, members, chunk_size=n, max_beats=MAX_BEATS, progress=False)
    assert len(df) == n and set(df["status"]) <= set(STATUSES)
    for _, row in df.iterrows():
        waveform = np.array([row[k] for k in WAVEFORM_METRICS], float)
        if row["status"] in ("converged", "max_beats", "nonphysical"):
            assert np.isfinite(waveform).all(), row.to_dict()
        else:  # solver_failure, invalid_parameters: NaN, and a reason
            assert np.isnan(np.array([row[k] for k in COHORT_METRICS], float)).all()
        if row["status"] != "converged":
            assert row["detail"], row.to_dict()
    return df


# a cohort of 50 costs 25-75 s a paper preset (3-10 minutes a family one): the default
# suite runs imi's, the slow suite every preset's
@pytest.mark.parametrize("preset", slow_beyond(("imi",)))
@settings(max_examples=1, **SETTINGS)
@given(seed=st.integers(0, 2**32 - 1))
def test_fifty_random_sets_per_preset_in_one_cohort(preset, seed):
    _cohort_check(preset, seed)
