"""A recording fitted as the heart beat it: the beat modes side by side on chained records.

    python benchmarks/bench_record.py [--modes chain,each,ensemble] [--compare rodas4]

For each shipped chained record (`data/example_patient_no_ecg`: the exact law at rtol
1e-8, the echo device without an ECG on a clock stated 37 ms off; `data/example_patient`:
the README's example, the smooth law, an ECG on both devices): the six-parameter fit in
each mode from the preset's values, with its estimates against the truth, 95 % intervals,
the echo clock, the residuals' lag-1 autocorrelation (`identification.fitting.uncertainty.
residual_structure`), the result and the time. The chained fit runs twice in this process:
the first compiles (or loads the persistent cache), the second is the warm-cache time the
target (<= 30 s on 2 cores) is about. Every mode runs on the default integrator (NativeRodas4
on the CPU); the chained fit runs again, warm, on each integrator of `--compare` (the XLA
Rodas4). Baseline measured in the same run: one SciPy steady
state of the same patient (tests/reference_scipy.py, LSODA, exact law, rtol 1e-6, brute
force). Writes the "record" section of benchmarks/RESULTS.md.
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
sys.path.insert(0, os.path.join(ROOT, "tests"))
import reference_scipy  # noqa: E402
from _results import update_section  # noqa: E402

import cvsjax  # noqa: E402
from cvsjax.io.patient import load_patient  # noqa: E402
from cvsjax.solve.solver import default_integrator, named  # noqa: E402
from identification.fitting.fit import fit  # noqa: E402

SIX = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
RECORDS = ("example_patient_no_ecg", "example_patient")


def run(record: str, mode: str, integrator: str | None = None) -> dict:
    folder = os.path.join(ROOT, "data", record)
    with open(os.path.join(folder, "truth.json")) as f:
        truth = json.load(f)
    patient = load_patient(os.path.join(folder, "patient.toml"))
    t0 = time.perf_counter()
    solver = None if integrator is None else named(integrator)
    res = fit(patient, cvsjax.preset("imi"), SIX, beats=mode, progress=False, solver=solver)
    seconds = time.perf_counter() - t0
    true = truth["parameters"]
    clocks = res.recording["clock_offsets"]
    clock_err = {s: c["clock_offset"] - truth["sources"][s]["clock_offset"]
                 for s, c in clocks.items()}  # fmt: skip
    lag1 = {s: v["lag1"] for s, v in res.structure["signals"].items()}
    return dict(record=record, mode=mode, seconds=seconds, result=res.result,
                iterations=res.iterations, estimates=res.estimates, ci95=res.ci95, truth=true,
                inside=sum(res.ci95[n][0] <= true[n] <= res.ci95[n][1] for n in SIX),
                clock_error=clock_err, lag1=lag1)  # fmt: skip


def scipy_steady_state(record: str) -> float:
    with open(os.path.join(ROOT, "data", record, "truth.json")) as f:
        true = json.load(f)["parameters"]
    params = cvsjax.with_values(cvsjax.preset("imi"), **{n: true[n] for n in SIX})
    t0 = time.perf_counter()
    reference_scipy.reference_steady_state(
        params.to_dict(), np.asarray(cvsjax.initial_state(params)), max_beats=300, tol=1e-6,
        rtol=1e-6, atol=1e-6,
    )  # fmt: skip
    return time.perf_counter() - t0


def _row(r: dict, scipy_s: float, label: str) -> str:
    def est(n):
        lo, hi = r["ci95"][n]
        mark = "" if lo <= r["truth"][n] <= hi else " **out**"
        return f"{r['estimates'][n]:.4g} [{lo:.4g}, {hi:.4g}]{mark}"

    clock = ", ".join(f"{1e3 * v:+.1f}" for v in r["clock_error"].values()) or "-"
    lag = ", ".join(f"{s} {v:.2f}" for s, v in r["lag1"].items())
    return (f"| {r['record']} | {label} | " + " | ".join(est(n) for n in SIX)
            + f" | {r['inside']}/6 | {clock} | {lag} | {r['result']} | {r['iterations']} | "
            f"{r['seconds']:.1f} | {r['seconds'] / scipy_s:.1f} |")  # fmt: skip


def _verdict(seconds, target):
    return "met" if seconds <= target else f"missed by {seconds / target:.2f}x"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modes", default="chain,each,ensemble")
    ap.add_argument("--records", default=",".join(RECORDS))
    ap.add_argument("--compare", default="rodas4", help="integrators to time the warm chain on")
    args = ap.parse_args()
    default = default_integrator("smooth")
    compare = [c for c in args.compare.split(",") if c and c != default]
    warm = {}
    load0 = os.getloadavg()[0]
    lines_rows = []
    for record in args.records.split(","):
        scipy_s = scipy_steady_state(record)
        for mode in args.modes.split(","):
            r = run(record, mode)
            print(json.dumps({k: r[k] for k in ("mode", "seconds", "result", "inside")}),
                  flush=True)  # fmt: skip
            label = f"{mode} (first: compile + run)" if mode == "chain" else mode
            lines_rows.append(_row(r, scipy_s, label))
            if mode == "chain":
                r = run(record, mode)
                lines_rows.append(_row(r, scipy_s, f"chain (warm, {default})"))
                warm[record, default] = r["seconds"]
                for other in compare:
                    run(record, mode, other)  # its compilation
                    r = run(record, mode, other)
                    lines_rows.append(_row(r, scipy_s, f"chain (warm, {other})"))
                    warm[record, other] = r["seconds"]
                print(json.dumps({"warm": {str(k): v for k, v in warm.items()}}), flush=True)
    header = " | ".join(SIX)
    verdicts = [f"{rec} on {integ} {sec:.1f} s ({_verdict(sec, 30)})"
                for (rec, integ), sec in warm.items()]  # fmt: skip
    lines = [
        "# A recording fitted as the heart beat it (`python benchmarks/bench_record.py`)",
        "",
        f"Generated on {datetime.datetime.now():%Y-%m-%d %H:%M}; load average at start / end "
        f"{load0:.1f} / {os.getloadavg()[0]:.1f} ({os.cpu_count()}-core machine; this process on "
        f"cores {sorted(os.sched_getaffinity(0))}).",
        "",
        "Six parameters and each source's time shift fitted from the `imi` preset's values, the",
        "P_lv drift projected off. Each cell: estimate [95 % interval] (**out**: the truth is",
        "outside). Clock: the fitted echo clock offset less the true one [ms]. lag-1: the",
        "weighted residuals' autocorrelation within beats (noise ~0; `misfit` above",
        "`identification.fitting.results.STRUCTURE_LIMIT`). Time [s] includes the compilation "
        "where",
        "said; the last column is the time over one SciPy steady state of the same patient",
        "measured in this run.",
        "",
        f"| record | mode | {header} | inside | clock ms | lag-1 | result | iterations | s | "
        "/ SciPy steady state |",
        "|" + "---|" * (len(SIX) + 9),
        *lines_rows,
        "",
        "Target: a chained record's fit in <= 30 s warm: " + "; ".join(verdicts) + ".",
    ]
    update_section("record", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
