"""One failure vocabulary: the same parameter set gets the same result from `simulate`,
from `simulate` under a trace (the traceable path of fits and gradients), from a cohort and
from a fit's steady state, for a converged, a failed and a nonphysical beat."""

import jax
import numpy as np
import pandas as pd
import pytest

import cvsjax
from cvsjax.solve.results import RESULTS, STEADY_RESULT_NAMES, classify, names_of
from identification.studies import cohort

# 900 steps per beat at rtol 1e-6: too few at 60 bpm (~950 needed), enough at 130 bpm; at
# 160 bpm this weaker IMI ventricle steadies with a negative vena cava volume (test_cohort.py)
SOLVER = cvsjax.Rodas4(rtol=1e-6, atol=1e-6, max_steps=900)
MEMBERS = pd.DataFrame({"HR": [60.0, 130.0, 160.0], "Ks": [0.05, 0.05, 0.045],
                        "Ees_lvf": [1.4399, 1.4399, 1.2]})  # fmt: skip
EXPECTED = ("solver_failure", "converged", "nonphysical")


@pytest.fixture(scope="module")
def members():
    base = cvsjax.preset("imi")
    return base, [cvsjax.with_values(base, **row) for row in MEMBERS.to_dict("records")]


def test_simulate_and_its_traced_path_agree(members):
    _, params = members
    traced = jax.jit(lambda p: cvsjax.simulate(p, solver=SOLVER, max_beats=60).status)
    for p, expected in zip(params, EXPECTED):
        sol = cvsjax.simulate(p, solver=SOLVER)
        assert sol.result == expected, (float(p.HR), sol.result, sol.detail)
        assert names_of(traced(p)) == expected
        assert bool(sol.detail) == (expected == "nonphysical")


@pytest.mark.slow  # ~35 s; test_cohort checks the cohort's statuses in the default suite
def test_a_cohort_classifies_as_simulate(members):
    base, _ = members
    df = cohort.simulate_cohort(base, MEMBERS, solver=SOLVER, chunk_size=3, progress=False)
    assert list(df["status"]) == list(EXPECTED)
    assert df.loc[2, "detail"].startswith("V_vc = -")


def test_a_fits_steady_state_classifies_as_simulate(members):
    """A fit's residuals go through `Problem.steady_state` (no range check: the beat is
    sampled at the data's times only): it agrees with simulate on the other results."""
    from cvsjax.io.data import Dataset
    from identification.fitting.problem import prepare

    _, params = members
    for p, expected in zip(params, EXPECTED):
        data = Dataset(path="scalars only", t=np.zeros(0), signals={}, units={},
                       scalars={"HR": float(p.HR), "EDV": 150.0})  # fmt: skip
        setup = prepare(data, p, ["Ks"], solver=SOLVER)
        steady = jax.jit(lambda q, u, y: q.steady_state(u, y, cvsjax.Smoothing()))(
            setup.problem, setup.u0, setup.y0
        )
        assert names_of(steady.result) == ("converged" if expected == "nonphysical" else expected)


def test_the_vocabulary():
    assert len(RESULTS) == len(STEADY_RESULT_NAMES)
    for name in STEADY_RESULT_NAMES:
        assert names_of(getattr(RESULTS, name)) == name and RESULTS[getattr(RESULTS, name)]
    batch = jax.vmap(classify)(np.array([True, False, False]), np.array([True, True, False]))
    assert list(names_of(batch)) == ["converged", "max_beats", "solver_failure"]


def test_steady_state_throws_when_asked():
    from cvsjax.solve.steady import steady_state

    p = cvsjax.preset("imi")
    found = steady_state(p, max_beats=5)  # not steady in 5 beats: reported, not raised
    assert names_of(found.result) == "max_beats"
    with pytest.raises(Exception, match="not steady within the beat limit"):
        jax.block_until_ready(steady_state(p, max_beats=5, throw=True).y_start)
