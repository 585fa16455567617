"""The metrics of docs/model.md 11.3 on the model family, each against independent evidence
(the traces themselves, `scipy.signal.find_peaks`, synthetic waves of known shape); the
range check on every chamber and aperture; the paper's configurations unchanged; and the
calibration targets of 11.4 on the three presets of section 11 (exact law), against
docs/calibration.md. Each configuration is simulated once (`steady` and module fixtures)."""

import json
import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import find_peaks

import cvsjax
from cvsjax.analysis import targets
from cvsjax.cli import main
from cvsjax.model import metrics as M
from cvsjax.model.chambers.active_atria import filling_waves
from cvsjax.model.options import VALVES

HERE = os.path.dirname(os.path.abspath(__file__))
FAMILY = ("healthy_atria", "imi_atria", "healthy_dynamic_valves")
PAPER = ("smith2004", "healthy_heaviside", "healthy", "imi")
# the tables of docs/model.md, typed from the text: section 10, then 11.3
SECTION_10 = ("EDV", "ESV", "SV", "EF", "SV_forward", "CO", "regurgitant_volume",
              "regurgitant_fraction", "P_ao_sys", "P_ao_dia", "P_lv_max", "EDP", "Q_mt_peak",
              "t_Q_mt_peak", "t_mv_open", "t_A_max", "t_mv_close", "pv_corners")  # fmt: skip
ATRIAL_11_3 = {
    "E_peak": "ml/s", "A_peak": "ml/s", "E_over_A": "-", "atrial_filling_fraction": "-",
    "P_la_mean": "mmHg", "P_la_a": "mmHg", "P_la_v": "mmHg",
    "pulmonary_vein_reversal_volume": "ml", "V_la_max": "ml", "V_la_min": "ml", "LA_EF": "-",
}  # fmt: skip
VALVE_11_3 = {f"{pre}{v}{post}": unit for v in ("mt", "av", "tc", "pv")
              for pre, post, unit in (("t_", "_open", "s"), ("t_", "_close", "s"),
                                      ("regurgitant_volume_", "", "ml"),
                                      ("regurgitant_fraction_", "", "-"))}  # fmt: skip


@pytest.fixture(scope="module")
def family(steady):
    return {p: steady(p, "exact") for p in FAMILY}


PAPER_POINTS = 201
"""Samples of the beat in tests/data/presets_before_the_family.json."""


@pytest.fixture(scope="module")
def paper_metrics():
    """The metrics of healthy and imi (exact law) on the stored samples: the operating
    point's reference and the check that the paper's metrics did not change (one compile).
    On Kvaerno5, the exact law's integrator in the code that stored them (the default is
    Rodas4: within its tolerance, tests/test_reference.py)."""
    return {name: cvsjax.metrics(cvsjax.simulate(cvsjax.preset(name), valve_law="exact",
                                                 n_points=PAPER_POINTS, throw=True,
                                                 solver=cvsjax.Kvaerno5()))
            for name in ("healthy", "imi")}  # fmt: skip


@pytest.fixture(scope="module")
def reference(paper_metrics):
    return paper_metrics["healthy"]


def _exact(params):
    return cvsjax.simulate(params, valve_law="exact", throw=True)


@pytest.fixture(scope="module")
def fibrillation():
    """healthy_atria without atrial contraction (atrial fibrillation)."""
    return _exact(cvsjax.with_values(cvsjax.preset("healthy_atria"), E_act_la=0.0, E_act_ra=0.0))


DC_AV = 0.2
"""cm^2: R_av (Amax_av / dc_av)^2 = 4 mmHg s/ml against a diastolic gradient of ~60 mmHg."""


@pytest.fixture(scope="module")
def leaky_aortic():
    """healthy_dynamic_valves with an aortic closure defect (aortic regurgitation)."""
    return _exact(cvsjax.with_values(cvsjax.preset("healthy_dynamic_valves"), dc_av=DC_AV))


def _beat(sol, name):
    """A signal without its last sample (the next beat's first) and the sample step [s]."""
    return np.asarray(sol[name])[:-1], float(sol.t[1] - sol.t[0])


# ---- names --------------------------------------------------------------------------


def test_the_paper_configurations_keep_their_metrics():
    for name in PAPER:
        p = cvsjax.preset(name)
        assert cvsjax.metric_names(p) == SECTION_10 == cvsjax.METRIC_NAMES
        assert M.waveform_metric_names(p) == M.WAVEFORM_METRICS


def test_the_metric_list_follows_the_configuration():
    atria = cvsjax.preset("healthy_atria")
    assert cvsjax.metric_names(atria) == SECTION_10 + tuple(ATRIAL_11_3) + tuple(VALVE_11_3)
    aortic_only = cvsjax.with_values(cvsjax.preset("healthy"), aortic="aperture")
    assert cvsjax.metric_names(aortic_only) == SECTION_10 + tuple(VALVE_11_3)
    for name, unit in {**ATRIAL_11_3, **VALVE_11_3}.items():
        assert cvsjax.METRIC_UNITS[name] == unit


def test_the_paper_presets_metrics_are_as_stored_before_the_family(paper_metrics):
    """healthy and imi (exact law, 201 samples) give the metrics stored from the code without
    the model family (tests/data/presets_before_the_family.json) to round-off."""
    stored = json.load(open(os.path.join(HERE, "data", "presets_before_the_family.json")))
    for name, m in paper_metrics.items():
        assert tuple(m) == SECTION_10 and not m.notes
        before = stored[f"{name}/exact"]["metrics"]
        assert set(before) == set(SECTION_10) - {"pv_corners"}
        for k, v in before.items():
            assert m[k] == pytest.approx(v, rel=1e-9, abs=1e-12, nan_ok=True), (name, k)


# ---- the left atrium ----------------------------------------------------------------


@pytest.mark.parametrize("preset", FAMILY)
def test_atrial_volumes_pressure_and_reversal_against_the_traces(family, preset):
    sol = family[preset]
    m = cvsjax.metrics(sol)
    v_la, dt = _beat(sol, "V_la")
    assert m["V_la_max"] == v_la.max() and m["V_la_min"] == v_la.min()
    assert m["LA_EF"] == pytest.approx((v_la.max() - v_la.min()) / v_la.max(), rel=1e-12)
    p_la, _ = _beat(sol, "P_la")
    assert m["P_la_mean"] == pytest.approx(p_la.mean(), rel=1e-6)  # periodic: any rule
    q_pula, _ = _beat(sol, "Q_pula")
    assert q_pula.min() < 0  # reversal in atrial systole
    reversal = np.sum(np.maximum(-q_pula, 0.0)) * dt
    assert m["pulmonary_vein_reversal_volume"] == pytest.approx(reversal, rel=1e-3)
    # a-wave: the local maximum of P_la nearest the atrial activation's peak
    centre = float(sol.params.C - sol.params.AV_delay)
    peaks, _ = find_peaks(np.concatenate([p_la, p_la]))
    times = np.mod(peaks * dt, 1.0)
    distance = np.abs(np.mod(times - centre + 0.5, 1.0) - 0.5)
    assert m["P_la_a"] == pytest.approx(np.concatenate([p_la, p_la])[peaks[np.argmin(distance)]])
    # v-wave: the highest P_la between mitral closure and opening
    t = np.asarray(sol.t)[:-1]
    closed = (t > m["t_mv_close"]) & (t < m["t_mv_open"])
    assert m["P_la_v"] == pytest.approx(p_la[closed].max(), abs=0.02)


def _filling_window(sol, m):
    """Q_mt from mitral opening to the next closure (doubled beat) and its start index."""
    q, dt = _beat(sol, "Q_mt")
    start = int(math.ceil(m["t_mv_open"] / dt))
    stop = int(math.floor((m["t_mv_close"] + 1.0) / dt))
    return np.concatenate([q, q])[start : stop + 1], dt


@pytest.mark.parametrize("preset", FAMILY)
def test_E_and_A_waves_are_the_peaks_of_the_filling_flow(family, preset):
    sol = family[preset]
    m = cvsjax.metrics(sol)
    w, dt = _filling_window(sol, m)
    peaks, _ = find_peaks(w, height=0.05 * w.max())
    assert len(peaks) == 2, peaks  # an E and an A wave
    e, a = w[peaks]
    assert m["E_peak"] == pytest.approx(e, rel=2e-3) and m["E_peak"] >= e
    assert m["A_peak"] == pytest.approx(a, rel=2e-3) and m["A_peak"] >= a
    assert m["E_over_A"] == pytest.approx(e / a, rel=4e-3)
    trough = peaks[0] + np.argmin(w[peaks[0] : peaks[1]])
    forward = np.maximum(w, 0.0)
    assert m["atrial_filling_fraction"] == pytest.approx(
        forward[trough:].sum() / forward.sum(), abs=5e-3
    )
    assert not cvsjax.metrics(sol).notes


def test_atrial_fibrillation_has_no_A_wave(fibrillation):
    m = cvsjax.metrics(fibrillation)
    w, _ = _filling_window(fibrillation, m)
    peaks, _ = find_peaks(w, height=0.05 * w.max())
    assert len(peaks) == 1  # the E wave only
    assert m["E_peak"] == pytest.approx(w[peaks[0]], rel=2e-3)
    assert math.isnan(m["A_peak"]) and math.isnan(m["E_over_A"])
    assert "no atrial contraction" in m.notes["E_over_A"]
    assert m["atrial_filling_fraction"] == 0.0


def _gaussian_waves(separation, e=300.0, a=150.0, width=0.04):
    """A synthetic filling window: E and A Gaussian waves `separation` s apart."""
    t = np.arange(0.0, 1.0, 1e-3)
    wave = lambda centre: np.exp(-(((t - centre) / width) ** 2))  # noqa: E731
    return t, e * wave(0.2) + a * wave(0.2 + separation)


def test_filling_waves_of_known_shape():
    t, q = _gaussian_waves(0.4)
    window = np.arange(1000)  # the whole synthetic beat: both waves fully inside
    out, notes = filling_waves(t, q, window, e_act_la=0.3)
    assert not notes
    assert out["E_peak"] == pytest.approx(300.0, rel=1e-4)
    assert out["A_peak"] == pytest.approx(150.0, rel=1e-4)
    assert out["t_E_peak"] == pytest.approx(0.2, abs=1e-4)
    assert out["t_A_peak"] == pytest.approx(0.6, abs=1e-4)
    assert out["atrial_filling_fraction"] == pytest.approx(1 / 3, rel=1e-6)  # area ratio
    t, q = _gaussian_waves(0.04)  # merged: one hump
    out, notes = filling_waves(t, q, window, e_act_la=0.3)
    assert math.isnan(out["E_over_A"]) and math.isnan(out["atrial_filling_fraction"])
    assert "merge" in notes["E_over_A"]


# ---- valves -------------------------------------------------------------------------


def _first_last(mask, dt):
    """Times [s] of the first and last True of a cyclic mask's longest run."""
    idx = np.flatnonzero(mask)
    gaps = np.flatnonzero(np.diff(idx) > 1)
    if len(gaps) == 1:  # the run wraps past the end of the beat
        return idx[gaps[0] + 1] * dt, idx[gaps[0]] * dt
    return idx[0] * dt, idx[-1] * dt


@pytest.mark.parametrize("preset", FAMILY)
def test_valve_timings_bracket_the_open_samples(family, preset):
    """Each valve opens within one sample before the first sample it is open (Q > 0 for a
    Smith valve, A > dc for an aperture) and closes within one after the last."""
    sol = family[preset]
    m = cvsjax.metrics(sol)
    assert (m["t_mt_open"], m["t_mt_close"]) == (m["t_mv_open"], m["t_mv_close"])
    for v in VALVES:
        aperture = sol.params.valve_model(v) == "aperture"
        x, dt = _beat(sol, f"A_{v}" if aperture else f"Q_{v}")
        dc = float(getattr(sol.params, "dc" if v == "mt" else f"dc_{v}")) if aperture else 0.0
        first, last = _first_last(x > dc + 1e-9, dt)
        period = 1.0
        assert 0 <= np.mod(first - m[f"t_{v}_open"], period) <= dt + 1e-12, v
        assert 0 <= np.mod(m[f"t_{v}_close"] - last, period) <= dt + 1e-12, v


def test_smith_valves_have_no_backflow(family):
    m = cvsjax.metrics(family["healthy_atria"])
    for v in ("av", "tc", "pv"):
        assert m[f"regurgitant_volume_{v}"] == 0.0 and m[f"regurgitant_fraction_{v}"] == 0.0
    assert m["regurgitant_volume_mt"] == m["regurgitant_volume"] > 0  # the Paeme mitral's


def test_aortic_regurgitation_through_a_closure_defect(family, leaky_aortic):
    competent = cvsjax.metrics(family["healthy_dynamic_valves"])
    leaky = cvsjax.metrics(leaky_aortic)
    for sol, m in ((family["healthy_dynamic_valves"], competent), (leaky_aortic, leaky)):
        q, dt = _beat(sol, "Q_av")
        back = np.sum(np.maximum(-q, 0.0)) * dt
        assert m["regurgitant_volume_av"] == pytest.approx(back, rel=1e-3, abs=1e-6)
        forward = np.sum(np.maximum(q, 0.0)) * dt
        assert m["regurgitant_fraction_av"] == pytest.approx(back / forward, rel=2e-3)
    assert competent["regurgitant_fraction_av"] < 0.03  # closing backflow only
    # the defect leaks all diastole: backflow while the valve is closed (A_av = dc_av)
    q, dt = _beat(leaky_aortic, "Q_av")
    a, _ = _beat(leaky_aortic, "A_av")
    assert np.all(q[a <= DC_AV + 1e-9] < 0)
    assert leaky["regurgitant_volume_av"] > competent["regurgitant_volume_av"] + 5.0


# ---- the range check ----------------------------------------------------------------


def test_the_range_check_covers_every_volume_and_aperture(family):
    sol = family["healthy_dynamic_valves"]
    p = sol.params
    assert M.physical_signals(p) == (*M.layout_of(p).volumes, "A_mt", "A_av", "A_tc", "A_pv")
    good = {k: np.asarray(v) for k, v in sol.traces.items()}
    for name, value, why in (("V_la", -1.0, "V_la = -1 ml <= 0"),
                             ("V_ra", 0.0, "V_ra = 0 ml <= 0"),
                             ("A_av", 3.5, "A_av = 3.5 cm^2 > Amax = 3"),
                             ("A_tc", -0.01, "A_tc = -0.01 cm^2 < 0"),
                             ("A_pv", 3.2, "A_pv = 3.2 cm^2 > Amax = 3")):  # fmt: skip
        bad = dict(good)
        bad[name] = good[name].copy()
        bad[name][100] = value
        ranges = M.extremes(sol.t, bad, p)
        assert M.nonphysical_detail(ranges, p).startswith(why), name
        assert not bool(M.physical(ranges, p))
        traced = jax.jit(lambda tr: M.physical(M.extremes(jnp.asarray(sol.t), tr, p, xp=jnp), p))
        assert not bool(traced({k: jnp.asarray(v) for k, v in bad.items()}))
    assert M.nonphysical_detail(M.extremes(sol.t, good, p), p) == ""
    assert bool(M.physical(M.extremes(sol.t, good, p), p))


def test_waveform_metrics_are_differentiable(family):
    sol = family["healthy_dynamic_valves"]
    p = sol.params
    t = jnp.asarray(sol.t)
    traces = {k: jnp.asarray(v) for k, v in sol.traces.items()}
    names = M.waveform_metric_names(p)
    assert {"V_la_max", "LA_EF", "P_la_mean", "regurgitant_fraction_av"} <= set(names)

    def scaled(s, name):  # V_la and Q_pula scaled by s
        tr = dict(traces, V_la=s * traces["V_la"], Q_pula=s * traces["Q_pula"])
        return M.waveform_metrics(t, tr, p)[name]

    m = cvsjax.metrics(sol)
    assert jax.grad(scaled)(1.0, "V_la_max") == pytest.approx(m["V_la_max"])
    assert jax.grad(scaled)(1.0, "LA_EF") == pytest.approx(0.0, abs=1e-12)  # scale-free
    reversal = jax.grad(scaled)(1.0, "pulmonary_vein_reversal_volume")
    assert reversal == pytest.approx(m["pulmonary_vein_reversal_volume"])


# ---- calibration (MODEL.md 11.4) ------------------------------------------------------


def _documented_unmet():
    """preset -> quantities the table of docs/calibration.md marks NOT met."""
    text = open(os.path.join(HERE, "..", "docs", "calibration.md")).read()
    lines = [ln for ln in text.splitlines() if ln.startswith("| quantity |")]
    assert lines, "docs/calibration.md has no targets table"
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = text[text.index(lines[0]) :].splitlines()[2:]
    unmet = {name: set() for name in header[2:]}
    for row in rows:
        if not row.startswith("|"):
            break
        cells = [c.strip() for c in row.strip("|").split("|")]
        for name, cell in zip(header[2:], cells[2:]):
            if re.search(r"NOT met", cell):
                unmet[name].add(cells[0])
    return unmet


@pytest.mark.parametrize("preset", (*FAMILY, "healthy_mynard"))
def test_the_presets_meet_the_calibration_targets(steady, reference, preset):
    rows = targets.target_table(steady(preset, "exact"), reference)
    quantities = [r["quantity"] for r in rows]
    assert len(quantities) == len(set(quantities)) >= 12
    moving_av = preset in ("healthy_dynamic_valves", "healthy_mynard")
    assert ("regurgitant_fraction_av" in quantities) == moving_av
    unmet = {r["quantity"] for r in rows if not r["met"]}
    documented = _documented_unmet()[preset]
    if preset.startswith("healthy"):
        assert unmet == set(), rows  # a healthy preset meets every target
    assert unmet == documented, rows


@pytest.mark.slow
def test_simulate_with_atria_writes_the_targets(tmp_path, capsys):
    """(slow: the operating point's reference, the healthy preset at 1 ms, compiles again:
    about 40 s)"""
    out = tmp_path / "atria"
    assert main(["simulate", "--preset", "healthy_atria", "--valve-law", "exact",
                 "--out", str(out)]) == 0  # fmt: skip
    m = json.loads((out / "metrics.json").read_text())
    assert set(cvsjax.metric_names(cvsjax.preset("healthy_atria"))) <= set(m)
    lines = (out / "targets.csv").read_text().splitlines()
    assert lines[0] == "quantity,target,value,unit,met"
    assert all(line.endswith(",True") for line in lines[1:]), lines
    assert "| E_over_A |" in capsys.readouterr().out
