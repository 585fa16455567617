"""Speed benchmark of posteriors: the `cvsjax posterior` of docs/posterior.md and a gradient's cost.

    python benchmarks/bench_posterior.py [--from DIR]

Runs `cvsjax posterior data/imi_a_noisy.csv --preset imi --fit Ks,omega,D,Amax,dc,Ees_lvf`
(4 chains, the default warmup and draws) in a fresh process and reads its posterior.json
and posterior.csv; `--from DIR` reads a run already made instead (and says so). Then, in
this process: the seconds per gradient of the log density (the fit's batched residual
Jacobian, 4 chains and 1, and 4 chains on the XLA Rodas4), and, as the baseline measured
in the same run, one SciPy steady state from the optimum's state (tests/reference_scipy.py,
LSODA, exact law, rtol 1e-6, brute force): a central-difference gradient on the SciPy model
needs 15 of them (7 unknowns). Writes the "posterior" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
import reference_scipy  # noqa: E402
from _cores import pin_after_start  # noqa: E402
from _results import update_section  # noqa: E402

import cvsjax  # noqa: E402
from cvsjax.io.data import load_csv  # noqa: E402

SIX = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
TARGET_MINUTES = 15
COMMAND = ["posterior", "data/imi_a_noisy.csv", "--preset", "imi", "--fit", ",".join(SIX)]


def run_command(out, core=None):
    t0 = time.perf_counter()
    program = os.path.join(os.path.dirname(sys.executable), "cvsjax")  # the console script
    proc = subprocess.Popen([program, *COMMAND, "--out", out], cwd=ROOT)
    if core is not None:
        pin_after_start(proc.pid, core)
        pin_after_start(os.getpid(), core)  # this process too, for the gradient timings
    if proc.wait():
        raise RuntimeError(f"bench_posterior: the command failed ({proc.returncode})")
    return time.perf_counter() - t0


def gradient_costs(summary):
    import jax.numpy as jnp

    from cvsjax.solve.solver import named
    from identification.bayes.posterior import SAMPLER_RTOL, build
    from identification.fitting.problem import STARTS, batched

    data = load_csv(os.path.join(ROOT, "data", "imi_a_noisy.csv"))
    model = build(data, cvsjax.preset("imi"), SIX)
    problem = model.problem
    est = summary["fit_estimates"]
    u = np.concatenate([problem.transform.to_u([est[n] for n in SIX]), [est["shift"]]])
    params = problem.params_at(u)
    y = np.asarray(cvsjax.simulate(params, valve_law="smooth").y_start)
    rng = np.random.default_rng(0)

    def seconds(fn, m, chains):
        """Median of 3 calls of `fn` on `m` for `chains` chains, after a first (compile)."""
        us = jnp.asarray(u + 1e-3 * rng.standard_normal((chains, len(u))))
        args = (m.problem, us, jnp.tile(jnp.asarray(y), (chains, 1)), m.setup.observations,
                m.smoothing)  # fmt: skip
        np.asarray(fn(*args)[0])  # compile (or load the cached export)
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            np.asarray(fn(*args)[0])
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    out = {}
    for chains in (4, 1):
        for name, fn in (("gradient", batched(STARTS).jacobian),
                         ("value", batched(STARTS).residuals)):  # fmt: skip
            out[(name, chains)] = seconds(fn, model, chains)
    xla = build(data, cvsjax.preset("imi"), SIX, solver=named("rodas4", rtol=SAMPLER_RTOL,
                                                              atol=SAMPLER_RTOL))  # fmt: skip
    out["xla gradient"] = seconds(batched(STARTS).jacobian, xla, 4)
    out["solver"] = type(problem.solver).__name__
    t0 = time.perf_counter()
    reference_scipy.reference_steady_state(params.to_dict(), y, max_beats=300, tol=1e-6,
                                           rtol=1e-6, atol=1e-6)  # fmt: skip
    out["scipy"] = time.perf_counter() - t0
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--from", dest="source", help="a posterior run's output folder to read")
    ap.add_argument("--out", help="the run's output folder (default a temporary one)")
    ap.add_argument("--core", type=int, help="run on this core alone (pinned after JAX starts)")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    if args.source:
        folder, total = args.source, None
    else:
        folder = args.out or tempfile.mkdtemp(prefix="bench-posterior-")
        import jax

        jax.devices()  # this process's pool starts with every core (pin_after_start)
        total = run_command(folder, args.core)
        print(f"bench_posterior: the run's outputs are in {folder}")
    with open(os.path.join(folder, "posterior.json")) as f:
        summary = json.load(f)
    import pandas as pd

    table = pd.read_csv(os.path.join(folder, "posterior.csv"), index_col=0)
    with open(os.path.join(ROOT, "data", "imi_a_noisy.truth.json")) as f:
        truth = json.load(f)["parameters"]
    costs = gradient_costs(summary)
    sampling = summary["sampling_seconds"]
    seconds = summary["seconds"] if total is None else total
    worst = table["ess_bulk"].idxmin()
    ess_min = float(table["ess_bulk"].min())
    rhat = float(table["r_hat"].max())
    inside = sum(summary["interval95"][n][0] <= truth[n] <= summary["interval95"][n][1]
                 for n in SIX)  # fmt: skip
    met = ess_min >= 400 and rhat <= 1.01 and seconds < TARGET_MINUTES * 60
    how = (f"`python benchmarks/bench_posterior.py --from {args.source}` (the run read from "
           "that folder)" if args.source else "`python benchmarks/bench_posterior.py"
           + (f" --core {args.core}`" if args.core is not None else "`"))  # fmt: skip
    g4, g1 = costs[("gradient", 4)], costs[("gradient", 1)]
    fd = 15 * costs["scipy"]
    lines = [
        "# Posterior benchmark",
        "",
        f"Generated by {how} on {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}; load "
        f"average at start / end {load0:.1f} / {os.getloadavg()[0]:.1f} (2-core machine)"
        + (
            f"; the command and the gradient timings pinned to core {args.core} alone."
            if args.core is not None
            else "."
        ),
        "",
        f"`cvsjax {' '.join(COMMAND)} --out DIR`: {summary['chains']} chains x "
        f"{summary['draws']} draws after warmup, NUTS (blackjax) from Laplace draws around the "
        "fit's optimum with its Laplace covariance as mass matrix. Target: every parameter "
        f"with bulk ESS >= 400 and R-hat <= 1.01 in under {TARGET_MINUTES} minutes. The log "
        f"density's integrator: {costs['solver']} (the default, `sampler_solver()`).",
        "",
        "| | value |",
        "|---|---|",
        f"| whole command (fit, compile, sampling, outputs) | {seconds / 60:.1f} min |",
        f"| sampling (warmup and draws) | {sampling / 60:.1f} min |",
        f"| leapfrog steps per draw | {summary['leapfrog_steps_per_draw']:.1f} |",
        f"| step size per chain | {', '.join(f'{s:.2f}' for s in summary['step_size'])} |",
        f"| divergences (kept draws; warmup) | {summary['divergences']}; "
        f"{summary['warmup_divergences']} |",
        f"| lowest bulk ESS | {ess_min:.0f} ({worst}) |",
        f"| highest R-hat | {rhat:.3f} |",
        f"| bulk ESS per minute of sampling, slowest parameter | {ess_min / (sampling / 60):.1f} |",
        f"| truth inside the 95 % intervals | {inside} / 6 |",
        f"| target met | {'yes' if met else 'no'} |",
        "",
        "One gradient of the log density (the fit's residual Jacobian, forward mode through the",
        "steady state, warm started), against the SciPy model's central differences:",
        "",
        "| | s |",
        "|---|---|",
        f"| cvsjax gradient, 4 chains at once | {g4:.2f} ({g4 / 4:.2f} per chain) |",
        f"| the same on the XLA Rodas4 (`CVSJAX_INTEGRATOR=rodas4`) | {costs['xla gradient']:.2f}"
        " |",
        f"| cvsjax gradient, 1 chain | {g1:.2f} |",
        f"| cvsjax value only (a draw's warm-start update), 4 chains | {costs[('value', 4)]:.2f} |",
        f"| SciPy steady state from the optimum's state (LSODA, exact law) | "
        f"{costs['scipy']:.2f} |",
        f"| SciPy central-difference gradient (15 of them) | {fd:.1f} |",
        f"| cvsjax gradient per chain / SciPy FD gradient | {g4 / 4 / fd:.4f} |",
    ]
    update_section("posterior", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
