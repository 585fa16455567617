"""The paper's four presets are unchanged by the model family: their steady states, traces
and metrics equal those stored from the code of commit 40a4916, which has no model family, to
the integrator's tolerance (tests/data/presets_before_the_family.json, written by
tests/data/store_presets_before_the_family.py with
`cvsjax.simulate(p, valve_law=law, n_points=201)`). The exact law's were stored on Kvaerno5,
that code's integrator for it (the default is Rodas4, tests/test_reference.py), and are
compared on it.

Not to round-off: on the machine that stored them they agree to 1e-12, but another CPU
rounds differently (an Intel Xeon with AVX-512), which moves a step-size decision now
and then. There the steady states differed by up to 1.7e-7 relative, P_lv by 6.4e-6 mmHg,
Q_mt by 2.3e-4 ml/s, A_mt by 3.4e-8 cm^2 and the metrics by 1.7e-6 relative (t_Q_mt_peak),
with the same beats. The bounds below are ~10x those, and still far below what a change of
the equations moves: the smooth law's widths alone move the metrics by up to 0.07 ml and
0.02 mmHg (README).

The stored states are the paper's 12; a Smith mitral valve's layout has Smith's 10 (no A_mt,
dA_mt: stored as 0, unused). Two fewer states change the integrators' error norm (an RMS over
the states), so their step sizes, and the exact law's steady state stops at another beat
(smith2004: 8, stored 10): its states move by up to 1.3e-6 relative, P_lv by 2e-4 mmHg and
Q_mt by 1.2e-3 ml/s, its metrics by 2.2e-6 relative. Those two configurations' states and
traces are held to `RELAID` times the bounds, their metrics to the same bounds as the rest."""

import json
import math
import os

import equinox as eqx
import numpy as np
import pytest

import cvsjax
from cvsjax.model.layout import layout_of

Y_RTOL, Y_ATOL = 2e-6, 1e-6  # ml, ml/s, cm^2(/s)
TRACE_ATOL = {"P_lv": 1e-4, "Q_mt": 3e-3, "A_mt": 1e-6}  # mmHg, ml/s, cm^2
METRIC_REL, METRIC_ABS = 2e-5, 1e-6
RELAID = 5.0
STORED = os.path.join(os.path.dirname(__file__), "data", "presets_before_the_family.json")
PAPER_PRESETS = ("smith2004", "healthy_heaviside", "healthy", "imi")


@pytest.fixture(scope="module")
def stored():
    with open(STORED) as f:
        return json.load(f)


def _on_stored_grid(sol):
    """The Solution on the stored grid: the test run's shared steady states (conftest) are
    sampled at 1001 points, every fifth of which is one of the stored 201 (the steady state
    itself does not depend on the sampling)."""
    t = np.linspace(0.0, float(sol.params.period), 201)
    np.testing.assert_allclose(sol.t[::5], t, rtol=0, atol=1e-15)
    traces = {k: v[::5] for k, v in sol.traces.items()}
    return eqx.tree_at(lambda s: (s.t, s.traces), sol, (sol.t[::5], traces))


def test_the_stored_file_holds_every_paper_preset_and_law(stored):
    assert set(stored) == {f"{p}/{law}" for p in PAPER_PRESETS for law in ("smooth", "exact")}
    assert set(PAPER_PRESETS) < set(cvsjax.PRESETS)


@pytest.mark.parametrize("preset", PAPER_PRESETS)
@pytest.mark.parametrize("law", ("smooth", "exact"))
def test_paper_presets_are_unchanged(steady, stored, preset, law):
    before = stored[f"{preset}/{law}"]
    if law == "smooth":
        sol = steady(preset, law)
    else:
        sol = cvsjax.simulate(cvsjax.preset(preset), valve_law=law, solver=cvsjax.Kvaerno5())
    y_before = dict(zip(cvsjax.STATE_NAMES, before["y_start"], strict=True))
    names = layout_of(sol.params).names
    assert set(names) <= set(y_before)
    assert all(y_before[n] == 0.0 for n in set(y_before) - set(names))  # unused, stored as 0
    relaid = RELAID if len(names) < len(y_before) else 1.0
    assert sol.result == before["result"] and (relaid > 1 or sol.beats == before["beats"])
    np.testing.assert_allclose(sol.y_start, [y_before[n] for n in names],
                               rtol=relaid * Y_RTOL, atol=relaid * Y_ATOL)  # fmt: skip
    grid = _on_stored_grid(sol)
    for name, atol in TRACE_ATOL.items():
        np.testing.assert_allclose(grid[name], before[name], rtol=0, atol=relaid * atol,
                                   err_msg=name)  # fmt: skip
    now = cvsjax.metrics(grid)
    assert set(before["metrics"]) <= set(now)
    for name, value in before["metrics"].items():
        if value is None or (isinstance(value, float) and math.isnan(value)):
            assert math.isnan(now[name]), name
        else:
            assert now[name] == pytest.approx(value, rel=METRIC_REL, abs=METRIC_ABS), name
