import csv
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import cvsjax
from cvsjax.cli import main


def _png(path):
    data = path.read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--out", str(out)]) == 0
    return out


def test_reproduce_writes_metrics_table_and_figures(reproduced, capsys):
    metrics = json.loads((reproduced / "metrics.json").read_text())
    assert set(metrics) == {"healthy_heaviside", "healthy", "imi"}
    for case in metrics.values():
        assert set(cvsjax.METRIC_NAMES) <= set(case) and case["result"] == "converged"
    with open(reproduced / "paper_comparison.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["case", "metric", "paper", "cvsjax", "unit"]
    keys = {(r["case"], r["metric"]) for r in rows}
    for k in [("healthy", "t_mv_open"), ("healthy", "t_A_max"), ("healthy", "t_mv_close"),
              ("healthy", "Q_mt_peak"), ("healthy", "ESV"), ("healthy", "SV"), ("imi", "ESV"),
              ("imi", "SV"), ("healthy_vs_heaviside", "dV_lv_av_open")]:  # fmt: skip
        assert k in keys
    imi_esv = next(r for r in rows if r["case"] == "imi" and r["metric"] == "ESV")
    assert float(imi_esv["cvsjax"]) == pytest.approx(metrics["imi"]["ESV"])
    for n in range(4, 12):
        assert _png(reproduced / f"fig{n:02d}.png")


def test_simulate_writes_trace_metrics_and_figure(tmp_path):
    params = tmp_path / "p.json"
    params.write_text(json.dumps({"Amax": 1.25}))
    out = tmp_path / "sim"
    rc = main(["simulate", "--preset", "imi", "--params", str(params), "--set", "Ks=0.06",
               "--valve-law", "exact", "--out", str(out)])  # fmt: skip
    assert rc == 0
    with open(out / "trace.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0][0] == "t [s]" and "P_lv [mmHg]" in rows[0] and "A_mt [cm^2]" in rows[0]
    assert len(rows[0]) == 1 + len(cvsjax.SIGNAL_NAMES)
    assert len(rows) == 1 + 1001 and float(rows[2][0]) == pytest.approx(0.001)
    m = json.loads((out / "metrics.json").read_text())
    assert m["result"] == "converged" and m["beats"] > 5 and set(cvsjax.METRIC_NAMES) <= set(m)
    assert min(float(r[rows[0].index("A_mt [cm^2]")]) for r in rows[1:]) >= 0.2 - 1e-12
    assert _png(out / "pv_loop.png")


@pytest.mark.parametrize(
    "args,message",
    [(["--preset", "imii"], "did you mean 'imi'"),
     (["--preset", "imi", "--set", "Ks=abc"], "not a number"),
     (["--preset", "imi", "--set", "Kss=0.1"], "did you mean 'Ks'"),
     (["--preset", "imi", "--set", "Amax=-1"], "Amax = -1.0"),
     (["--preset", "imi", "--params", "/nonexistent.json"], "nonexistent.json")],
)  # fmt: skip
def test_simulate_bad_input_is_a_clear_error(tmp_path, capsys, args, message):
    assert main(["simulate", *args, "--out", str(tmp_path / "x")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("command", ["simulate", "reproduce"])
def test_every_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0 and "--out" in capsys.readouterr().out


def test_synth_writes_data_sidecar_and_truth(tmp_path, capsys, monkeypatch):
    from cvsjax.io.data import load_csv

    out = tmp_path / "p.csv"
    argv = ["synth", "--preset", "imi", "--set", "dc=0.25", "--signals", "P_lv,Q_mt",
            "--noise", "0.01", "--rate", "250", "--beats", "2", "--out", str(out)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", ["pytest", "-x", "tests"])  # not the command's
    assert main(argv) == 0
    data = load_csv(out)  # reads the sidecar p.json, not p.truth.json
    assert data.names == ("P_lv", "Q_mt") and data.n == 500 and data.scalars["HR"] == 60.0
    assert data.noise["P_lv"] == pytest.approx(0.01 * np.ptp(data.signals["P_lv"]), rel=0.05)
    truth = json.loads((tmp_path / "p.truth.json").read_text())
    assert truth["parameters"]["dc"] == 0.25 and "synth" in truth["made_by"]
    assert truth["made_by"] == "cvsjax " + " ".join(argv)  # main's arguments, not sys.argv


def test_fit_command_writes_json_and_figure(tmp_path, capsys):
    data = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data", "imi_a_clean.csv")
    argv = ["fit", data, "--preset", "imi", "--fit", "Ks,omega,D,Amax,dc,Ees_lvf",
            "--start", "Ks=0.045", "--max-iter", "2", "--out", str(tmp_path)]  # fmt: skip
    assert main(argv) in (0, 1)  # 2 iterations: converged or not, but no error
    out = json.loads((tmp_path / "fit.json").read_text())
    assert set(out["estimates"]) == {"Ks", "omega", "D", "Amax", "dc", "Ees_lvf", "shift"}
    assert out["iterations"] == 2 and out["start"]["Ks"] == 0.045
    assert _png(tmp_path / "fit.png")
    assert "95 % interval" in capsys.readouterr().out


def test_fit_command_names_a_missing_file(tmp_path, capsys):
    argv = ["fit", str(tmp_path / "nope.csv"), "--preset", "imi", "--fit", "Ks",
            "--out", str(tmp_path)]  # fmt: skip
    assert main(argv) == 2
    assert "nope.csv" in capsys.readouterr().err


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PLUGIN_COMMANDS = ("synth", "fit", "posterior", "sweep", "sensitivity", "identifiability")


def test_the_parser_and_help_load_no_jax():
    """`cvsjax --help` answers without JAX, numpy or a model module (JAX alone takes ~1 s
    to import)."""
    code = textwrap.dedent("""
        import contextlib, io, sys
        from cvsjax.cli import build_parser, main
        build_parser()
        for argv in (["--help"], ["fit", "--help"], ["sensitivity", "--help"]):
            with contextlib.redirect_stdout(io.StringIO()):
                try:
                    main(argv)
                except SystemExit as exit_:
                    assert exit_.code == 0, argv
        heavy = ("jax", "numpy", "cvsjax.model.equations", "cvsjax.model.parameters",
                 "identification.fitting.fit", "identification.studies.synthetic")
        loaded = [m for m in heavy if m in sys.modules]
        assert not loaded, loaded
    """)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=120)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]


def test_the_preset_names_of_the_help_are_the_presets():
    from cvsjax.cli import PRESET_NAMES

    assert PRESET_NAMES == cvsjax.PRESETS


def test_identification_commands_come_from_its_plugin():
    from cvsjax.cli import _plugins, build_parser
    from identification.cli import register

    assert register in _plugins()
    choices = build_parser()._subparsers._group_actions[0].choices
    assert list(choices) == ["simulate", "reproduce", *PLUGIN_COMMANDS]


@pytest.mark.parametrize("command", PLUGIN_COMMANDS)
def test_every_plugin_subcommand_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([command, "--help"])
    assert exit_.value.code == 0 and "--out" in capsys.readouterr().out


@pytest.mark.parametrize("command", ["sensitivity", "identifiability"])
def test_params_is_the_parameter_file_everywhere(command, tmp_path, capsys):
    signals = ["--signals", "P_lv"] if command == "identifiability" else []
    argv = [command, "--preset", "imi", "--params", "/nonexistent.json", "--names", "Ks",
            *signals, "--out", str(tmp_path / "x")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"cvsjax {command}: error:" in err and "nonexistent.json" in err
    assert "Traceback" not in err and not (tmp_path / "x").exists()


def test_a_plugin_adds_its_commands_with_the_core_error_handling(tmp_path, monkeypatch, capsys):
    import importlib.metadata

    plugin = textwrap.dedent("""
        def register(sub, helpers):
            p = sub.add_parser("demo", help="a demo command")
            helpers.add_param_args(p)
            p.set_defaults(func=lambda args: run(args, helpers))

        def run(args, helpers):
            if args.set:
                helpers.parse_set(args.set)
            print("demo", args.preset, " ".join(args.argv))
            return 0
    """)
    (tmp_path / "demo_plugin.py").write_text(plugin)
    monkeypatch.syspath_prepend(str(tmp_path))
    demo = importlib.metadata.EntryPoint("demo", "demo_plugin:register", "cvsjax.commands")
    real = importlib.metadata.entry_points

    def entry_points(**kw):
        return (demo,) if kw.get("group") == "cvsjax.commands" else real(**kw)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    assert main(["demo", "--preset", "imi"]) == 0
    assert capsys.readouterr().out == "demo imi demo --preset imi\n"
    assert main(["demo", "--preset", "imi", "--set", "Ks"]) == 2
    err = capsys.readouterr().err
    assert err == "cvsjax demo: error: --set 'Ks': expected NAME=VALUE\n"
    # identification's commands come all the same: bundled, found by import when the entry
    # points do not name them (as in a source tree that is not installed)
    from cvsjax.cli import build_parser

    choices = build_parser()._subparsers._group_actions[0].choices
    assert list(choices) == ["simulate", "reproduce", "demo", *PLUGIN_COMMANDS]


def test_the_integrator_choices_are_cvsjax_solver_integrators():
    """`--integrator` spells its choices out (so that `--help` does not import JAX): they are
    the keys of `cvsjax.solve.solver.INTEGRATORS`, for every subcommand that takes it."""
    from cvsjax.cli import build_parser
    from cvsjax.solve.solver import INTEGRATORS

    parser = build_parser()
    commands = next(a for a in parser._actions if a.choices and "simulate" in a.choices)
    found = 0
    for sub in commands.choices.values():
        for action in sub._actions:
            if "--integrator" in action.option_strings:
                assert tuple(action.choices) == tuple(INTEGRATORS), sub.prog
                found += 1
    assert found >= 2  # simulate and reproduce


def test_the_beat_mode_choices_are_the_manifest_s():
    """`--beats` (fit, posterior) and synth's `--fit-beats` spell out the beat modes: they
    are `cvsjax.io.patient.BEAT_MODES`, the manifest's, and the fit's `identification.
    recording.MODES`."""
    from cvsjax.cli import build_parser
    from cvsjax.io.patient import BEAT_MODES
    from identification.fitting.recording import MODES

    assert tuple(MODES) == tuple(BEAT_MODES)
    parser = build_parser()
    commands = next(a for a in parser._actions if a.choices and "simulate" in a.choices)
    found = 0
    for sub in commands.choices.values():
        for action in sub._actions:
            if {"--beats", "--fit-beats"} & set(action.option_strings) and action.choices:
                assert tuple(action.choices) == tuple(BEAT_MODES), sub.prog
                found += 1
    assert found >= 3  # fit, posterior, synth
