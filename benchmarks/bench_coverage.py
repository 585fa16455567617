"""Calibration of `identification.bayes.posterior`: a coverage study on synthetic patients drawn
from the prior.

    python benchmarks/bench_coverage.py [--patients 10] [--warmup 20] [--draws 50]
                                        [--out results/coverage]

Patient k (seed k): the six parameters of the README's fit (Ks, omega, D, Amax, dc, Ees_lvf)
drawn from `STUDY_PRIORS` (around the imi preset), a synthetic dataset from them (smooth
law, one beat at 250 Hz of P_lv, P_ao, P_pu, Q_mt and A_mt, noise 2 % of each signal's range
as the shipped patients), then `cvsjax posterior`'s steps in Python: the fit from the preset,
and NUTS (4 chains) with the same priors. A draw whose synthetic steady state fails is drawn
again (the sampler gives such points no mass either) and counted. If the posterior is right,
the truth falls inside a central 50 % (90 %) interval in 50 % (90 %) of the patients, up to
binomial noise. Each patient's outcome is saved in OUT as it finishes, its sampler
checkpointed: a rerun skips patients done and resumes a killed one. Writes the "coverage"
section of benchmarks/RESULTS.md from every patient in OUT.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from _cores import pin_after_start  # noqa: E402
from _results import update_section  # noqa: E402

import cvsjax  # noqa: E402
from cvsjax.files import atomic_write_text  # noqa: E402
from cvsjax.io.data import load_csv  # noqa: E402
from identification.bayes.posterior import posterior  # noqa: E402
from identification.distributions import Distribution  # noqa: E402
from identification.studies.synthetic import write_synthetic  # noqa: E402

SIX = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
SIGNALS = ("P_lv", "P_ao", "P_pu", "Q_mt", "A_mt")
STUDY_SIGMA = 0.25
"""The study's prior: lognormal around the imi preset's value with this sigma of log (a factor
1.28 per sd) for the positive parameters, dc uniform on [0.1, 0.4] cm^2: patients like the
shipped ones (the default priors, sigma 0.5 and dc on [0, 1], also reach dc > Amax), and an
area never within 5 noise sds of 0 (a measured area below 0 is refused on loading)."""
PROBS = (0.5, 0.9)


def study_priors(params) -> dict[str, Distribution]:
    """The study's prior of the six parameters (`STUDY_SIGMA`)."""
    out = {}
    for n in SIX:
        median = float(getattr(params, n))
        out[n] = Distribution("lognormal", (("median", median), ("sigma", STUDY_SIGMA)))
    out["dc"] = Distribution("uniform", (("low", 0.1), ("high", 0.4)))
    return out


def draw_patient(k: int, params, priors, folder: str):
    """The truth and dataset of patient `k`: draws from `priors` (seed k) until the synthetic
    steady state converges. Returns (truth, dataset, rejected draws)."""
    rng = np.random.default_rng(1000 + k)
    for rejected in range(20):
        truth = {n: float(priors[n].ppf(rng.uniform())) for n in SIX}
        path = os.path.join(folder, f"patient_{k:02d}.csv")
        try:
            write_synthetic(path, cvsjax.with_values(params, **truth), how="bench_coverage",
                            signals=SIGNALS, noise=0.02, rate=250.0, beats=1, seed=k)  # fmt: skip
            return truth, load_csv(path), rejected
        except (ValueError, RuntimeError) as err:
            print(f"patient {k}: draw {rejected} rejected ({err})", flush=True)
    raise RuntimeError(f"patient {k}: 20 draws from the prior failed")


def posterior_outcome(result, truth: dict, t0: float) -> dict:
    """A NUTS run's outcome against `truth` (the six parameters' values): time since `t0`,
    leapfrog steps, divergences, the lowest bulk ESS and highest R-hat of the six, and per
    parameter its central 50 % and 90 % intervals and whether they hold the truth."""
    table = result.summary()
    out = {
        "truth": truth,
        "seconds": time.perf_counter() - t0,
        "leapfrog_steps_per_draw": float(np.mean(result.chains.n_steps)),
        "divergences": result.divergences,
        "min_ess_bulk": float(table.loc[list(SIX), "ess_bulk"].min()),
        "max_r_hat": float(table.loc[list(SIX), "r_hat"].max()),
        "inside": {},
        "intervals": {},
    }
    for n in SIX:
        x = result.draws[n].reshape(-1)
        out["intervals"][n] = {}
        out["inside"][n] = {}
        for p in PROBS:
            lo, hi = np.quantile(x, [(1 - p) / 2, (1 + p) / 2])
            out["intervals"][n][str(p)] = [float(lo), float(hi)]
            out["inside"][n][str(p)] = bool(lo <= truth[n] <= hi)
    return out


def run_patient(k: int, args, params, priors) -> dict:
    truth, data, rejected = draw_patient(k, params, priors, args.out)
    t0 = time.perf_counter()
    ckpt = os.path.join(args.out, f"patient_{k:02d}.checkpoint.npz")
    result = posterior(data, params, SIX, priors=priors, chains=args.chains, warmup=args.warmup,
                       draws=args.draws, seed=k, checkpoint=ckpt, resume=os.path.exists(ckpt),
                       progress=True)  # fmt: skip
    out = {"patient": k, "rejected_draws": rejected, **posterior_outcome(result, truth, t0)}
    atomic_write_text(os.path.join(args.out, f"outcome_{k:02d}.json"),
                      json.dumps(out, indent=2) + "\n")  # fmt: skip
    for f in (ckpt, ckpt + ".fit.npz"):
        if os.path.exists(f):
            os.remove(f)
    return out


def binomial_range(n: int, p: float) -> tuple[int, int]:
    """The central 95 % range of a Binomial(n, p) count."""
    from scipy.stats import binom

    return int(binom.ppf(0.025, n, p)), int(binom.ppf(0.975, n, p))


def write_results(folder: str, args) -> list[str]:
    done = sorted(f for f in os.listdir(folder) if f.startswith("outcome_"))
    outcomes = []
    for f in done:
        with open(os.path.join(folder, f)) as fh:
            outcomes.append(json.load(fh))
    n = len(outcomes)
    if not n:
        return []
    ranges = {p: binomial_range(n, p) for p in PROBS}
    pooled = {p: binomial_range(n * len(SIX), p) for p in PROBS}
    minutes = [o["seconds"] / 60 for o in outcomes]
    lines = [
        "# Posterior coverage",
        "",
        f"Generated by `python benchmarks/bench_coverage.py --patients {n} --warmup "
        f"{args.warmup} --draws {args.draws}` on {datetime.datetime.now():%Y-%m-%d %H:%M} "
        "(2-core machine).",
        "",
        f"{n} synthetic patients, each drawn from the study's prior (lognormal around the imi "
        f"preset, sigma {STUDY_SIGMA} of log; dc uniform on [0.1, 0.4] cm^2): one beat at "
        "250 Hz of P_lv, P_ao, P_pu, Q_mt and A_mt with 2 % noise, then the fit and NUTS "
        f"({args.chains} chains x ({args.warmup} warmup + {args.draws} draws)) under the same "
        "prior. The count of patients whose truth lies inside the posterior's central interval; "
        "for a calibrated posterior it is Binomial(n, p), whose central 95 % range is given.",
        "",
        "| parameter | inside 50 % | inside 90 % |",
        "|---|---|---|",
    ]
    for name in SIX:
        c = {p: sum(o["inside"][name][str(p)] for o in outcomes) for p in PROBS}
        lines.append(f"| {name} | {c[0.5]} / {n} | {c[0.9]} / {n} |")
    c = {p: sum(o["inside"][m][str(p)] for o in outcomes for m in SIX) for p in PROBS}
    lines += [
        f"| all six | {c[0.5]} / {6 * n} ({c[0.5] / (6 * n):.0%}) | "
        f"{c[0.9]} / {6 * n} ({c[0.9] / (6 * n):.0%}) |",
        f"| calibrated: 95 % range per parameter | {ranges[0.5][0]}-{ranges[0.5][1]} | "
        f"{ranges[0.9][0]}-{ranges[0.9][1]} |",
        f"| calibrated: 95 % range, all six | {pooled[0.5][0]}-{pooled[0.5][1]} | "
        f"{pooled[0.9][0]}-{pooled[0.9][1]} |",
        "",
        "The pooled count treats the six parameters as independent, which they are not within a "
        "patient: its range is a rough guide only.",
        "",
        f"Per patient: {np.median(minutes):.1f} min (median; {min(minutes):.1f}-"
        f"{max(minutes):.1f}) for the fit and the chains; lowest bulk ESS "
        f"{min(o['min_ess_bulk'] for o in outcomes):.0f}, highest R-hat "
        f"{max(o['max_r_hat'] for o in outcomes):.3f} over all patients (short chains, far from "
        "the default command's 300 draws: each patient's intervals carry Monte Carlo error, "
        "which adds to the spread of the counts); "
        f"{sum(o['divergences'] for o in outcomes)} divergent draws; "
        f"{sum(o['rejected_draws'] for o in outcomes)} prior draws rejected for a failed "
        "synthetic steady state.",
    ]
    update_section("coverage", "\n".join(lines) + "\n")
    return lines


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=10, help="patients 0 .. N-1 (10)")
    ap.add_argument("--first", type=int, default=0,
                    help="start at this patient (a second process can take the rest)")  # fmt: skip
    ap.add_argument("--chains", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--draws", type=int, default=50)
    ap.add_argument("--out", default=os.path.join(ROOT, "results", "coverage"))
    ap.add_argument("--core", type=int, help="run on this core alone (pinned after JAX starts)")
    ap.add_argument("--report-only", action="store_true",
                    help="write RESULTS.md from the patients in --out, run none")  # fmt: skip
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    if args.core is not None:
        import jax

        jax.devices()  # XLA's pool starts with every core (docs/posterior.md: Threads)
        pin_after_start(os.getpid(), args.core)
    params = cvsjax.preset("imi")
    priors = study_priors(params)
    for k in range(args.first, args.first if args.report_only else args.patients):
        if os.path.exists(os.path.join(args.out, f"outcome_{k:02d}.json")):
            print(f"patient {k}: done before", flush=True)
            continue
        o = run_patient(k, args, params, priors)
        print(f"patient {k}: {o['seconds'] / 60:.1f} min, R-hat {o['max_r_hat']:.3f}, ESS "
              f"{o['min_ess_bulk']:.0f}, inside 90 %: "
              f"{sum(v['0.9'] for v in o['inside'].values())}/6", flush=True)  # fmt: skip
        write_results(args.out, args)
    print("\n".join(write_results(args.out, args)))


if __name__ == "__main__":
    main()
