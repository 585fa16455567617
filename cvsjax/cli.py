"""The `cvsjax` command line: `simulate` and `reproduce` here, the commands of plug-ins
(synth, fit, sweep, sensitivity, identifiability from `identification.cli`) beside them.

A plug-in is a `register(subparsers, helpers)` function named by an entry point of the
group `cvsjax.commands` (pyproject.toml declares identification's). It adds its
subcommands to `subparsers`, each with `set_defaults(func=...)`; `main` calls
`func(args)` with `args.argv` set to the arguments it was given, and turns a
ValueError, OSError or RuntimeError into a one-line error and exit status 2. `helpers`
(`HELPERS`) carries the argument handling all commands share. Building the parser
imports neither JAX nor a model module: commands import what they need when they run.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
import types

from . import CACHE_ENV, ONE_CORE_ENV, pin_to_one_core
from .files import atomic_write_text, finite_or_none

ENTRY_POINT_GROUP = "cvsjax.commands"
# Plug-ins shipped in this distribution: found by import when the entry-point metadata does
# not name them (a source tree on the path, an install made before the group existed).
BUNDLED_PLUGINS = {"identification": "identification.cli:register"}
# The names of cvsjax.PRESETS, for --help without loading the model (a test keeps them equal).
PRESET_NAMES = (
    "smith2004", "healthy_heaviside", "healthy", "imi", "healthy_atria", "imi_atria",
    "healthy_dynamic_valves", "healthy_mynard",
)  # fmt: skip
# The options of cvsjax.model.parameters.OPTIONS (strings; a test keeps them equal).
OPTION_NAMES = ("mitral", "aortic", "tricuspid", "pulmonary", "atria", "rl_form", "aperture_stop")


def parse_set(items) -> dict:
    """`--set NAME=VALUE` items as {name: float}; an option (`OPTION_NAMES`, e.g.
    `atria=active`) keeps its value as a string."""
    values = {}
    for item in items or []:
        name, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE")
        if name.strip() in OPTION_NAMES:
            values[name.strip()] = raw.strip()
            continue
        try:
            values[name.strip()] = float(raw)
        except ValueError:
            raise ValueError(f"--set {item!r}: value {raw!r} is not a number") from None
    return values


def names(text, what):
    """A comma-separated option value as a tuple of names (`what` names the option)."""
    out = tuple(n.strip() for n in text.split(",") if n.strip())
    if not out:
        raise ValueError(f"--{what} {text!r}: expected comma-separated names")
    return out


def params_from_args(args):
    """The Parameters of `--preset`, `--params FILE.json` and `--set` (`add_param_args`)."""
    import cvsjax

    params = cvsjax.preset(args.preset)
    if args.params:
        params = cvsjax.load_json(args.params, base=params)
    return cvsjax.with_values(params, **parse_set(args.set))


def trace_csv(sol) -> str:
    """The last beat as CSV: `t [s]` then every signal with its unit in brackets."""
    from .model.equations import SIGNAL_UNITS, signal_names

    names = signal_names(sol.params)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["t [s]"] + [f"{n} [{SIGNAL_UNITS[n]}]" for n in names])
    for i, t in enumerate(sol.t):
        w.writerow([f"{t:.6f}"] + [f"{sol.traces[n][i]:.10g}" for n in names])
    return buf.getvalue()


def _simulate(params, args, label):
    import cvsjax

    sys.stderr.write(f"{label}: simulating to steady state ({args.valve_law} law)\n")
    n_points = int(round(float(params.period) / 1e-3)) + 1  # 1 ms samples
    from cvsjax.solve.solver import named

    solver = named(args.integrator) if args.integrator else None
    sol = cvsjax.simulate(
        params, valve_law=args.valve_law, tol=args.tol, max_beats=args.max_beats,
        n_points=n_points, progress=True, solver=solver,
    )  # fmt: skip
    sys.stderr.write(
        f"{label}: {sol.result} after {sol.beats} beats, {sol.steps_per_beat} steps per beat, "
        f"{sol.seconds:.1f} s\n"
    )
    return sol


def cmd_simulate(args) -> int:
    import cvsjax
    from cvsjax.analysis import plotting
    from cvsjax.model.chambers import chambers_of

    params = params_from_args(args)
    sol = _simulate(params, args, args.preset)
    m = cvsjax.metrics(sol)
    out = {**m, "beats": sol.beats, "result": sol.result}
    if m.notes:
        out["notes"] = m.notes
    os.makedirs(args.out, exist_ok=True)
    atomic_write_text(os.path.join(args.out, "trace.csv"), trace_csv(sol))
    atomic_write_text(
        os.path.join(args.out, "metrics.json"), json.dumps(finite_or_none(out), indent=2) + "\n"
    )
    fig = plotting.single_pv_loop(sol, f"{args.preset} ({args.valve_law} valve law)")
    plotting.save_figure(fig, os.path.join(args.out, "pv_loop.png"))
    extra = plotting.family_figures(sol, args.out, f"{args.preset} ({args.valve_law} valve law)")
    for k in ("EDV", "ESV", "SV", "EF", "CO", "regurgitant_fraction", "P_ao_sys", "P_ao_dia"):
        print(f"{k:22s} {m[k]:10.4g} {cvsjax.METRIC_UNITS[k]}")
    written = ["trace.csv", "metrics.json", "pv_loop.png", *extra]
    if chambers_of(params).calibrated and sol.result == "converged":
        _write_targets(sol, args)
        written.append("targets.csv")
    print(f"wrote {args.out}/{', '.join(written)}")
    return 0 if sol.result == "converged" else 1


def _write_targets(sol, args):
    """Print the table of docs/model.md 11.4's targets and write it to targets.csv; the
    operating point's reference, the `healthy` preset, is simulated with the same law."""
    from cvsjax.analysis import targets

    reference = targets.reference_metrics(args.valve_law, tol=args.tol, max_beats=args.max_beats)
    rows = targets.target_table(sol, reference)
    print(targets.format_table({args.preset: rows}))
    buf = io.StringIO()
    w = csv.DictWriter(buf, targets.COLUMNS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(os.path.join(args.out, "targets.csv"), buf.getvalue())


REPRODUCE_CASES = ("healthy_heaviside", "healthy", "imi")


def cmd_reproduce(args) -> int:
    import cvsjax
    from cvsjax.analysis import paper, plotting

    sols = {}
    for case in REPRODUCE_CASES:
        sols[case] = _simulate(cvsjax.preset(case), args, case)
    mets = {case: cvsjax.metrics(s) for case, s in sols.items()}
    rows = paper.comparison_rows(mets, {c: float(s.params.period) for c, s in sols.items()})
    os.makedirs(args.out, exist_ok=True)
    out = {c: {**m, "beats": sols[c].beats, "result": sols[c].result} for c, m in mets.items()}
    atomic_write_text(
        os.path.join(args.out, "metrics.json"), json.dumps(finite_or_none(out), indent=2) + "\n"
    )
    buf = io.StringIO()
    w = csv.DictWriter(buf, ["case", "metric", "paper", "cvsjax", "unit"], lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(os.path.join(args.out, "paper_comparison.csv"), buf.getvalue())
    plotting.paper_figures(sols, args.out)
    print(paper.format_table(rows))
    print(f"wrote {args.out}/metrics.json, paper_comparison.csv, fig04.png ... fig11.png")
    return 0 if all(s.result == "converged" for s in sols.values()) else 1


def add_param_args(p):
    """`--preset`, `--params FILE.json` and `--set NAME=VALUE` (`params_from_args`)."""
    p.add_argument("--preset", required=True, help=f"one of {', '.join(PRESET_NAMES)}")
    p.add_argument("--params", help="JSON file of flat name -> value applied on the preset")
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="override a parameter or option (repeatable): --set Ks=0.06, --set atria=active",
    )


def _add_solver_args(p, default_law):
    p.add_argument(
        "--valve-law",
        choices=("exact", "smooth"),
        default=default_law,
        help=f"valve law (default {default_law})",
    )
    p.add_argument(
        "--integrator",
        choices=("rodas4", "native"),  # cvsjax.solve.solver.INTEGRATORS (not imported for --help)
        default=None,
        help="rodas4 (XLA) or native (the same Rodas4 compiled by numba: the smooth law only, "
        "~3x less to compile and ~4x faster); default: for the smooth law CVSJAX_INTEGRATOR's, "
        "else native on the CPU; rodas4 for the exact law",
    )
    p.add_argument("--tol", type=float, default=1e-6, help="steady-state tolerance (1e-6)")
    p.add_argument("--max-beats", type=int, default=300, help="beat limit (300)")
    p.add_argument("--out", required=True, help="output folder")


HELPERS = types.SimpleNamespace(
    add_param_args=add_param_args,  # --preset, --params FILE.json, --set NAME=VALUE
    params_from_args=params_from_args,  # the Parameters those give
    parse_set=parse_set,  # NAME=VALUE items -> {name: value}
    names=names,  # "a,b,c" -> ("a", "b", "c"), an error naming the option if empty
)


def _plugins():
    """The `register` functions of the command plug-ins: the entry points of
    ENTRY_POINT_GROUP by name, then each bundled plug-in they do not name, if importable."""
    import importlib
    from importlib.metadata import entry_points

    points = {ep.value: ep for ep in sorted(entry_points(group=ENTRY_POINT_GROUP),
                                            key=lambda ep: ep.name)}  # fmt: skip
    registers = [ep.load() for ep in points.values()]
    for package, value in BUNDLED_PLUGINS.items():
        if value in points:
            continue
        module, _, attr = value.partition(":")
        try:
            registers.append(getattr(importlib.import_module(module), attr))
        except ModuleNotFoundError as err:
            if err.name not in (package, module):
                raise  # the plug-in is there but broken: say so
    return registers


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cvsjax",
        description="Differentiable cardiovascular model with mitral valve dynamics "
        "(Smith 2004, Paeme 2011).",
        epilog="Compiled functions (and their traced form) are kept in JAX's persistent "
        "compilation cache, so that a second run neither traces nor compiles them again: "
        "by default in $XDG_CACHE_HOME/cvsjax/jax "
        f"(~/.cache/cvsjax/jax); set {CACHE_ENV} to another folder, or to 'off'. "
        f"{ONE_CORE_ENV}=1 runs a single-solve command on one core: its solves are faster "
        "(XLA is slower spread over several cores for this small model; results are the "
        "same), but compiling is slower, so it pays once the cache is warm. sweep and "
        "sensitivity always use every core.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "simulate",
        help="simulate one preset to periodic steady state",
        description="Simulate to steady state; write trace.csv (1 ms), "
        "metrics.json and pv_loop.png to --out; with active atria also targets.csv (the "
        "calibration targets of docs/model.md 11.4, also printed), atria.png, la_pv_loop.png "
        "and valve_areas.png (the latter also with an aperture aortic, tricuspid or pulmonary "
        "valve).",
    )
    add_param_args(p)
    _add_solver_args(p, "smooth")
    p.set_defaults(func=cmd_simulate)
    r = sub.add_parser(
        "reproduce",
        help="reproduce Paeme 2011: figures 4-11 and the paper table",
        description="Run healthy_heaviside, healthy and imi; write metrics.json, "
        "paper_comparison.csv and fig04.png ... fig11.png to --out.",
    )
    _add_solver_args(r, "exact")
    r.set_defaults(func=cmd_reproduce)
    for register in _plugins():
        register(sub, HELPERS)
    return parser


def main(argv=None, *, pin: bool = False) -> int:
    """Run a command (`argv`, default the process's arguments) and return its exit status.
    `pin`: with `CVSJAX_ONE_CORE=1`, run a single-solve command on one core
    (`cvsjax.pin_to_one_core`); the `cvsjax` program passes it, a caller in Python (a
    notebook, a test) keeps its process as it is unless it asks."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = argv
    one_core = getattr(args, "one_core", True)
    if pin and one_core and os.environ.get(ONE_CORE_ENV, "0").strip() == "1":
        pin_to_one_core()  # before JAX starts: one solve is faster on one core
    try:
        return args.func(args)
    except (ValueError, OSError, RuntimeError, ImportError) as err:
        print(f"cvsjax {args.command}: error: {err}", file=sys.stderr)
        return 2


def program() -> int:
    """The `cvsjax` program (and `python -m cvsjax.cli`): `main` with `pin=True`."""
    return main(pin=True)


__all__ = [
    "ENTRY_POINT_GROUP", "BUNDLED_PLUGINS", "PRESET_NAMES", "OPTION_NAMES", "parse_set",
    "names", "params_from_args", "trace_csv", "cmd_simulate", "REPRODUCE_CASES",
    "cmd_reproduce", "add_param_args", "HELPERS", "build_parser", "main", "program",
]  # fmt: skip


if __name__ == "__main__":
    sys.exit(program())
