"""The exact law against an independent SciPy solution of the same equations
(tests/reference_scipy.py, written from MODEL.md; every configuration: the paper's model,
active atria, the aperture law on every valve)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configurations import ONE_PER_CONFIGURATION
from reference_scipy import (
    initial_state,
    reference_beat,
    reference_beat_info,
    reference_rhs,
    state_names,
    state_scale,
)

import cvsjax
from cvsjax.model.equations import modes_from_state, vector_field
from cvsjax.model.layout import layout_of
from cvsjax.model.metrics import event_metrics
from cvsjax.model.options import VALVES
from cvsjax.model.valves import law_of
from cvsjax.solve.integrate import beat

TIGHT = {"rodas4": cvsjax.Rodas4(rtol=1e-10, atol=1e-10),
         "kvaerno5": cvsjax.Kvaerno5(rtol=1e-10, atol=1e-10)}  # fmt: skip
"""Both integrators of the exact law at tight tolerances (Rodas4 the default; Kvaerno5, by
diffrax's events, on one configuration in the default suite)."""


def _default_suite(preset, integrator):
    return preset in ONE_PER_CONFIGURATION and (integrator == "rodas4" or preset == "imi")


INTEGRATOR_BY_PRESET = [
    pytest.param(p, i, marks=() if _default_suite(p, i) else pytest.mark.slow)
    for i in TIGHT
    for p in cvsjax.PRESETS
]
SCALE = np.array([1.0] * 10 + [0.01, 0.01])


def _tight_beat(sol, integrator="rodas4"):
    """The exact law's beat from `sol.y_start` at TIGHT tolerances: `simulate` with tol 1
    stops after that one beat (for Rodas4 in the Anderson loop `sol` compiled: tolerances
    are leaves, no new compilation)."""
    solver = TIGHT[integrator]
    out = cvsjax.simulate(sol.params, valve_law="exact", solver=solver, y0=sol.y_start, tol=1.0)
    assert out.beats == 1 and out.result == "converged"
    np.testing.assert_array_equal(out.y_start, sol.y_start)
    trace = np.stack([out[n] for n in layout_of(sol.params).names], axis=-1)
    return out, trace


def _valve_times(events, valve):
    """(opening, closing) times of `valve` in the reference's event log."""
    opens = [t for t, v, kind in events if v == valve and kind in ("open", "unfreeze")]
    closes = [t for t, v, kind in events if v == valve and kind in ("close", "freeze")]
    return opens, closes


@pytest.mark.parametrize(("preset", "integrator"), INTEGRATOR_BY_PRESET)
def test_exact_law_matches_scipy_on_one_beat(steady, preset, integrator):
    sol = steady(preset, "exact")
    p, y0 = sol.params, sol.y_start
    names = state_names(p.to_dict())
    assert names == layout_of(p).names  # the layout's states are MODEL.md's, in order
    tight, trace = _tight_beat(sol, integrator)
    evented = [v for v in ("mt", "av") if law_of(p, v).switches]  # Mynard's has no events
    assert tight.segments_per_beat >= (7 if evented else 1)
    y1_ref, trace_ref, info = reference_beat_info(p.to_dict(), np.asarray(y0), tight.t)
    scale = state_scale(names)
    err_end = np.max(np.abs(tight.y_final - y1_ref) / (np.abs(y1_ref) + scale))
    err_trace = np.max(np.abs(trace - trace_ref) / (np.max(np.abs(trace_ref), 0) + scale))
    assert err_end < 1e-6 and err_trace < 1e-6, (err_end, err_trace)
    # the metrics' valve timings at the reference's events: openings where dP crosses 0
    # (interpolated between the 1 ms samples), closures where Q or A - dc reaches its
    # plateau (extrapolated from the last two samples: a tenth of a sample)
    m = event_metrics(tight.t, tight.traces, p, "exact")
    for valve, key in (("mt", "mv"), ("av", "av")):
        if valve not in evented:
            continue
        opens, closes = _valve_times(info["events"], valve)
        assert len(opens) == 1 and len(closes) == 1, info["events"]
        assert abs(m[f"t_{key}_open"] - opens[0]) < 2e-5, (valve, m[f"t_{key}_open"], opens)
        assert abs(m[f"t_{key}_close"] - closes[0]) < 2.5e-4, (valve, m[f"t_{key}_close"], closes)


def test_poiseuille_form_matches_scipy(steady):
    """The paper's eq. 21-22 R/L form (IMI parameters), from the IMI steady state."""
    p = cvsjax.with_values(cvsjax.preset("imi"), rl_form="poiseuille")
    y0 = steady("imi", "exact").y_start
    b = beat(p, y0, valve_law="exact", solver=TIGHT["rodas4"])
    ts, trace, ok = b.ts, b.trace, b.ok
    assert bool(ok)
    y1_ref, trace_ref, _ = reference_beat(p.to_dict(), np.asarray(y0), np.asarray(ts))
    err = np.max(np.abs(np.asarray(trace) - trace_ref) / (np.max(np.abs(trace_ref), 0) + SCALE))
    assert err < 1e-6, err


def _random_states(params, n, rng):
    """States around the reference's start (volumes +-30 %; flows of any sign, or 0; areas
    in [dc, Amax] with their rates, or frozen at dc) and times in [0, T]: every valve in
    either mode."""
    d = params.to_dict()
    names = state_names(d)
    ys = initial_state(d) * (1 + 0.3 * rng.uniform(-1, 1, (n, len(names))))
    for k, name in enumerate(names):
        if name.startswith("Q_"):
            ys[:, k] = np.where(rng.uniform(size=n) < 0.5, 0.0, rng.uniform(-100, 500, n))
        elif name.startswith("A_"):
            suffix = "" if name == "A_mt" else name[1:]
            dc, amax = d[f"dc{suffix}"], d[f"Amax{suffix}"]
            frozen = rng.uniform(size=n) < 0.5
            ys[:, k] = np.where(frozen, dc, rng.uniform(dc, amax, n))
            ys[:, names.index(f"dA{name[1:]}")] = np.where(frozen, 0.0, rng.uniform(-30, 30, n))
    return ys, rng.uniform(0, 60 / d["HR"], n)


@pytest.mark.parametrize("preset", ONE_PER_CONFIGURATION)
def test_vector_field_matches_scipy_at_random_states(preset):
    """The exact law's modes and vector field off the trajectory, every valve in either
    mode, against the reference's equations."""
    p = cvsjax.preset(preset)
    ys, ts = _random_states(p, 60, np.random.default_rng(7))
    rows = [reference_rhs(p.to_dict(), t, y) for t, y in zip(ts, ys)]
    ys = np.array([r[2] for r in rows])  # closed Smith valves' flows set to 0
    modes_ref = np.array([[r[1][v] for v in VALVES] for r in rows], float)
    dy_ref = np.array([r[0] for r in rows])

    @jax.jit
    def field(t, y):
        modes = modes_from_state(t, y, p)
        return modes, vector_field(t, y, p, "exact", None, modes)

    modes, dy = jax.vmap(field)(jnp.asarray(ts), jnp.asarray(ys))
    assert (0 < modes_ref.mean(axis=0)).all() and (modes_ref.mean(axis=0) < 1).all()
    np.testing.assert_array_equal(np.asarray(modes), modes_ref)
    err = np.abs(np.asarray(dy) - dy_ref) / (np.abs(dy_ref) + 1.0)
    assert err.max() < 1e-9, (err.max(), state_names(p.to_dict())[np.argmax(err.max(0))])
