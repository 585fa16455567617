import json
import math

import numpy as np
import pytest

import cvsjax
from cvsjax.model.parameters import FIELDS, OPTIONS


@pytest.mark.parametrize("name", cvsjax.PRESETS)
def test_presets_build_with_every_flat_name(name):
    p = cvsjax.preset(name)
    d = p.to_dict()
    assert set(d) == set(cvsjax.NAMES) | set(OPTIONS)
    assert all(np.isfinite(d[n]) for n in cvsjax.NAMES)


def test_preset_values_follow_model_md():
    imi, healthy, smith = cvsjax.preset("imi"), cvsjax.preset("healthy"), cvsjax.preset("smith2004")
    assert float(imi.Ees_lvf) == 1.4399 and float(imi.dc) == 0.2 and float(imi.Amax) == 1.3
    assert float(healthy.Ees_lvf) == 2.8798 and float(healthy.dc) == 0.0
    assert float(smith.HR) == 80 and float(smith.C) == 0.375 and smith.mitral == "heaviside"
    assert cvsjax.preset("healthy_heaviside").mitral == "heaviside"
    y0 = np.asarray(cvsjax.initial_state(imi))
    assert math.isclose(y0[[0, 2, 4, 5, 7, 9]].sum(), 1500.0, rel_tol=1e-14)
    assert y0[10] == 0.2  # A starts at dc


def test_with_values_replaces_and_keeps_the_rest():
    p = cvsjax.preset("imi")
    q = cvsjax.with_values(p, Ks=0.06, Ees_lvf=1.5)
    assert float(q.Ks) == 0.06 and float(q.Ees_lvf) == 1.5
    assert float(q.dc) == float(p.dc) and float(p.Ks) == 0.05


def test_unknown_name_suggests_the_nearest():
    with pytest.raises(ValueError, match=r"unknown parameter 'Ees_lv'.*did you mean 'Ees_lvf'"):
        cvsjax.with_values(cvsjax.preset("imi"), Ees_lv=1.0)


def test_unknown_preset_lists_the_valid_ones():
    with pytest.raises(ValueError, match="healthy_heaviside.*imi"):
        cvsjax.preset("IMI2")


@pytest.mark.parametrize(
    "name,value",
    [("Ees_lvf", -1.0), ("E_ao", -0.1), ("R_sys", -1.0), ("R_av", 0.0), ("L_mt", -1e-5),
     ("Amax", -1.0), ("HR", 0.0), ("Ks", float("nan")), ("omega", float("inf")), ("dc", -0.1)],
)  # fmt: skip
def test_invalid_values_name_parameter_value_and_range(name, value):
    with pytest.raises(ValueError) as err:
        cvsjax.with_values(cvsjax.preset("healthy"), **{name: value})
    msg = str(err.value)
    assert name in msg and repr(value) in msg and "expected" in msg and FIELDS[name][0] in msg


def test_dc_must_stay_below_amax():
    with pytest.raises(ValueError, match=r"dc = 1.5.*dc < Amax = 1.3"):
        cvsjax.with_values(cvsjax.preset("imi"), dc=1.5)


def test_json_round_trip_and_partial_files(tmp_path):
    p = cvsjax.with_values(cvsjax.preset("imi"), Ks=0.061)
    path = tmp_path / "p.json"
    cvsjax.save_json(p, path)
    q = cvsjax.load_json(path)
    assert q.to_dict() == p.to_dict()
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps({"Amax": 1.2}))
    r = cvsjax.load_json(partial, base=cvsjax.preset("healthy"))
    assert float(r.Amax) == 1.2 and float(r.Ees_lvf) == 2.8798
    with pytest.raises(ValueError, match="missing parameters"):
        cvsjax.load_json(partial)


@pytest.mark.parametrize(
    "text,match",
    [("{not json", "not valid JSON"), ("[1, 2]", "expected a JSON object"),
     ('{"Ks": "big"}', "Ks = 'big': expected a number"), ('{"Kss": 0.1}', "did you mean 'Ks'"),
     ('{"Amax": -1}', "Amax = -1.0")],
)  # fmt: skip
def test_bad_parameter_files_name_the_file(tmp_path, text, match):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as err:
        cvsjax.load_json(path, base=cvsjax.preset("imi"))
    assert "bad.json" in str(err.value)
