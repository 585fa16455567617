"""The `cvsjax` command line: simulate, reproduce, synth, fit, sweep, sensitivity,
identifiability."""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys

from ._io import atomic_write_text


def _parse_set(items) -> dict:
    values = {}
    for item in items or []:
        name, sep, raw = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE")
        try:
            values[name.strip()] = float(raw)
        except ValueError:
            raise ValueError(f"--set {item!r}: value {raw!r} is not a number") from None
    return values


def _names(text, what):
    """A comma-separated option value as a tuple of names (`what` names the option)."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise ValueError(f"--{what} {text!r}: expected comma-separated names")
    return names


def _params_from_args(args):
    import cvsjax

    params = cvsjax.preset(args.preset)
    if args.params:
        params = cvsjax.load_json(args.params, base=params)
    return cvsjax.with_values(params, **_parse_set(args.set))


def _json_ready(obj):
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def trace_csv(sol) -> str:
    """The last beat as CSV: `t [s]` then every signal with its unit in brackets."""
    from .model import SIGNAL_NAMES, SIGNAL_UNITS

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["t [s]"] + [f"{n} [{SIGNAL_UNITS[n]}]" for n in SIGNAL_NAMES])
    for i, t in enumerate(sol.t):
        w.writerow([f"{t:.6f}"] + [f"{sol.traces[n][i]:.10g}" for n in SIGNAL_NAMES])
    return buf.getvalue()


def _simulate(params, args, label):
    import cvsjax

    sys.stderr.write(f"{label}: simulating to steady state ({args.valve_law} law)\n")
    n_points = int(round(float(params.period) / 1e-3)) + 1  # 1 ms samples
    sol = cvsjax.simulate(
        params, valve_law=args.valve_law, tol=args.tol, max_beats=args.max_beats,
        n_points=n_points, progress=True,
    )  # fmt: skip
    sys.stderr.write(
        f"{label}: {sol.result} after {sol.beats} beats, {sol.steps_per_beat} steps per beat, "
        f"{sol.seconds:.1f} s\n"
    )
    return sol


def cmd_simulate(args) -> int:
    import cvsjax
    from cvsjax import plotting

    params = _params_from_args(args)
    sol = _simulate(params, args, args.preset)
    m = cvsjax.metrics(sol)
    out = {**m, "beats": sol.beats, "result": sol.result}
    os.makedirs(args.out, exist_ok=True)
    atomic_write_text(os.path.join(args.out, "trace.csv"), trace_csv(sol))
    atomic_write_text(
        os.path.join(args.out, "metrics.json"), json.dumps(_json_ready(out), indent=2) + "\n"
    )
    fig = plotting.single_pv_loop(sol, f"{args.preset} ({args.valve_law} valve law)")
    plotting.save_figure(fig, os.path.join(args.out, "pv_loop.png"))
    for k in ("EDV", "ESV", "SV", "EF", "CO", "regurgitant_fraction", "P_ao_sys", "P_ao_dia"):
        print(f"{k:22s} {m[k]:10.4g} {cvsjax.METRIC_UNITS[k]}")
    print(f"wrote {args.out}/trace.csv, metrics.json, pv_loop.png")
    return 0 if sol.result == "converged" else 1


REPRODUCE_CASES = ("healthy_heaviside", "healthy", "imi")


def cmd_reproduce(args) -> int:
    import cvsjax
    from cvsjax import paper, plotting

    sols = {}
    for case in REPRODUCE_CASES:
        sols[case] = _simulate(cvsjax.preset(case), args, case)
    mets = {case: cvsjax.metrics(s) for case, s in sols.items()}
    rows = paper.comparison_rows(mets, {c: float(s.params.period) for c, s in sols.items()})
    os.makedirs(args.out, exist_ok=True)
    out = {c: {**m, "beats": sols[c].beats, "result": sols[c].result} for c, m in mets.items()}
    atomic_write_text(
        os.path.join(args.out, "metrics.json"), json.dumps(_json_ready(out), indent=2) + "\n"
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


def cmd_synth(args) -> int:
    from identification.synth import write_synthetic

    params = _params_from_args(args)
    signals = _names(args.signals, "signals")
    how = "cvsjax synth " + " ".join(sys.argv[2:]) if args.how is None else args.how
    paths = write_synthetic(
        args.out, params, how=how, signals=signals, noise=args.noise, rate=args.rate,
        beats=args.beats, seed=args.seed,
    )  # fmt: skip
    print(f"wrote {paths['data']}, {paths['sidecar']} (noise, HR), {paths['truth']}")
    return 0


FIT_CHECKPOINT = "fit_checkpoint.npz"


def cmd_fit(args) -> int:
    from cvsjax.data import load_csv, split_beats
    from identification.fit import fit, plot_fit

    data = load_csv(args.data)
    if args.average_beats:
        data = split_beats(data, average=True)
        sys.stderr.write(f"averaged the beats of {args.data} into one ({data.n} samples)\n")
    params = _params_from_args(args)
    names = list(_names(args.fit, "fit"))
    sys.stderr.write(f"fitting {', '.join(names)} to {', '.join(data.names)} of {args.data}\n")
    checkpoint = os.path.join(args.out, FIT_CHECKPOINT) if args.solver == "lm" else None
    if args.resume and (checkpoint is None or not os.path.exists(checkpoint)):
        raise ValueError(f"--resume: no checkpoint {checkpoint} to resume (it is kept only "
                         "while an lm fit runs)")  # fmt: skip
    result = fit(
        data, params, names, start=_parse_set(args.start), solver=args.solver,
        starts=args.starts, max_iter=args.max_iter, seed=args.seed, checkpoint=checkpoint,
        resume=args.resume,
    )  # fmt: skip
    os.makedirs(args.out, exist_ok=True)
    result.save_json(os.path.join(args.out, "fit.json"))
    plot_fit(result, os.path.join(args.out, "fit.png"))
    print(result.summary())
    print(f"wrote {args.out}/fit.json, fit.png")
    return 0 if result.converged else 1


def cmd_sweep(args) -> int:
    from identification.cohort import STATUSES, run_sweep

    cohort = run_sweep(args.config, args.out, resume=args.resume)
    counts = ", ".join(f"{s} {int((cohort['status'] == s).sum())}" for s in STATUSES)
    print(f"{len(cohort)} members: {counts}")
    print(f"wrote {args.out}/cohort.csv, cohort.png")
    return 0


def cmd_sensitivity(args) -> int:
    from identification import sensitivity

    params = _params_from_args(args)
    written = sensitivity.run(
        params, _names(args.params_list, "params"), _names(args.metrics, "metrics"),
        args.method, args.out, n=args.n, spread=args.spread, seed=args.seed,
    )  # fmt: skip
    with open(written["table"]) as f:
        print(f.read().rstrip())
    print("wrote " + ", ".join(written.values()))
    return 0


def cmd_identifiability(args) -> int:
    from identification import identifiability

    params = _params_from_args(args)
    names, signals = _names(args.params_list, "params"), _names(args.signals, "signals")
    scalars = _names(args.scalars, "scalars") if args.scalars else ()
    sys.stderr.write(f"identifiability of {', '.join(names)} from {', '.join(signals + scalars)}"
                     " (one Jacobian through the steady state; the first compiles)\n")  # fmt: skip
    result = identifiability.analyse(
        params, names, signals, scalars=scalars, noise=args.noise, rate=args.rate
    )
    paths = identifiability.write(result, args.out)
    print(result.summary())
    print("wrote " + ", ".join(paths.values()))
    return 0


def _add_param_args(p, file_option="--params"):
    from .parameters import PRESETS

    p.add_argument("--preset", required=True, help=f"one of {', '.join(PRESETS)}")
    p.add_argument(
        file_option, dest="params", help="JSON file of flat name -> value applied on the preset"
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="override one parameter (repeatable), e.g. --set Ks=0.06",
    )


def _add_names_arg(p, what):
    """`--params` as a comma-separated list (`args.params_list`), the JSON file then being
    `--param-file`."""
    p.add_argument("--params", dest="params_list", required=True,
                   help=f"comma-separated {what}, e.g. Ks,omega,D,Amax,dc,Ees_lvf")  # fmt: skip


def _add_solver_args(p, default_law):
    p.add_argument(
        "--valve-law",
        choices=("exact", "smooth"),
        default=default_law,
        help=f"valve law (default {default_law})",
    )
    p.add_argument("--tol", type=float, default=1e-6, help="steady-state tolerance (1e-6)")
    p.add_argument("--max-beats", type=int, default=300, help="beat limit (300)")
    p.add_argument("--out", required=True, help="output folder")


def build_parser() -> argparse.ArgumentParser:
    from identification.synth import DEFAULT_SIGNALS

    parser = argparse.ArgumentParser(
        prog="cvsjax",
        description="Differentiable cardiovascular model with mitral valve dynamics "
        "(Smith 2004, Paeme 2011).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser(
        "simulate",
        help="simulate one preset to periodic steady state",
        description="Simulate to steady state; write trace.csv (1 ms), "
        "metrics.json and pv_loop.png to --out.",
    )
    _add_param_args(p)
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
    s = sub.add_parser(
        "synth",
        help="write a synthetic patient: data CSV, sidecar and true parameters",
        description="Sample the steady-state beat (smooth law) of a preset with --set "
        "changes; write OUT.csv, OUT.json (noise std, HR) and OUT.truth.json.",
    )
    _add_param_args(s)
    s.add_argument("--signals", default=",".join(DEFAULT_SIGNALS), help="comma-separated signals")
    s.add_argument("--noise", type=float, default=0.0, help="noise std / signal range (0)")
    s.add_argument("--rate", type=float, default=500.0, help="sampling rate [Hz] (500)")
    s.add_argument("--beats", type=int, default=1, help="beats to write (1)")
    s.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    s.add_argument("--how", help=argparse.SUPPRESS)
    s.add_argument("--out", required=True, help="output CSV file")
    s.set_defaults(func=cmd_synth)
    f = sub.add_parser(
        "fit",
        help="fit parameters to a data CSV",
        description="Fit the named parameters to the curves of DATA.csv through the "
        "periodic steady state; write fit.json and fit.png to --out.",
    )
    f.add_argument("data", help="data CSV (see data/README.md for the format)")
    _add_param_args(f)
    f.add_argument("--fit", required=True, help="comma-separated parameters, e.g. Ks,omega,dc")
    f.add_argument("--start", action="append", metavar="NAME=VALUE", help="start value")
    f.add_argument("--solver", choices=("lm", "optimistix", "adam", "lbfgs"), default="lm")
    f.add_argument("--starts", type=int, default=1, help="starting points fitted at once (1)")
    f.add_argument("--max-iter", type=int, default=60, help="solver iterations (60)")
    f.add_argument("--seed", type=int, default=0, help="seed of the extra starts (0)")
    f.add_argument(
        "--average-beats",
        action="store_true",
        help="average the data's beats (HR from the sidecar or estimated) into one before "
        "fitting (default: fit all beats together)",
    )
    f.add_argument("--out", required=True, help="output folder")
    f.add_argument(
        "--resume",
        action="store_true",
        help=f"go on from OUT/{FIT_CHECKPOINT}, the state a killed lm fit saved after its last "
        "iteration (the same command otherwise)",
    )
    f.set_defaults(func=cmd_fit)
    w = sub.add_parser(
        "sweep",
        help="simulate a virtual cohort described by a TOML config",
        description="Sample parameter sets from CONFIG.toml, simulate each to steady state "
        "(vmapped, chunked, sharded over all devices); write cohort.csv and cohort.png to "
        "--out, checkpointing each chunk.",
    )
    w.add_argument("config", help="sweep config (TOML; see the README)")
    w.add_argument("--out", required=True, help="output folder")
    w.add_argument("--resume", action="store_true", help="continue a killed run in --out")
    w.set_defaults(func=cmd_sweep)
    e = sub.add_parser(
        "sensitivity",
        help="local, Sobol' or Morris sensitivities of metrics to parameters",
        description="local: d log(metric) / d log(parameter) at the preset (forward mode "
        "through the steady state) and waveform sensitivities; sobol / morris: global "
        "indices over +-SPREAD of each value, a vmapped cohort of design points. Writes "
        "sensitivity.csv and sensitivity.png (and waveforms.* or cohort.csv) to --out.",
    )
    _add_param_args(e, file_option="--param-file")
    _add_names_arg(e, "parameters")
    e.add_argument(
        "--metrics",
        default="ESV,SV,EF,regurgitant_fraction",
        help="comma-separated metrics (default ESV,SV,EF,regurgitant_fraction)",
    )
    e.add_argument("--method", choices=("local", "sobol", "morris"), default="local")
    e.add_argument(
        "--n",
        type=int,
        default=64,
        help="sobol: base rows (n (d + 2) runs); morris: trajectories (64)",
    )
    e.add_argument("--spread", type=float, default=0.3, help="global ranges +-spread (0.3)")
    e.add_argument("--seed", type=int, default=0, help="design seed (0)")
    e.add_argument("--out", required=True, help="output folder")
    e.set_defaults(func=cmd_sensitivity)
    i = sub.add_parser(
        "identifiability",
        help="which parameters a set of measured signals can identify (Fisher information)",
        description="Fisher information of the weighted residuals of noise-free synthetic "
        "curves at the preset (sigma = NOISE x each signal's range): rank, condition number, "
        "correlations and a verdict per parameter; writes identifiability.json and "
        "identifiability.png to --out.",
    )
    _add_param_args(i, file_option="--param-file")
    i.add_argument("--signals", required=True, help="measured signals, e.g. P_lv,P_ao,Q_mt")
    _add_names_arg(i, "parameters to identify")
    i.add_argument("--scalars", help="scalar observations too, e.g. ESV,SV")
    i.add_argument("--noise", type=float, default=0.02, help="noise std / signal range (0.02)")
    i.add_argument("--rate", type=float, default=500.0, help="sampling rate [Hz] (500)")
    i.add_argument("--out", required=True, help="output folder")
    i.set_defaults(func=cmd_identifiability)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError, RuntimeError) as err:
        print(f"cvsjax {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
