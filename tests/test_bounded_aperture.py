"""The bounded aperture (`aperture_stop = "amax"`, docs/model.md 11.5): leaflets stop at
Amax. An underdamped IMI valve (D = 0.3) overshoots Amax by ~45 % in the paper's model,
an end the sweeps report as nonphysical; with the stop it converges, inside [dc, Amax]."""

import numpy as np
import pytest

import cvsjax

UNDERDAMPED = {"D": 0.3}


@pytest.fixture(scope="module")
def bounded():
    p = cvsjax.with_values(cvsjax.preset("imi"), aperture_stop="amax", **UNDERDAMPED)
    return {law: cvsjax.simulate(p, valve_law=law) for law in ("exact", "smooth")}


def test_the_paper_model_overshoots_and_is_reported_nonphysical():
    p = cvsjax.with_values(cvsjax.preset("imi"), **UNDERDAMPED)
    sol = cvsjax.simulate(p, valve_law="smooth")  # the imi compilation
    assert sol.result == "nonphysical" and "> Amax" in sol.detail
    assert sol["A_mt"].max() > 1.3 * float(p.Amax)


def test_the_stop_keeps_the_aperture_within_amax(bounded):
    for law, sol in bounded.items():
        amax = float(sol.params.Amax)
        assert sol.result == "converged", (law, sol.detail)
        assert sol["A_mt"].max() <= amax + 1e-9, law
        # the freeze at dc is located to ~1e-9 s, where A moves at ~100s of cm^2/s
        assert sol["A_mt"].min() >= float(sol.params.dc) - 1e-6, law
    exact = bounded["exact"]
    # the stop is reached (free, the valve goes to 1.87): A comes back from Amax at once
    # (at A = Amax the oscillator's restoring force exceeds the pressure's, whatever dP)
    assert exact["A_mt"].max() > float(exact.params.Amax) - 2e-3


def test_smooth_stop_agrees_with_the_exact_one(bounded):
    exact, smooth = bounded["exact"], bounded["smooth"]
    amax = float(exact.params.Amax)
    assert smooth["A_mt"].max() > amax - 1e-3  # stops within a few widths below Amax
    m_e, m_s = cvsjax.metrics(exact), cvsjax.metrics(smooth)
    for k in ("SV", "EDV", "regurgitant_volume"):
        assert m_s[k] == pytest.approx(m_e[k], abs=0.2), k
    # the whole beat: the area within a few widths of the exact law away from switches
    assert np.median(np.abs(smooth["A_mt"] - exact["A_mt"])) < 1e-3
