"""The exact law against an independent SciPy solution of the same equations."""

import numpy as np
import pytest
from reference_scipy import reference_beat

import cvsjax
from cvsjax.integrate import beat

TIGHT = cvsjax.Kvaerno5(rtol=1e-10, atol=1e-10)
SCALE = np.array([1.0] * 10 + [0.01, 0.01])


@pytest.mark.parametrize("preset", cvsjax.PRESETS)
def test_exact_law_matches_scipy_on_one_beat(steady, preset):
    sol = steady(preset, "exact")
    p, y0 = sol.params, sol.y_start
    b = beat(p, y0, valve_law="exact", solver=TIGHT)
    y1, ts, trace, ok, segments = b.y_end, b.ts, b.trace, b.ok, b.segments
    assert bool(ok) and int(segments) >= 7
    y1_ref, trace_ref, _ = reference_beat(p.to_dict(), np.asarray(y0), np.asarray(ts))
    err_end = np.max(np.abs(np.asarray(y1) - y1_ref) / (np.abs(y1_ref) + SCALE))
    err_trace = np.max(
        np.abs(np.asarray(trace) - trace_ref) / (np.max(np.abs(trace_ref), 0) + SCALE)
    )
    assert err_end < 1e-6 and err_trace < 1e-6, (err_end, err_trace)


def test_poiseuille_form_matches_scipy(steady):
    """The paper's eq. 21-22 R/L form (IMI parameters), from the IMI steady state."""
    p = cvsjax.with_values(cvsjax.preset("imi"), rl_form="poiseuille")
    y0 = steady("imi", "exact").y_start
    b = beat(p, y0, valve_law="exact", solver=TIGHT)
    ts, trace, ok = b.ts, b.trace, b.ok
    assert bool(ok)
    y1_ref, trace_ref, _ = reference_beat(p.to_dict(), np.asarray(y0), np.asarray(ts))
    err = np.max(np.abs(np.asarray(trace) - trace_ref) / (np.max(np.abs(trace_ref), 0) + SCALE))
    assert err < 1e-6, err
