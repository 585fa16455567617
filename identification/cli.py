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
BEAT_MODES = ("auto", "chain", "record", "ensemble", "each")
"""--beats' choices: `cvsjax.io.patient.BEAT_MODES`, spelled out so that the command line
imports nothing heavy (a test ties the two)."""


def cmd_synth(args, h) -> int:
    from identification.studies.synthetic import DEFAULT_SIGNALS, write_synthetic

    params = h.params_from_args(args)
    how = "cvsjax " + " ".join(args.argv) if args.how is None else args.how
    if args.source:
        return _synth_patient(args, h, params, how)
    signals = DEFAULT_SIGNALS if args.signals is None else h.names(args.signals, "signals")
    paths = write_synthetic(
        args.out, params, how=how, signals=signals, noise=args.noise, rate=args.rate,
        beats=args.beats, seed=args.seed,
    )  # fmt: skip
    print(f"wrote {paths['data']}, {paths['sidecar']} (noise, HR), {paths['truth']}")
    return 0


def _synth_patient(args, h, params, how) -> int:
    from cvsjax.solve.solver import Rodas4
    from identification.studies.synthetic import parse_source, write_synthetic_patient

    sources = [parse_source(text) for text in args.source]
    paths = write_synthetic_patient(
        args.out, params, sources, duration=args.duration, variability=args.hrv,
        ectopic=args.ectopic or (), noise=args.noise, drift=h.parse_set(args.drift),
        offset=h.parse_set(args.offset), beats=args.fit_beats, seed=args.seed, how=how,
        chained=not args.steady_beats, valve_law=args.valve_law,
        solver=None if args.rtol is None else Rodas4(rtol=args.rtol, atol=args.rtol),
    )  # fmt: skip
    print(f"wrote {paths['manifest']}, {', '.join(paths['data'])}, {paths['truth']}")
    return 0


def _load_patient(args, h):
    """The data of `cvsjax fit`: a Dataset (--average-beats) or a Patient, with the
    --baseline choices applied to the sources holding those signals."""
    import dataclasses

    from cvsjax.io.data import load_csv, split_beats
    from cvsjax.io.patient import load_patient, patient_from_files

    if args.average_beats:
        if len(args.data) != 1:
            raise ValueError("--average-beats: give one CSV (a record on one time axis)")
        data = split_beats(load_csv(args.data[0]), average=True)
        sys.stderr.write(f"averaged the beats of {args.data[0]} into one ({data.n} samples)\n")
        return data
    patient = load_patient(args.data[0]) if len(args.data) == 1 else patient_from_files(args.data)
    chosen = {}
    for item in args.baseline or []:
        name, sep, kind = item.partition("=")
        if not sep or kind not in ("offset", "drift"):
            raise ValueError(f"--baseline {item!r}: expected SIGNAL=offset or SIGNAL=drift")
        chosen[name] = kind
    for name in chosen:
        if name not in patient.signal_names:
            raise ValueError(f"--baseline {name}: not a signal of the data "
                             f"({', '.join(patient.signal_names)})")  # fmt: skip
    sources = tuple(
        dataclasses.replace(src, baseline={**src.baseline, **{
            n: k for n, k in chosen.items() if n in src.data.names}})
        for src in patient.sources
    )  # fmt: skip
    return dataclasses.replace(patient, sources=sources)


def _rate_from(args) -> str:
    """How the command line gave the parameters' HR: --set, --params or the preset."""
    if any(item.partition("=")[0].strip() == "HR" for item in args.set or []):
        return "--set HR"
    return f"--params {args.params} or the preset {args.preset}" if args.params \
        else f"the preset {args.preset}"  # fmt: skip


def cmd_fit(args, h) -> int:
    from identification.fitting.fit import fit, plot_fit

    data = _load_patient(args, h)
    params = h.params_from_args(args)
    names = list(h.names(args.fit, "fit"))
    signals = getattr(data, "signal_names", None) or data.names
    sys.stderr.write(f"fitting {', '.join(names)} to {', '.join(signals)} of "
                     f"{', '.join(args.data)}\n")  # fmt: skip
    checkpoint = os.path.join(args.out, FIT_CHECKPOINT) if args.optimizer == "lm" else None
    if args.resume and (checkpoint is None or not os.path.exists(checkpoint)):
        raise ValueError(f"--resume: no checkpoint {checkpoint} to resume (it is kept only "
                         "while an lm fit runs)")  # fmt: skip
    result = fit(
        data, params, names, start=h.parse_set(args.start), optimizer=args.optimizer,
        starts=args.starts, max_iter=args.max_iter, seed=args.seed, checkpoint=checkpoint,
        resume=args.resume, beats=args.beats, rate_from=_rate_from(args),
    )  # fmt: skip
    os.makedirs(args.out, exist_ok=True)
    result.save_json(os.path.join(args.out, "fit.json"))
    plot_fit(result, os.path.join(args.out, "fit.png"))
    print(result.summary())
    print(f"wrote {args.out}/fit.json, fit.png")
    return 0 if result.converged else 1


def cmd_posterior(args, h) -> int:
    from identification.bayes.posterior import CHECKPOINT, checkpoint_files, load_priors, posterior

    data = _load_patient(args, h)
    params = h.params_from_args(args)
    names = list(h.names(args.fit, "fit"))
    priors, noise = load_priors(args.priors) if args.priors else ({}, {})
    if args.noise_unknown:
        signals = getattr(data, "signal_names", None) or data.names
        noise = {**dict.fromkeys(h.names(args.noise_unknown, "noise-unknown")), **noise}
        for s in noise:
            if s not in signals:
                raise ValueError(f"--noise-unknown {s}: not a signal of the data "
                                 f"({', '.join(signals)})")  # fmt: skip
    where = f"posterior: {args.priors}" if args.priors else "posterior"
    if args.along:
        return _posterior_along(args, h, data, params, names, priors, noise, where)
    checkpoint = os.path.join(args.out, CHECKPOINT)
    if args.resume and not os.path.exists(checkpoint):
        raise ValueError(f"--resume: no checkpoint {checkpoint} to resume")
    result = posterior(
        data, params, names, priors=priors, noise=noise, chains=args.chains, draws=args.draws,
        warmup=args.warmup, seed=args.seed, checkpoint=checkpoint, resume=args.resume,
        beats=args.beats, where=where,
    )  # fmt: skip
    written = result.save(args.out)
    for path in checkpoint_files(checkpoint):  # the outputs hold everything now
        if os.path.exists(path):
            os.remove(path)
    print(result.summary_text())
    print("wrote " + ", ".join(os.path.basename(p) for p in written.values()) + f" to {args.out}")
    return 0


def _posterior_along(args, h, data, params, names, priors, noise, where) -> int:
    """`cvsjax posterior --along NAMES`: the fit, then the posterior along each name."""
    from identification.bayes.along_axis import along, write
    from identification.bayes.posterior import read_draws, start
    from identification.bayes.posterior_plots import DEPARTS

    wanted = list(h.names(args.along, "along"))
    for n in wanted:  # before the fit, not after it
        if n not in names and not n.startswith("shift"):
            raise ValueError(f"--along {n}: not fitted ({', '.join(names)}, shift)")
    model, _, z, y, cov = start(data, params, names, priors=priors, noise=noise,
                                beats=args.beats, where=where)  # fmt: skip
    earlier = os.path.join(args.out, "posterior.nc")  # NUTS draws of this posterior, if any
    draws = read_draws(earlier, model.labels) if os.path.exists(earlier) else None
    for n in wanted:
        result = along(model, n, z, y, cov, where=f"--along {n}")
        paths = write(result, args.out, draws=draws)
        print(f"{result.summary(DEPARTS)} ({result.seconds:.0f} s)")
        print("wrote " + ", ".join(os.path.basename(p) for p in paths.values()) + f" to {args.out}")
    return 0


def cmd_sweep(args, h) -> int:
    import jax

    from identification.studies.cohort import STATUSES, run_sweep

    cohort = run_sweep(args.config, args.out, resume=args.resume)
    if jax.process_index() != 0:  # several processes: process 0 wrote the files
        return 0
    counts = ", ".join(f"{s} {int((cohort['status'] == s).sum())}" for s in STATUSES)
    print(f"{len(cohort)} members: {counts}")
    print(f"wrote {args.out}/cohort.csv, cohort.png")
    return 0


def cmd_sensitivity(args, h) -> int:
    from identification.studies import sensitivity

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
    from identification.studies import identifiability

    params = h.params_from_args(args)
    names, signals = h.names(args.names, "names"), h.names(args.signals, "signals")
    scalars = h.names(args.scalars, "scalars") if args.scalars else ()
    sys.stderr.write(f"identifiability of {', '.join(names)} from {', '.join(signals + scalars)}"
                     " (one Jacobian through the steady state; the first compiles)\n")  # fmt: skip
    result = identifiability.analyse(
        params, names, signals, scalars=scalars, noise=args.noise, rate=args.rate,
        without_a_wave=args.without_a_wave,
    )  # fmt: skip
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
    s.add_argument(
        "--source", action="append", metavar="NAME:SIG@RATE,...",
        help="a measured patient instead of one CSV: one device per --source, e.g. "
        "catheter:P_lv@250,P_ao,ECG or echo:v_mt@150,ECG,A_mt@30:clock=-104.5:window=1.3-11; "
        "--out is then a folder (patient.toml, one CSV per device, truth.json)",
    )  # fmt: skip
    s.add_argument("--duration", type=float, default=12.0, help="recording [s] (12; --source)")
    s.add_argument("--hrv", type=float, default=0.04,
                   help="beat-to-beat RR std / mean RR (0.04; --source)")  # fmt: skip
    s.add_argument("--ectopic", type=int, action="append", metavar="K",
                   help="a premature beat as beat K of the recording (--source)")  # fmt: skip
    s.add_argument("--drift", action="append", metavar="SIGNAL=RATE",
                   help="transducer drift [unit/s] of a signal (--source)")  # fmt: skip
    s.add_argument("--offset", action="append", metavar="SIGNAL=VALUE",
                   help="transducer zero offset [unit] of a signal (--source)")  # fmt: skip
    s.add_argument("--fit-beats", choices=BEAT_MODES, default="auto",
                   help="the manifest's beats mode (auto; --source)")  # fmt: skip
    s.add_argument("--steady-beats", action="store_true",
                   help="each beat the periodic steady state of its own RR interval, instead of "
                   "the beats chained as a heart beats them (--source)")  # fmt: skip
    s.add_argument("--valve-law", choices=("smooth", "exact"), default="smooth",
                   help="the valve law the curves are made with (smooth; --source)")  # fmt: skip
    s.add_argument("--rtol", type=float,
                   help="the integrator's rtol = atol (default the law's; --source)")  # fmt: skip
    s.add_argument("--out", required=True, help="output CSV file (a folder with --source)")
    s.set_defaults(func=command(cmd_synth))
    f = sub.add_parser(
        "fit",
        help="fit parameters to a data CSV",
        description="Fit the named parameters to the curves of DATA.csv through the "
        "periodic steady state; write fit.json and fit.png to --out.",
    )
    f.add_argument("data", nargs="+",
                   help="a data CSV, a patient manifest (patient.toml), a WFDB record (.hea), "
                   "or several CSV/WFDB files, one device each (data/README.md)")  # fmt: skip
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
    f.add_argument("--beats", choices=BEAT_MODES,
                   help="chain: the beats one after another as the heart beat them, each from "
                   "where the last ended; record: the data's time axis at one heart rate; "
                   "ensemble (an approximation): the accepted beats pooled at their mean heart "
                   "rate; each (an approximation): every accepted beat as the steady state of "
                   "its own RR interval; auto (default, or the manifest's): record for one CSV "
                   "with a stated HR, else chain")  # fmt: skip
    f.add_argument("--baseline", action="append", metavar="SIGNAL=offset|drift",
                   help="fit an additive baseline of a signal: a constant offset, or offset "
                   "and linear drift (transducer zero)")  # fmt: skip
    f.add_argument("--out", required=True, help="output folder")
    f.add_argument(
        "--resume",
        action="store_true",
        help=f"go on from OUT/{FIT_CHECKPOINT}, the state a killed lm fit saved after its last "
        "iteration (the same command otherwise)",
    )
    f.set_defaults(func=command(cmd_fit))
    p = sub.add_parser(
        "posterior",
        help="posterior of fitted parameters by NUTS (trace, pair and predictive figures)",
        description="Fit the named parameters to DATA (as cvsjax fit), then sample their "
        "posterior with NUTS from the fit's optimum; write posterior.nc (ArviZ), "
        "posterior.csv (mean, sd, 94 % HDI, MCSE, ESS, R-hat), posterior.json, trace.png, "
        "pair.png and predictive.png to --out, checkpointing every 10 draws. With --along, "
        "the posterior along each named parameter instead, without sampling.",
    )
    p.add_argument("data", nargs="+", help="as for cvsjax fit")
    helpers.add_param_args(p)
    p.add_argument("--fit", required=True, help="comma-separated parameters, e.g. Ks,omega,dc")
    p.add_argument(
        "--priors",
        help="TOML file: [priors] NAME = { dist = ..., ... } and "
        "[noise] SIGNAL = { ... } (docs/posterior.md); default weakly informative",
    )
    p.add_argument("--noise-unknown", metavar="SIGNALS",
                   help="comma-separated signals whose noise std is sampled (default: the "
                   "sidecar's sigma is taken as known)")  # fmt: skip
    p.add_argument("--chains", type=int, default=4, help="chains, run vmapped (4)")
    p.add_argument("--draws", type=int, default=300, help="draws kept per chain (300)")
    p.add_argument("--warmup", type=int, default=100, help="adaptation draws per chain (100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the starts and chains (0)")
    p.add_argument("--beats", choices=BEAT_MODES,
                   help="as for cvsjax fit")  # fmt: skip
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--along", metavar="NAMES",
                   help="instead of sampling: the posterior along each named parameter, "
                   "the others at their conditional modes (along_NAME.png, along_NAME.csv; "
                   "minutes, where NUTS on a thin ridge takes hours); the draws of an "
                   "OUT/posterior.nc of the same posterior are drawn over it")  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="go on from OUT/posterior_checkpoint.npz after a kill (the same "
                   "command otherwise): the same draws as a run never stopped")  # fmt: skip
    # one_core=False: CVSJAX_ONE_CORE=1 would leave XLA one thread (identification.bayes.nuts)
    p.set_defaults(func=command(cmd_posterior), average_beats=False, baseline=None, one_core=False)
    w = sub.add_parser(
        "sweep",
        help="simulate a virtual cohort described by a TOML config",
        description="Sample parameter sets from CONFIG.toml, simulate each to steady state "
        "(vmapped, chunked, sharded over all devices); write cohort.csv and cohort.png to "
        "--out, checkpointing each chunk.",
    )
    w.add_argument("config", help="sweep config (TOML; docs/studies.md)")
    w.add_argument("--out", required=True, help="output folder")
    w.add_argument("--resume", action="store_true", help="continue a killed run in --out")
    w.set_defaults(func=command(cmd_sweep), one_core=False)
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
    e.set_defaults(func=command(cmd_sensitivity), one_core=False)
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
    i.add_argument("--without-a-wave", action="store_true",
                   help="leave out Q_mt's (v_mt's) samples in atrial systole: the A wave "
                   "not measured (a preset with active atria)")  # fmt: skip
    i.add_argument("--out", required=True, help="output folder")
    i.set_defaults(func=command(cmd_identifiability))


__all__ = [
    "FIT_CHECKPOINT", "BEAT_MODES", "cmd_synth", "cmd_fit", "cmd_posterior", "cmd_sweep",
    "cmd_sensitivity", "cmd_identifiability", "register",
]  # fmt: skip
