"""The tools on the model family's configurations: fits of atrial and valve parameters,
options wherever parameters are set, and identifiability with and without an A wave."""

import json
import os

import numpy as np
import pytest

import cvsjax

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FIVE = ("E_act_la", "AV_delay", "Ks", "dc", "Ees_lvf")


def test_options_are_set_like_parameters(tmp_path):
    from cvsjax.cli import parse_set

    p = cvsjax.with_values(cvsjax.preset("healthy"), **parse_set(["atria=active", "aortic=smith"]))
    assert p.atria == "active" and p.aortic == "heaviside"  # "smith" is Smith's law
    path = tmp_path / "p.json"
    cvsjax.save_json(cvsjax.preset("healthy_dynamic_valves"), path)
    back = cvsjax.load_json(path, base=cvsjax.preset("healthy"))
    assert back.options == cvsjax.preset("healthy_dynamic_valves").options
    assert json.loads(path.read_text())["pulmonary"] == "aperture"


def test_the_command_line_knows_every_option():
    from cvsjax.cli import OPTION_NAMES
    from cvsjax.model.parameters import OPTIONS

    assert OPTION_NAMES == tuple(OPTIONS)  # --set NAME=VALUE keeps these as strings


def test_a_sweep_config_sets_an_option(tmp_path):
    from identification.studies.cohort import load_sweep_config

    (tmp_path / "s.toml").write_text(
        'preset = "healthy_atria"\nn = 2\n[parameters]\n'
        'Amax_av = { dist = "uniform", low = 2.0, high = 3.0 }\n[set]\naortic = "aperture"\n'
    )
    config = load_sweep_config(tmp_path / "s.toml")
    assert config.set_values == {"aortic": "aperture"}
    base = config.base()
    assert base.aortic == "aperture" and base.atria == "active"


def test_the_a_wave_window_is_the_atrial_pulse():
    from identification.studies.identifiability import a_wave_window

    p = cvsjax.preset("healthy_atria")
    lo, hi = a_wave_window(p)
    sigma = 1.0 / np.sqrt(2.0 * float(p.B_a))
    centre = float(p.C) - float(p.AV_delay)
    assert (lo, hi) == pytest.approx((centre - 2 * sigma, centre + 2 * sigma))
    # the activation there is at least exp(-2) of its peak, outside below it
    from cvsjax.model.chambers.active_atria import atrial_activation

    assert float(atrial_activation(np.mod(lo + 1e-6, 1.0), p)) >= np.exp(-2.0) - 1e-6


@pytest.mark.slow
def test_a_fit_of_atrial_and_valve_parameters_recovers_the_truth():
    """data/imi_atria_noisy.csv: P_lv, P_la, Q_mt, A_mt of imi_atria (2 % noise) at five
    changed values; a fit from the preset's values holds each inside its 95 % interval."""
    from cvsjax.io.data import load_csv
    from identification.fitting.fit import fit

    data = load_csv(os.path.join(ROOT, "data", "imi_atria_noisy.csv"))
    with open(os.path.join(ROOT, "data", "imi_atria_noisy.truth.json")) as f:
        truth = json.load(f)["parameters"]
    base = cvsjax.preset("imi_atria")
    assert all(float(getattr(base, n)) != truth[n] for n in FIVE)  # the start is not the truth
    result = fit(data, base, FIVE, progress=False)
    assert result.converged, result.summary()
    for n in FIVE:
        lo, hi = result.ci95[n]
        assert lo <= truth[n] <= hi, (n, truth[n], (lo, hi))


def test_sensitivity_requests_follow_the_configuration():
    from identification.studies.sensitivity import check_request

    atria = cvsjax.preset("healthy_atria")
    check_request(("E_act_la",), ("V_la_max", "SV"), "local", atria)  # differentiable there
    check_request(("AV_delay",), ("E_over_A",), "sobol", atria)  # located: global only
    with pytest.raises(ValueError, match="no derivative"):
        check_request(("AV_delay",), ("E_over_A",), "local", atria)
    with pytest.raises(ValueError, match="V_la_max"):
        check_request(("Ks",), ("V_la_max",), "local", cvsjax.preset("imi"))
