"""identification's commands of the `cvsjax` command line: synth, fit, sweep, sensitivity,
identifiability.

`register(subparsers, helpers)` is the `cvsjax.commands` entry point (see cvsjax.cli):
it adds the five subcommands. Like the core's, it imports nothing heavy: each command
imports the modules it runs when it runs.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys

FIT_CHECKPOINT = "fit_checkpoint.npz"


def cmd_synth(args, h) -> int:
    from identification.synth import DEFAULT_SIGNALS, write_synthetic

    params = h.params_from_args(args)
    signals = DEFAULT_SIGNALS if args.signals is None else h.names(args.signals, "signals")
    how = "cvsjax " + " ".join(args.argv) if args.how is None else args.how
    paths = write_synthetic(
        args.out, params, how=how, signals=signals, noise=args.noise, rate=args.rate,
        beats=args.beats, seed=args.seed,
    )  # fmt: skip
    print(f"wrote {paths['data']}, {paths['sidecar']} (noise, HR), {paths['truth']}")
    return 0


def cmd_fit(args, h) -> int:
    from cvsjax.data import load_csv, split_beats
    from identification.fit import fit, plot_fit

    data = load_csv(args.data)
    if args.average_beats:
        data = split_beats(data, average=True)
        sys.stderr.write(f"averaged the beats of {args.data} into one ({data.n} samples)\n")
    params = h.params_from_args(args)
    names = list(h.names(args.fit, "fit"))
    sys.stderr.write(f"fitting {', '.join(names)} to {', '.join(data.names)} of {args.data}\n")
    checkpoint = os.path.join(args.out, FIT_CHECKPOINT) if args.optimizer == "lm" else None
    if args.resume and (checkpoint is None or not os.path.exists(checkpoint)):
        raise ValueError(f"--resume: no checkpoint {checkpoint} to resume (it is kept only "
                         "while an lm fit runs)")  # fmt: skip
    result = fit(
        data, params, names, start=h.parse_set(args.start), optimizer=args.optimizer,
        starts=args.starts, max_iter=args.max_iter, seed=args.seed, checkpoint=checkpoint,
        resume=args.resume,
    )  # fmt: skip
    os.makedirs(args.out, exist_ok=True)
    result.save_json(os.path.join(args.out, "fit.json"))
    plot_fit(result, os.path.join(args.out, "fit.png"))
    print(result.summary())
    print(f"wrote {args.out}/fit.json, fit.png")
    return 0 if result.converged else 1


def cmd_sweep(args, h) -> int:
    from identification.cohort import STATUSES, run_sweep

    cohort = run_sweep(args.config, args.out, resume=args.resume)
    counts = ", ".join(f"{s} {int((cohort['status'] == s).sum())}" for s in STATUSES)
    print(f"{len(cohort)} members: {counts}")
    print(f"wrote {args.out}/cohort.csv, cohort.png")
    return 0


def cmd_sensitivity(args, h) -> int:
    from identification import sensitivity

    params = h.params_from_args(args)
    written = sensitivity.run(
        params, h.names(args.names, "names"), h.names(args.metrics, "metrics"),
        args.method, args.out, n=args.n, spread=args.spread, seed=args.seed,
    )  # fmt: skip
    with open(written["table"]) as f:
        print(f.read().rstrip())
    print("wrote " + ", ".join(written.values()))
    return 0


def cmd_identifiability(args, h) -> int:
    from identification import identifiability

    params = h.params_from_args(args)
    names, signals = h.names(args.names, "names"), h.names(args.signals, "signals")
    scalars = h.names(args.scalars, "scalars") if args.scalars else ()
    sys.stderr.write(f"identifiability of {', '.join(names)} from {', '.join(signals + scalars)}"
                     " (one Jacobian through the steady state; the first compiles)\n")  # fmt: skip
    result = identifiability.analyse(
        params, names, signals, scalars=scalars, noise=args.noise, rate=args.rate
    )
    paths = identifiability.write(result, args.out)
    print(result.summary())
    print("wrote " + ", ".join(paths.values()))
    return 0


def _add_names_arg(p, what):
    """`--names`: the comma-separated parameters a command studies (`args.names`)."""
    p.add_argument("--names", required=True,
                   help=f"comma-separated {what}, e.g. Ks,omega,D,Amax,dc,Ees_lvf")  # fmt: skip


def register(sub, helpers) -> None:
    """Add synth, fit, sweep, sensitivity and identifiability to the `cvsjax` subparsers
    `sub`; `helpers` is cvsjax.cli.HELPERS (the shared --preset/--params/--set handling)."""

    def command(func):
        return functools.partial(func, h=helpers)

    s = sub.add_parser(
        "synth",
        help="write a synthetic patient: data CSV, sidecar and true parameters",
        description="Sample the steady-state beat (smooth law) of a preset with --set "
        "changes; write OUT.csv, OUT.json (noise std, HR) and OUT.truth.json.",
    )
    helpers.add_param_args(s)
    s.add_argument("--signals", help="comma-separated signals")  # default DEFAULT_SIGNALS
    s.add_argument("--noise", type=float, default=0.0, help="noise std / signal range (0)")
    s.add_argument("--rate", type=float, default=500.0, help="sampling rate [Hz] (500)")
    s.add_argument("--beats", type=int, default=1, help="beats to write (1)")
    s.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    s.add_argument("--how", help=argparse.SUPPRESS)
    s.add_argument("--out", required=True, help="output CSV file")
    s.set_defaults(func=command(cmd_synth))
    f = sub.add_parser(
        "fit",
        help="fit parameters to a data CSV",
        description="Fit the named parameters to the curves of DATA.csv through the "
        "periodic steady state; write fit.json and fit.png to --out.",
    )
    f.add_argument("data", help="data CSV (see data/README.md for the format)")
    helpers.add_param_args(f)
    f.add_argument("--fit", required=True, help="comma-separated parameters, e.g. Ks,omega,dc")
    f.add_argument("--start", action="append", metavar="NAME=VALUE", help="start value")
    f.add_argument("--optimizer", choices=("lm", "optimistix", "adam", "lbfgs"), default="lm",
                   help="lm (default), optimistix, adam or lbfgs")  # fmt: skip
    f.add_argument("--starts", type=int, default=1, help="starting points fitted at once (1)")
    f.add_argument("--max-iter", type=int, default=60, help="optimizer iterations (60)")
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
    f.set_defaults(func=command(cmd_fit))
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
    w.set_defaults(func=command(cmd_sweep))
    e = sub.add_parser(
        "sensitivity",
        help="local, Sobol' or Morris sensitivities of metrics to parameters",
        description="local: d log(metric) / d log(parameter) at the preset (forward mode "
        "through the steady state) and waveform sensitivities; sobol / morris: global "
        "indices over +-SPREAD of each value, a vmapped cohort of design points. Writes "
        "sensitivity.csv and sensitivity.png (and waveforms.* or cohort.csv) to --out.",
    )
    helpers.add_param_args(e)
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
    e.set_defaults(func=command(cmd_sensitivity))
    i = sub.add_parser(
        "identifiability",
        help="which parameters a set of measured signals can identify (Fisher information)",
        description="Fisher information of the weighted residuals of noise-free synthetic "
        "curves at the preset (sigma = NOISE x each signal's range): rank, condition number, "
        "correlations and a verdict per parameter; writes identifiability.json and "
        "identifiability.png to --out.",
    )
    helpers.add_param_args(i)
    i.add_argument("--signals", required=True, help="measured signals, e.g. P_lv,P_ao,Q_mt")
    _add_names_arg(i, "parameters to identify")
    i.add_argument("--scalars", help="scalar observations too, e.g. ESV,SV")
    i.add_argument("--noise", type=float, default=0.02, help="noise std / signal range (0.02)")
    i.add_argument("--rate", type=float, default=500.0, help="sampling rate [Hz] (500)")
    i.add_argument("--out", required=True, help="output folder")
    i.set_defaults(func=command(cmd_identifiability))
