"""The model family's figures (atrial filling, the LA loop, valve areas, a pathology against
its baseline) and the files `cvsjax simulate` writes for each configuration.

The steady states are the test run's shared ones (`steady`, conftest): in the whole suite they
cost nothing here.
"""

import numpy as np
import pytest

import cvsjax
from cvsjax.analysis import plotting
from cvsjax.cli import main

BASE_FILES = ["metrics.json", "pv_loop.png", "trace.csv"]
FAMILY_FILES = ["atria.png", "la_pv_loop.png", "valve_areas.png"]


def _png(path):
    data = open(path, "rb").read()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_each_family_figure_draws_a_png(steady, tmp_path):
    base = steady("healthy_dynamic_valves", "exact")
    figures = {
        "atria": plotting.atrial_filling(base),
        "la_pv_loop": plotting.la_pv_loop(base),
        "valve_areas": plotting.valve_areas(base),
        "compare": plotting.compare_family(base, steady("healthy_atria", "smooth"),
                                           ("dynamic valves", "Smith valves"), note="SV"),
    }  # fmt: skip
    for name, fig in figures.items():
        plotting.save_figure(fig, tmp_path / f"{name}.png")
        assert _png(tmp_path / f"{name}.png"), name
    (top, bottom) = figures["atria"].axes
    assert [line.get_label() for line in top.lines[:2]][0] == "P_la"
    assert len(bottom.lines) >= 3  # Q_mt, the E and the A markers
    assert "no figure of eight" in figures["la_pv_loop"].texts[0].get_text()
    titles = [ax.get_title(loc="left") for ax in figures["valve_areas"].axes]
    assert all("aperture law (dynamic)" in t for t in titles), titles


def test_the_filling_marks_order_the_beat(steady):
    sol = steady("healthy_atria", "smooth")
    m = plotting.filling_marks(sol)
    period = float(sol.params.period)
    assert all(np.isfinite(v) for v in m.values()), m
    after_open = {k: (m[k] - m["t_mv_open"]) % period for k in ("t_E_peak", "t_A_peak")}
    assert 0 < after_open["t_E_peak"] < after_open["t_A_peak"]
    assert 0 < (m["t_mv_close"] - m["t_A_peak"]) % period < 0.12  # MODEL.md 11.4
    assert m["E_peak"] == pytest.approx(np.max(sol["Q_mt"]), rel=1e-3)


def test_a_smith_valve_is_drawn_at_amax_while_it_carries_flow(steady):
    sol = steady("healthy_atria", "smooth")
    area = plotting.valve_area(sol, "av")
    assert set(np.unique(area)) == {0.0, float(sol.params.Amax_av)}
    np.testing.assert_array_equal(area > 0, sol["Q_av"] > 1e-6)
    np.testing.assert_array_equal(plotting.valve_area(sol, "mt"), sol["A_mt"])


def test_the_paper_presets_have_no_family_figures(steady, tmp_path):
    assert plotting.family_figures(steady("imi", "smooth"), tmp_path) == []
    assert not list(tmp_path.iterdir())


@pytest.fixture
def cached_simulate(steady, monkeypatch):
    """`cvsjax.simulate` answering with the shared steady state (conftest) of the preset whose
    parameters it is given (the CLI's arguments are simulate's defaults: the same result)."""
    real = cvsjax.simulate

    def simulate(params, valve_law="smooth", tol=1e-6, max_beats=300, n_points=1001, **_):
        assert (tol, max_beats, n_points) == (1e-6, 300, 1001)
        name = next(n for n in cvsjax.PRESETS if cvsjax.preset(n).to_dict() == params.to_dict())
        monkeypatch.setattr(cvsjax, "simulate", real)  # `steady` computes with the real one
        try:
            return steady(name, valve_law)
        finally:
            monkeypatch.setattr(cvsjax, "simulate", simulate)

    monkeypatch.setattr(cvsjax, "simulate", simulate)


def test_simulate_writes_the_family_figures_with_active_atria(cached_simulate, tmp_path, capsys):
    out = tmp_path / "atria"
    assert main(["simulate", "--preset", "healthy_atria", "--out", str(out)]) == 0
    written = sorted(p.name for p in out.iterdir())
    assert set(BASE_FILES + FAMILY_FILES) <= set(written), written
    for name in FAMILY_FILES:
        assert _png(out / name), name
    line = [x for x in capsys.readouterr().out.splitlines() if x.startswith("wrote ")][-1]
    assert all(name in line for name in FAMILY_FILES), line


def test_simulate_of_a_paper_preset_writes_what_it_always_wrote(cached_simulate, tmp_path):
    out = tmp_path / "healthy"
    assert main(["simulate", "--preset", "healthy", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == BASE_FILES
