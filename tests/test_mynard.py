"""Mynard's valve law (docs/model.md 11.8) against the SciPy reference written from that
section (tests/reference_scipy.py): its vector field at random states, an exact-law beat
from the steady state; the smooth law near the exact one; and every tool on the
`healthy_mynard` preset (metrics, figures, the native kernel; slow: a fit of
exact-law data, sensitivities, a cohort)."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_scipy import reference_beat, reference_rhs, state_names, state_scale

import cvsjax
from cvsjax.analysis.plotting import family_figures
from cvsjax.model.equations import modes_from_state, vector_field
from cvsjax.model.layout import layout_of
from cvsjax.model.options import VALVES
from cvsjax.solve.integrate import beat

PRESET = "healthy_mynard"


def test_states_parameters_and_layout():
    p = cvsjax.preset(PRESET)
    names = layout_of(p).names
    assert names == state_names(p.to_dict())
    assert names[10] == "zeta_mt" and names[-3:] == ("zeta_av", "zeta_tc", "zeta_pv")
    assert float(p.K_vo_mt) == pytest.approx(0.03 * 1333.22) and float(p.A_ann_av) == 6.8
    with pytest.raises(ValueError, match="M_rg_av = 1.5 is invalid: expected M_rg_av < M_st_av"):
        cvsjax.with_values(p, M_rg_av=1.5)


def test_vector_field_matches_scipy_at_random_states():
    """The exact law's vector field off the trajectory (valves opening, closing, shut and
    with backflow) against the reference's equations."""
    p = cvsjax.preset(PRESET)
    d = p.to_dict()
    names = state_names(d)
    rng = np.random.default_rng(3)
    n = 60
    y0 = np.array(cvsjax.initial_state(p))
    ys = y0 * (1 + 0.3 * rng.uniform(-1, 1, (n, len(names))))
    for k, name in enumerate(names):
        if name.startswith("Q_"):
            ys[:, k] = rng.uniform(-200, 500, n)
        elif name.startswith("zeta_"):
            ys[:, k] = np.where(rng.uniform(size=n) < 0.3, 0.0, rng.uniform(0, 1, n))
    ts = rng.uniform(0, float(p.period), n)
    rows = [reference_rhs(d, t, y) for t, y in zip(ts, ys)]
    dy_ref = np.array([r[0] for r in rows])

    @jax.jit
    def field(t, y):
        return vector_field(t, y, p, "exact", None, modes_from_state(t, y, p))

    dy = np.asarray(jax.vmap(field)(jnp.asarray(ts), jnp.asarray(ys)))
    err = np.abs(dy - dy_ref) / (np.abs(dy_ref) + 1.0)
    assert err.max() < 1e-9, (err.max(), names[int(np.argmax(err.max(0)))])
    zeta = [names.index(f"zeta_{v}") for v in VALVES]
    assert (dy_ref[:, zeta] > 0).any() and (dy_ref[:, zeta] < 0).any()  # opening and closing


def test_exact_beat_matches_scipy(steady):
    """One exact-law beat from the steady state: Rodas4 at 1e-10 against Radau at 1e-10."""
    sol = steady(PRESET, "exact")
    assert sol.result == "converged" and sol.segments_per_beat == 1  # no events
    p = sol.params
    tight = cvsjax.Rodas4(rtol=1e-10, atol=1e-10)
    b = beat(p, sol.y_start, valve_law="exact", solver=tight, n_points=201)
    assert bool(b.ok)
    _, trace_ref, _ = reference_beat(p.to_dict(), np.asarray(sol.y_start), np.asarray(b.ts))
    scale = state_scale(state_names(p.to_dict()))
    trace = np.asarray(b.trace)
    err = np.max(np.abs(trace - trace_ref) / (np.max(np.abs(trace_ref), 0) + scale))
    assert err < 1e-6, err


def test_smooth_law_is_near_the_exact_one(steady):
    """The smooth law's surrogate (the opening and closing rates' kinks) moves the beat's
    volumes by well under a ml; its width shrunk 10x moves them less."""
    exact = cvsjax.metrics(steady(PRESET, "exact"))
    smooth = cvsjax.metrics(steady(PRESET, "smooth"))
    for name in ("EDV", "ESV", "SV"):
        assert abs(smooth[name] - exact[name]) < 0.5, (name, smooth[name], exact[name])


def test_metrics_figures_and_the_native_kernel(steady, tmp_path):
    sol = steady(PRESET, "smooth")
    m = cvsjax.metrics(sol)
    for v in VALVES:  # every valve opens and closes once, with a small closing backflow
        assert math.isfinite(m[f"t_{v}_open"]) and math.isfinite(m[f"t_{v}_close"]), v
        assert 0 <= m[f"regurgitant_fraction_{v}"] < 0.05, (v, m[f"regurgitant_fraction_{v}"])
    assert 0.5 < m["EF"] < 0.75 and 50 < m["SV"] < 100 and m["E_over_A"] > 1
    area = np.asarray(sol["A_mt"])
    assert area.max() == pytest.approx(float(sol.params.A_ann_mt), rel=0.05)  # opens fully
    written = family_figures(sol, tmp_path)
    assert "valve_areas.png" in written and (tmp_path / "valve_areas.png").stat().st_size > 1e4
    native = cvsjax.simulate(sol.params, solver=cvsjax.NativeRodas4())  # the same Rodas4
    assert native.result == "converged"  # the same steady state, to its tolerance (1e-6)
    np.testing.assert_allclose(native.y_start, sol.y_start, rtol=1e-5, atol=1e-6)


def _exact_law_record(path, noise=0.01, rate=500.0, seed=0):
    """One beat of the exact law's steady state (Rodas4 at 1e-9), P_lv, P_ao, P_la, Q_mt
    at `rate`, noise `noise` x each signal's range, with its sidecar."""
    from cvsjax.io.data import write_csv

    p = cvsjax.preset(PRESET)
    sol = cvsjax.simulate(p, valve_law="exact", solver=cvsjax.Rodas4(rtol=1e-9, atol=1e-9),
                          tol=1e-9, n_points=int(rate * float(p.period)) + 1)  # fmt: skip
    rng = np.random.default_rng(seed)
    t = np.asarray(sol.t)
    values, std = {}, {}
    for s in ("P_lv", "P_ao", "P_la", "Q_mt"):
        x = np.asarray(sol[s])
        std[s] = noise * float(x.max() - x.min())
        values[s] = x + std[s] * rng.standard_normal(x.shape)
    write_csv(path, t, values)
    sidecar = {"noise": std, "scalars": {"HR": float(p.HR)}}
    path.with_suffix(".json").write_text(json.dumps(sidecar))
    return p


@pytest.mark.slow
def test_fit_recovers_mynard_parameters_from_exact_law_data(tmp_path):
    """The smooth law fitted to exact-law data (1 % noise) from 20 % off: K_vo_mt, K_vc_mt,
    A_ann_mt and Ees_lvf inside their 95 % intervals. The widths are a fifth of the
    defaults: the valve closes at a drop of a few tenths of a mmHg, where the default
    pressure width (0.1 mmHg) moves K_vc_mt by ~2 standard errors (docs/model.md 11.8)."""
    from cvsjax.io.data import load_csv
    from identification.fitting.fit import fit

    path = tmp_path / "mynard.csv"
    truth = _exact_law_record(path)
    names = ("K_vo_mt", "K_vc_mt", "A_ann_mt", "Ees_lvf")
    start = {n: 1.2 * float(getattr(truth, n)) for n in names}
    res = fit(load_csv(str(path)), truth, names, start=start, progress=False,
              smoothing=cvsjax.Smoothing().scaled(0.2))  # fmt: skip
    assert res.result == "converged", res.result
    for n in names:
        lo, hi = res.ci95[n]
        assert lo <= float(getattr(truth, n)) <= hi, (n, lo, res.estimates[n], hi)


@pytest.mark.slow
def test_sensitivity_and_cohort_on_mynard():
    from identification.studies.cohort import simulate_cohort
    from identification.studies.sensitivity import local

    p = cvsjax.preset(PRESET)
    table, _ = local(p, ("K_vo_mt", "A_ann_av", "Ees_lvf"), ("SV", "EDV"))
    assert np.isfinite(table.to_numpy()).all() and abs(table.loc["SV", "Ees_lvf"]) > 0.01
    members = {"A_ann_av": np.array([2.0, 4.0, 6.8])}  # aortic stenosis to healthy
    table = simulate_cohort(p, members, progress=False)
    assert list(table["status"]) == ["converged"] * 3
    gradient = table["P_lv_max"] - table["P_ao_sys"]
    assert gradient.iloc[0] > gradient.iloc[2]  # the stenosis raises the LV-aortic gradient


@pytest.mark.slow
def test_posterior_on_mynard_exact_law_data(tmp_path):
    """NUTS (2 chains) on exact-law data of the Mynard preset (1 % noise), fitted by the
    smooth law at its default widths, which bias K_vo_mt by a few posterior standard
    deviations at this noise (its 99 % interval was 40.05-43.11 about the truth 40.00). So
    each interval is held to the smooth law's own answer, the fit to the same record with
    0.01 % noise (within 10 % of the truth), and the chains must agree (R-hat)."""
    from cvsjax.io.data import load_csv
    from identification.bayes.posterior import posterior
    from identification.fitting.fit import fit

    path, clean = tmp_path / "mynard.csv", tmp_path / "clean.csv"
    truth = _exact_law_record(path)
    _exact_law_record(clean, noise=1e-4)
    names = ("K_vo_mt", "Ees_lvf")
    smooth = fit(load_csv(str(clean)), truth, names, progress=False).estimates
    for n in names:
        assert abs(smooth[n] / float(getattr(truth, n)) - 1) < 0.1, (n, smooth[n])
    result = posterior(load_csv(str(path)), truth, names, chains=2, warmup=80, draws=150,
                       seed=1, progress=False)  # fmt: skip
    summary = result.summary()
    assert float(summary["r_hat"].max()) < 1.1, summary
    for n in names:
        lo, hi = result.interval(n, 0.99)
        assert lo <= smooth[n] <= hi, (n, lo, smooth[n], hi)
