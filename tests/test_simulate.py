import numpy as np
import pytest
from configurations import ONE_PER_CONFIGURATION, slow_beyond

import cvsjax
from cvsjax.model.equations import signal_names
from cvsjax.model.layout import layout_of
from cvsjax.model.metrics import PV_EVENTS
from cvsjax.solve.integrate import compiled_beat
from cvsjax.solve.simulate import _anderson_jit

LAWS = ("exact", "smooth")


AT_THE_NOISE_FLOOR = {("healthy_dynamic_valves", "smooth")}
"""Configurations whose beat map at rtol = atol = 1e-6 is noisier than the steady-state
tolerance (docs/numerics.md 3.3): the aperture velocities dA_av and dA_pv of the closing
semilunar valves at the beat's start (0.07-0.2 cm^2/s) carry the integrator's absolute error
(~1e-6 cm^2/s), 1e-5 in the measure's 0.01 cm^2/s scale. Anderson then stalls near 1e-5 and
the brute-force fallback ends it (51 beats in all, measured on a 2-core Intel Xeon with
AVX-512; on another machine's round-off Anderson alone converges within 40). A per-state
atol in the measure's units (1e-8 for areas and their velocities) converged in 12 beats
(numerics 3.3)."""


@pytest.mark.parametrize("preset", slow_beyond(ONE_PER_CONFIGURATION))
@pytest.mark.parametrize("law", LAWS)
def test_steady_state_is_reached_with_every_signal(steady, preset, law):
    sol = steady(preset, law)
    assert sol.result == "converged" and sol.change < 1e-6
    if (preset, law) in AT_THE_NOISE_FLOOR:
        assert sol.method in ("anderson", "anderson+brute") and sol.beats <= 80
    else:
        assert sol.method == "anderson" and sol.beats <= 40  # brute force: 75-100 beats
    assert sol.steps_per_beat > 50
    for name in signal_names(sol.params):  # the configuration's: atria, aperture areas
        assert sol[name].shape == sol.t.shape and np.isfinite(sol[name]).all()
    assert sol.t[0] == 0.0 and sol.t[-1] == pytest.approx(60 / float(sol.params.HR))


# 100 beats cost 15-70 s a configuration and law: by default the paper's aperture model
# (both laws); the model family's in the slow suite. Every configuration's volume
# derivatives sum to zero (test_equations) and every preset's steady beat conserves the
# volume (below; one preset per configuration by default).
CONSERVATION = [
    ("imi", "smooth"),
    ("imi", "exact"),
    pytest.param("healthy_dynamic_valves", "exact", marks=pytest.mark.slow),
    pytest.param("imi_atria", "exact", marks=pytest.mark.slow),
    pytest.param("imi_atria", "smooth", marks=pytest.mark.slow),
    pytest.param("healthy_dynamic_valves", "smooth", marks=pytest.mark.slow),
]


@pytest.mark.parametrize("preset,law", CONSERVATION)
def test_blood_volume_is_conserved_over_100_beats(preset, law):
    """The chamber volumes (six; eight with atria) sum to V_total over 100 plain beats from
    Smith's start, at every sample of the last one."""
    p = cvsjax.preset(preset)
    sol = cvsjax.simulate(p, valve_law=law, method="brute", tol=0.0, max_beats=100)
    assert sol.beats == 100 and sol.result == "max_beats"
    volumes = layout_of(p).volumes
    assert len(volumes) == (8 if p.atria == "active" else 6)
    v_total = float(p.V_total)
    drift = abs(sol.y_final[list(layout_of(p).volume_idx)].sum() - v_total) / v_total
    assert drift < 1e-9
    samples = np.sum([sol[v] for v in volumes], axis=0)
    assert np.max(np.abs(samples - v_total)) / v_total < 1e-9


@pytest.mark.parametrize("preset", slow_beyond(ONE_PER_CONFIGURATION))
@pytest.mark.parametrize("law", LAWS)
def test_steady_beat_conserves_blood_volume(steady, preset, law):
    sol = steady(preset, law)
    lay = layout_of(sol.params)
    v_total = float(sol.params.V_total)
    assert abs(sol.y_start[list(lay.volume_idx)].sum() - v_total) / v_total < 1e-12
    samples = np.sum([sol[v] for v in lay.volumes], axis=0)
    assert np.max(np.abs(samples - v_total)) / v_total < 1e-9
    assert abs(sol.total_volume - v_total) / v_total < 1e-9


def test_status_and_throw():
    p = cvsjax.preset("healthy")
    sol = cvsjax.simulate(p, valve_law="exact", max_beats=3)
    assert sol.result == "max_beats" and sol.beats == 3 and len(sol.change_history) == 3
    with pytest.raises(ValueError, match="method"):
        cvsjax.simulate(p, method="newton")
    with pytest.raises(RuntimeError, match="max_beats after 3 beats"):
        cvsjax.simulate(p, valve_law="exact", max_beats=3, throw=True)
    with pytest.raises(ValueError, match="valve_law"):
        cvsjax.simulate(p, valve_law="soft")
    with pytest.raises(KeyError, match="unknown signal"):
        sol["P_xx"]


@pytest.mark.parametrize("method", ["anderson", "brute"])
def test_a_new_parameter_value_does_not_recompile(method):
    p = cvsjax.preset("imi")
    cvsjax.simulate(p, valve_law="exact", max_beats=2, method=method)
    before = compiled_beat._cache_size(), _anderson_jit._cache_size()
    cvsjax.simulate(
        cvsjax.with_values(p, Ks=0.06, Ees_lvf=1.3, HR=70.0),
        valve_law="exact",
        max_beats=2,
        method=method,
    )
    assert (compiled_beat._cache_size(), _anderson_jit._cache_size()) == before


# Agreement of the smooth law (default widths) with the exact law at steady state.
VOLUME_METRICS = ("EDV", "ESV", "SV", "SV_forward", "regurgitant_volume")
PRESSURE_METRICS = ("P_ao_sys", "P_ao_dia", "P_lv_max", "EDP")
TIME_METRICS = ("t_Q_mt_peak", "t_mv_open", "t_A_max", "t_mv_close")


def _disagreement(a, b, skip=()):
    vol = max(abs(a[k] - b[k]) for k in VOLUME_METRICS)
    vol = max(
        vol, *(abs(a["pv_corners"][e]["V_lv"] - b["pv_corners"][e]["V_lv"]) for e in PV_EVENTS)
    )
    prs = max(abs(a[k] - b[k]) for k in PRESSURE_METRICS)
    prs = max(
        prs, *(abs(a["pv_corners"][e]["P_lv"] - b["pv_corners"][e]["P_lv"]) for e in PV_EVENTS)
    )
    flow = abs(a["Q_mt_peak"] - b["Q_mt_peak"]) / abs(b["Q_mt_peak"])
    times = [abs(a[k] - b[k]) for k in TIME_METRICS if np.isfinite(b[k]) and k not in skip]
    return vol, prs, flow, max(times)


@pytest.mark.parametrize("preset", slow_beyond(ONE_PER_CONFIGURATION))
def test_smooth_law_matches_exact_law(steady, preset):
    smooth = cvsjax.metrics(steady(preset, "smooth"))
    exact = cvsjax.metrics(steady(preset, "exact"))
    # Mynard's mitral area saturates at A_ann (zeta -> 1): its peak time is a plateau's
    mynard = steady(preset, "exact").params.mitral == "mynard"
    vol, prs, flow, dt = _disagreement(smooth, exact, skip=("t_A_max",) if mynard else ())
    assert vol < 0.2 and prs < 0.2 and flow < 0.005 and dt < 0.002, (vol, prs, flow, dt)


# healthy_dynamic_valves is left out: at 8x the default widths its smooth tricuspid
# aperture goes below zero (nonphysical, A_tc = -0.004 cm^2 at t = 0.42 s), so the sequence
# 8x, 2x, 0.5x cannot be run there (the fragility of that preset's smooth law, docs/calibration.md)
@pytest.mark.parametrize("preset", slow_beyond(("imi",), ("imi", "imi_atria")))
def test_disagreement_shrinks_with_the_widths(steady, preset):
    """Per configuration with a Paeme mitral (the paper's; with active atria): the smooth
    law tends to the exact one, about linearly in the widths. Below the default widths the
    beats are solved at rtol 1e-8 (at 1e-6 the integrator's noise stalls the iteration)."""
    exact_sol = steady(preset, "exact")
    exact = cvsjax.metrics(exact_sol)
    vols = []
    for factor in (8.0, 2.0, 0.5):
        sm = cvsjax.Smoothing().scaled(factor)
        solver = cvsjax.Rodas4(rtol=1e-8, atol=1e-8) if factor < 1 else None
        sol = cvsjax.simulate(exact_sol.params, smoothing=sm, y0=exact_sol.y_start, tol=1e-7,
                              solver=solver)  # fmt: skip
        assert sol.converged, (factor, sol.result)
        vols.append(_disagreement(cvsjax.metrics(sol), exact)[0])
    assert vols[0] > vols[1] > vols[2], vols
    assert vols[0] / vols[2] > 8, vols  # roughly linear in the width (16x)


def _isovolumic_time(sol):
    """Time [s] the LV is pressurised above P_pu + 2 mmHg with |dV_lv/dt| < 1 ml/s."""
    dv = np.gradient(sol["V_lv"], sol.t)
    iso = (np.abs(dv) < 1.0) & (sol["P_lv"] > sol["P_pu"] + 2.0)
    return iso[:-1].sum() * (sol.t[1] - sol.t[0])


def test_paper_findings_hold(steady):
    healthy, heav, imi = steady("healthy"), steady("healthy_heaviside"), steady("imi")
    m_h, m_hh, m_imi = (cvsjax.metrics(s) for s in (healthy, heav, imi))
    # healthy loops within about 1.5 ml of the Heaviside loops at the corners
    for e in PV_EVENTS:
        assert abs(m_h["pv_corners"][e]["V_lv"] - m_hh["pv_corners"][e]["V_lv"]) < 1.5
    # IMI: loop shifted right, ESV above 75 ml
    assert m_imi["ESV"] > 75 and m_imi["EDV"] > m_h["EDV"] + 30
    # no isovolumic phases in IMI, while the healthy heart has them
    assert _isovolumic_time(imi) < 0.002
    assert _isovolumic_time(healthy) > 0.02
    # negative transmitral flow in systole (while P_lv > P_pu)
    systole = imi["P_lv"] > imi["P_pu"] + 5
    assert imi["Q_mt"][systole].min() < -50 and m_imi["regurgitant_fraction"] > 0.2
    # the aperture never closes below dc
    assert imi["A_mt"].min() >= 0.2 - 1e-12 and healthy["A_mt"].min() >= -1e-12
    assert m_h["regurgitant_fraction"] < m_imi["regurgitant_fraction"]


def test_a_new_tolerance_does_not_recompile():
    """Tolerances are array leaves of the solver (and tol a traced value): changing them
    reuses the compiled Anderson loop and beat."""
    p = cvsjax.preset("imi")
    cvsjax.simulate(p, max_beats=2, solver=cvsjax.Rodas4(rtol=1e-6, atol=1e-6))
    cvsjax.simulate(p, max_beats=2, method="brute", solver=cvsjax.Rodas4(rtol=1e-6, atol=1e-6))
    before = compiled_beat._cache_size(), _anderson_jit._cache_size()
    loose = cvsjax.simulate(p, max_beats=2, tol=1e-3, solver=cvsjax.Rodas4(rtol=1e-4, atol=1e-5))
    brute = cvsjax.simulate(p, max_beats=2, method="brute", solver=cvsjax.Rodas4(rtol=1e-4))
    assert (compiled_beat._cache_size(), _anderson_jit._cache_size()) == before
    tight = cvsjax.simulate(p, max_beats=2, solver=cvsjax.Rodas4(rtol=1e-6, atol=1e-6))
    assert loose.steps_per_beat < tight.steps_per_beat  # the new tolerance took effect
    assert brute.steps_per_beat < tight.steps_per_beat


def test_a_solver_that_is_not_an_integrator_is_refused():
    with pytest.raises(ValueError, match=r"solver = 'rodas4'.*cvsjax.Rodas4"):
        cvsjax.simulate(cvsjax.preset("imi"), valve_law="exact", solver="rodas4")


def test_an_integrator_carries_its_beat():
    """An `Integrator` without its beat functions cannot be made; one without events is
    refused for the exact law by its own flag, before anything is traced."""
    from cvsjax.solve.solver import Integrator

    class Incomplete(Integrator):
        pass

    with pytest.raises(TypeError, match="abstract"):
        Incomplete()

    class SmoothOnly(Integrator):
        events = False

        def smooth_beat(self, params, smoothing, y0, ts, adjoint):
            raise AssertionError("not run")

        def exact_segment(self, params, ts, adjoint):
            raise AssertionError("not run")

    with pytest.raises(ValueError, match="SmoothOnly runs the smooth valve law only"):
        cvsjax.simulate(cvsjax.preset("imi"), valve_law="exact", solver=SmoothOnly())
