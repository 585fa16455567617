"""Coverage of the chained fit's Laplace intervals on recordings made as a heart beats them,
and how often a correct model passes the residual-structure test.

    python benchmarks/bench_record_coverage.py [--records 10] [--out results/record_coverage]
        [--fit-start false] [--nuts 3 --chains 2 --warmup 20 --draws 50] [--core 1]

Record k (seed k): the six parameters of the README's fit drawn from the coverage study's
prior (`bench_coverage.study_priors`), a 12 s recording made by `cvsjax synth` with the
exact law at rtol 1e-8 (beats chained, 4 % RR variability, one ectopic beat at a seeded
place, a catheter with an ECG, P_lv drifting, and an echo device without an ECG on a clock
stated off by a seeded 10-60 ms), then `cvsjax fit`'s default (mode chain, smooth law) from
the preset's values. If the intervals are right, the truth falls inside a central 50 % (90 %)
interval in 50 % (90 %) of the parameter-records, up to binomial noise. A correct model's
residuals should pass the structure test (lag-1 autocorrelation below
`identification.fitting.results.STRUCTURE_LIMIT`) on at least 95 % of the records. Each record's
outcome is saved in OUT as it finishes: a rerun skips the records done. Writes the
"record_coverage" section of benchmarks/RESULTS.md from every record in OUT.

`--nuts N`: then `cvsjax posterior`'s steps on records 0..N-1 (the fit again, and NUTS under
the study's prior, the distribution the truths were drawn from, so a calibrated posterior
holds the truth in its central p interval with probability p), each checkpointed in OUT and
resumed by a rerun; writes the section "record_coverage_nuts".
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import sys
import time

import numpy as np
from scipy import stats

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _cores import pin_after_start  # noqa: E402
from _results import update_section  # noqa: E402
from bench_coverage import SIX, binomial_range, posterior_outcome, study_priors  # noqa: E402

import cvsjax  # noqa: E402
from cvsjax.files import atomic_write_text  # noqa: E402
from cvsjax.io.patient import load_patient  # noqa: E402
from identification.bayes.posterior import posterior  # noqa: E402
from identification.fitting.fit import fit  # noqa: E402
from identification.fitting.results import STRUCTURE_LIMIT  # noqa: E402
from identification.studies.synthetic import parse_source, write_synthetic_patient  # noqa: E402

PROBS = (0.5, 0.9)


def make_record(k: int, folder: str) -> dict:
    """Record k's truth (parameters, echo clock) and files in `folder`."""
    rng = np.random.default_rng(1000 + k)
    base = cvsjax.preset("imi")
    values = {n: float(d.ppf(rng.uniform())) for n, d in study_priors(base).items()}
    params = cvsjax.with_values(base, HR=72.0, **values)
    clock = -0.137
    stated = clock + float(rng.choice([-1, 1]) * rng.uniform(0.01, 0.06))
    sources = [parse_source("catheter:P_lv@250,P_ao,ECG"),
               parse_source(f"echo:v_mt@150,A_mt@30:clock={clock}:stated={stated}"
                            ":window=0.8-11.6:dropout=0.02")]  # fmt: skip
    write_synthetic_patient(
        folder, params, sources, duration=12.0, variability=0.04,
        ectopic=(int(rng.integers(4, 9)),), noise=0.02, drift={"P_lv": 0.2}, seed=k,
        valve_law="exact", solver=cvsjax.Rodas4(rtol=1e-8, atol=1e-8),
    )  # fmt: skip
    return {"parameters": values, "clock": clock, "stated": stated}


def run_record(k: int, out: str, fit_start: bool = True) -> dict:
    folder = os.path.join(out, f"record_{k}")
    truth = make_record(k, folder)
    return fitted_row(k, folder, truth, fit_start)


def fitted_row(k: int, folder: str, truth: dict, fit_start: bool = True) -> dict:
    """`cvsjax fit`'s default on the record in `folder`: its outcome, time, the truth in
    standard errors from the estimates (`z`, in the fit's space: log, dc logit), each
    signal's lag-1 autocorrelation and the echo clock's error [s]."""
    t0 = time.perf_counter()
    patient = load_patient(os.path.join(folder, "patient.toml"))
    patient = dataclasses.replace(patient, fit_start=fit_start)
    res = fit(patient, cvsjax.preset("imi"), SIX, progress=False)
    to_u = res.problem.transform.to_u
    u_lo, u_hi = (to_u([res.ci95[n][side] for n in SIX]) for side in (0, 1))
    u_true = to_u([truth["parameters"][n] for n in SIX])
    z_all = (u_true - 0.5 * (u_lo + u_hi)) / (0.5 * (u_hi - u_lo)) * stats.norm.ppf(0.975)
    z = {n: float(v) for n, v in zip(SIX, z_all)}
    return {
        "record": k, "result": res.result, "seconds": time.perf_counter() - t0,
        "iterations": res.iterations, "z": z,
        "lag1": {s: v["lag1"] for s, v in res.structure["signals"].items()},
        "clock_error": res.recording["clock_offsets"]["echo"]["clock_offset"] - truth["clock"],
        "truth": truth,
    }  # fmt: skip


def fit_line(row: dict) -> str:
    return (f"{row['result']}, {row['seconds']:.0f} s, max |z| "
            f"{max(abs(v) for v in row['z'].values()):.2f}, max lag-1 "
            f"{max(row['lag1'].values()):.3f}")  # fmt: skip


def nuts_line(row: dict) -> str:
    return (f"{row['seconds'] / 60:.0f} min, R-hat {row['max_r_hat']:.3f}, inside 90 %: "
            f"{sum(v['0.9'] for v in row['inside'].values())}/6")  # fmt: skip


def _claim(path: str) -> bool:
    """Take row `path` for this process: False while another live process holds it (runs
    side by side, e.g. one per core, share the rows); a dead holder's claim is taken over."""
    claim = path + ".claim"
    try:
        with open(claim) as fh:
            holder = int(fh.read() or 0)
        if holder != os.getpid():
            os.kill(holder, 0)  # raises if the holder is gone
            return False
    except (FileNotFoundError, ProcessLookupError, ValueError):
        pass
    atomic_write_text(claim, str(os.getpid()))
    return True


def saved_rows(out: str, run, n: int, what: str = "record", describe=fit_line) -> list[dict]:
    """Rows 0..n-1 of `run(k, out)`, each saved in OUT as `{what}_{k}.json` as it finishes
    and printed by `describe` (a rerun skips the rows done; a row another live process is
    running is left to it), then every such row in OUT."""
    os.makedirs(out, exist_ok=True)
    for k in range(n):
        path = os.path.join(out, f"{what}_{k}.json")
        if os.path.exists(path) or not _claim(path):
            continue
        row = run(k, out)
        atomic_write_text(path, json.dumps(row, indent=2) + "\n")
        os.remove(path + ".claim")
        print(f"{what} {k}: {describe(row)}", flush=True)
    done = [f for f in os.listdir(out) if f.startswith(f"{what}_") and f.endswith(".json")]
    done.sort(key=lambda f: int(f[len(what) + 1 : -len(".json")]))
    return [json.loads(open(os.path.join(out, f)).read()) for f in done]


def run_nuts(k: int, out: str, chains: int, warmup: int, draws: int) -> dict:
    """NUTS on record k (made by `run_record` in OUT) under the study's prior."""
    with open(os.path.join(out, f"record_{k}.json")) as fh:
        truth = json.load(fh)["truth"]["parameters"]
    t0 = time.perf_counter()
    patient = load_patient(os.path.join(out, f"record_{k}", "patient.toml"))
    base = cvsjax.preset("imi")
    ckpt = os.path.join(out, f"nuts_{k}.checkpoint.npz")
    result = posterior(patient, base, SIX, priors=study_priors(base), chains=chains,
                       warmup=warmup, draws=draws, seed=k, checkpoint=ckpt,
                       resume=os.path.exists(ckpt), progress=True)  # fmt: skip
    row = {"record": k, **posterior_outcome(result, truth, t0)}
    for f in (ckpt, ckpt + ".fit.npz"):
        if os.path.exists(f):
            os.remove(f)
    return row


def nuts_section(rows: list[dict], chains: int, warmup: int, draws: int) -> list[str]:
    """The "record_coverage_nuts" section from the NUTS rows."""
    n = len(rows)
    records = ", ".join(str(r["record"]) for r in rows)
    lines = [
        "# Posterior coverage on chained recordings (`python benchmarks/"
        f"bench_record_coverage.py --nuts N --chains {chains} --warmup {warmup} "
        f"--draws {draws}`)",
        "",
        f"Generated on {datetime.datetime.now():%Y-%m-%d %H:%M} (2-core machine): records "
        f"{records} of the section record_coverage (the same files), `cvsjax posterior`'s steps "
        f"under the study's prior (the distribution the truths were drawn from): the fit, then "
        f"NUTS, {chains} chains x ({warmup} warmup + {draws} draws), the shifts and start "
        "volumes sampled beside the six.",
        "",
        "| interval | parameter-records inside | share | expected | calibrated 95 % range |",
        "|---|---|---|---|---|",
    ]
    for p in PROBS:
        c = sum(r["inside"][m][str(p)] for r in rows for m in SIX)
        lo, hi = binomial_range(6 * n, p)
        lines.append(f"| NUTS {p:.0%} | {c} / {6 * n} | {c / (6 * n):.2f} | {p:.2f} | "
                     f"{lo}-{hi} |")  # fmt: skip
    lines += [
        "",
        "| record | min | leapfrog steps per draw | divergences | lowest bulk ESS | highest "
        "R-hat | inside 90 % |",
        "|---|---|---|---|---|---|---|",
        *[
            f"| {r['record']} | {r['seconds'] / 60:.0f} | {r['leapfrog_steps_per_draw']:.1f} | "
            f"{r['divergences']} | {r['min_ess_bulk']:.0f} | {r['max_r_hat']:.3f} | "
            + ", ".join(n for n in SIX if r["inside"][n]["0.9"])
            + " |"
            for r in rows
        ],
        "",
        "The pooled range treats the parameters as independent, which they are not within a "
        "record; chains this short carry Monte Carlo error in each interval. Minutes are the "
        "wall time of a process pinned to one core, which other runs may have shared.",
    ]
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--records", type=int, default=10)
    ap.add_argument("--out", default=os.path.join("results", "record_coverage"))
    ap.add_argument("--fit-start", choices=("true", "false"), default="true",
                    help="fit the start volumes (the default); false: the run-in's steady "
                    "state, written to the section record_coverage_run_in")  # fmt: skip
    ap.add_argument("--nuts", type=int, default=0,
                    help="then NUTS on records 0..N-1 (section record_coverage_nuts)")  # fmt: skip
    ap.add_argument("--chains", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--draws", type=int, default=50)
    ap.add_argument("--core", type=int, help="run on this core alone (pinned after JAX starts)")
    args = ap.parse_args()
    if args.core is not None:
        import jax

        jax.devices()  # XLA's pool starts with every core (docs/posterior.md: Threads)
        pin_after_start(os.getpid(), args.core)
    fit_start = args.fit_start == "true"
    rows = saved_rows(args.out, lambda k, out: run_record(k, out, fit_start), args.records)
    section = "record_coverage" if fit_start else "record_coverage_run_in"
    how = ("the start volumes fitted" if fit_start
           else "fit_start = false: the first beat from the run-in's steady state")  # fmt: skip
    z = np.array([[r["z"][n] for n in SIX] for r in rows])
    lines = [
        f"# Coverage of a chained recording's fit, {how} (`python benchmarks/"
        f"bench_record_coverage.py --fit-start {args.fit_start}`)",
        "",
        f"Generated on {datetime.datetime.now():%Y-%m-%d %H:%M} from {len(rows)} records "
        f"(module docstring: the exact law at rtol 1e-8, chained beats, an ectopic beat, two "
        "clocks, the echo's stated 10-60 ms off; fitted by the default mode, the smooth law).",
        "",
        "| interval | parameter-records inside | share | expected |",
        "|---|---|---|---|",
    ]
    for p in PROBS:
        inside = np.abs(z) <= stats.norm.ppf(0.5 + p / 2)
        lines.append(f"| Laplace {p:.0%} | {int(inside.sum())} / {inside.size} | "
                     f"{inside.mean():.2f} | {p:.2f} |")  # fmt: skip
    passed = sum(max(r["lag1"].values()) <= STRUCTURE_LIMIT for r in rows)
    results = sorted({r["result"] for r in rows})
    lines += [
        "",
        "| record | result | iterations | s | max lag-1 | echo clock error ms | abs(z) per "
        "parameter |",
        "|---|---|---|---|---|---|---|",
        *[
            f"| {r['record']} | {r['result']} | {r['iterations']} | {r['seconds']:.0f} | "
            f"{max(r['lag1'].values()):.3f} | {1e3 * r['clock_error']:+.1f} | "
            + ", ".join(f"{n} {abs(r['z'][n]):.2f}" for n in SIX)
            + " |"
            for r in rows
        ],
        "",
        f"Structure test: {passed} of {len(rows)} records below the limit "
        f"{STRUCTURE_LIMIT:g} (results: {', '.join(results)}). NUTS on these records: "
        "`--nuts N` writes the section record_coverage_nuts.",
    ]
    update_section(section, "\n".join(lines) + "\n")
    print("\n".join(lines))
    if not args.nuts:
        return

    def run(k, out):
        return run_nuts(k, out, args.chains, args.warmup, args.draws)

    nuts = saved_rows(args.out, run, args.nuts, what="nuts", describe=nuts_line)
    lines = nuts_section(nuts, args.chains, args.warmup, args.draws)
    update_section("record_coverage_nuts", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
