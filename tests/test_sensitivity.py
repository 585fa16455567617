"""Local sensitivities against finite differences; the global methods and their command."""

import numpy as np
import pandas as pd
import pytest

import cvsjax
from cvsjax.cli import main
from identification.studies import sensitivity

NAMES = ("Ks", "dc", "Ees_lvf")
METRICS = ("ESV", "SV", "EF", "regurgitant_fraction")


@pytest.fixture(scope="module")
def local_imi():
    return sensitivity.local(cvsjax.preset("imi"), NAMES, METRICS)


def _simulate(params, name, factor):
    p = cvsjax.with_values(params, **{name: float(getattr(params, name)) * factor})
    sol = cvsjax.simulate(p, tol=1e-10, max_beats=400, n_points=501)
    assert sol.converged
    return sol


@pytest.mark.parametrize("name", ["dc", "Ees_lvf"])
def test_local_sensitivities_match_central_differences(local_imi, name):
    table, waves = local_imi
    params, h = cvsjax.preset("imi"), 1e-4
    up, down = _simulate(params, name, 1 + h), _simulate(params, name, 1 - h)
    m_up, m_down = cvsjax.metrics(up), cvsjax.metrics(down)
    dlog = np.log(1 + h) - np.log(1 - h)
    for metric in METRICS:
        fd = (np.log(m_up[metric]) - np.log(m_down[metric])) / dlog
        assert table.loc[metric, name] == pytest.approx(fd, rel=2e-3, abs=1e-4), metric
    theta = float(getattr(params, name))
    for signal in ("P_ao", "V_lv"):  # theta * d signal / d theta on the saved beat
        fd = (up[signal] - down[signal]) / (2 * h * theta) * theta
        ad = waves[f"{signal}:{name}"].to_numpy()
        np.testing.assert_allclose(ad, fd, rtol=0, atol=2e-3 * np.max(np.abs(fd)))


def test_local_table_shape_and_signs(local_imi):
    table, waves = local_imi
    assert list(table.index) == list(METRICS) and list(table.columns) == list(NAMES)
    # a stiffer LV ejects more: ESV falls; a larger closure defect regurgitates more
    assert table.loc["ESV", "Ees_lvf"] < 0 and table.loc["regurgitant_fraction", "dc"] > 0.5
    assert len(waves) == 501 and "Q_mt:dc" in waves


@pytest.mark.parametrize(
    "names, metrics, method, message",
    [
        (("Ks",), ("t_mv_open",), "local", "no derivative"),
        (("Ks",), ("EFF",), "sobol", "did you mean 'EF'"),
        (("Kss",), ("EF",), "local", "did you mean 'Ks'"),
        (("Ks",), ("EF",), "sobolx", "did you mean 'sobol'"),
        ((), ("EF",), "local", "no parameters"),
    ],
)
def test_bad_requests_are_named(names, metrics, method, message):
    with pytest.raises(ValueError, match=message):
        sensitivity.check_request(names, metrics, method)


def test_morris_command_writes_tables_and_figure(tmp_path, capsys):
    out = tmp_path / "morris"
    argv = ["sensitivity", "--preset", "imi", "--names", "dc,Ees_lvf", "--metrics",
            "EF,t_mv_open", "--method", "morris", "--n", "4", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    table = pd.read_csv(out / "sensitivity.csv")
    assert set(table["parameter"]) == {"dc", "Ees_lvf"} and len(table) == 4
    assert (table["mu_star_low"] <= table["mu_star"] + 1e-12).all()
    assert (table["mu_star"] <= table["mu_star_high"] + 1e-12).all()
    assert (table["n_used"] == 4).all()  # all 12 design points converged
    cohort = pd.read_csv(out / "cohort.csv")
    assert len(cohort) == 12 and (cohort["status"] == "converged").all()
    assert (out / "sensitivity.png").stat().st_size > 10_000


@pytest.mark.slow
def test_sobol_indices_of_the_model_come_with_intervals():
    table, cohort = sensitivity.sobol(
        cvsjax.preset("imi"), ("Ks", "Ees_lvf"), ("ESV",), n=32, progress=False
    )
    assert len(cohort) == 32 * 4 and (cohort["status"] == "converged").all()
    t = table.set_index("parameter")
    for key in ("S1", "ST"):
        assert (t[f"{key}_low"] <= t[key]).all() and (t[key] <= t[f"{key}_high"]).all()
    # ESV is driven by the LV elastance, hardly by Ks (agrees with the local table)
    assert t.loc["Ees_lvf", "ST"] > 0.8 and t.loc["Ks", "ST"] < 0.05
