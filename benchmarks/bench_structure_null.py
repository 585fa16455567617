"""How often a correct model passes the residual-structure test, over noise seeds: the
calibration of `identification.fitting.results.STRUCTURE_LIMIT`.

    python benchmarks/bench_structure_null.py [--seeds 20] [--out results/structure_null]

Seed k: patient a's six parameters (data/example_patient/truth.json) at 72 beats/min, a 12 s
recording made by `cvsjax synth` with the smooth law the fit uses (beats chained, 4 % RR
variability, one ectopic beat at a seeded place, a catheter with an ECG, P_lv drifting, an
echo device without an ECG on a clock stated off by a seeded 10-60 ms, noise 2 % of each
signal's range drawn from seed k), then `cvsjax fit`'s default from the preset's values.
The model is the data's but for the rhythm before the record (the fit's run-in is a steady
state at the first beats' median RR). A correct model should pass (every signal's lag-1
autocorrelation below the limit) on at least 95 % of the seeds. Each seed's outcome is
saved in OUT as it finishes (a rerun skips the seeds done). Writes the "structure_null"
section of benchmarks/RESULTS.md, with the Laplace coverage of the same fits.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys

import numpy as np
from scipy import stats

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _results import update_section  # noqa: E402
from bench_coverage import SIX  # noqa: E402
from bench_record_coverage import PROBS, fitted_row, saved_rows  # noqa: E402

import cvsjax  # noqa: E402
from identification.fitting.results import STRUCTURE_LIMIT  # noqa: E402
from identification.studies.synthetic import parse_source, write_synthetic_patient  # noqa: E402

ROOT = os.path.dirname(HERE)


def run_seed(k: int, out: str) -> dict:
    folder = os.path.join(out, f"seed_{k}")
    truth = json.loads(open(os.path.join(ROOT, "data", "example_patient", "truth.json")).read())
    values = {n: truth["parameters"][n] for n in SIX}
    rng = np.random.default_rng(2000 + k)
    clock = -0.137
    stated = clock + float(rng.choice([-1, 1]) * rng.uniform(0.01, 0.06))
    sources = [parse_source("catheter:P_lv@250,P_ao,ECG"),
               parse_source(f"echo:v_mt@150,A_mt@30:clock={clock}:stated={stated}"
                            ":window=0.8-11.6:dropout=0.02")]  # fmt: skip
    params = cvsjax.with_values(cvsjax.preset("imi"), HR=72.0, **values)
    write_synthetic_patient(folder, params, sources, duration=12.0, variability=0.04,
                            ectopic=(int(rng.integers(4, 9)),), noise=0.02,
                            drift={"P_lv": 0.2}, seed=100 + k)  # fmt: skip
    return fitted_row(k, folder, {"parameters": values, "clock": clock, "stated": stated})


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--out", default=os.path.join("results", "structure_null"))
    args = ap.parse_args()
    rows = saved_rows(args.out, run_seed, args.seeds, what="seed")
    lag = np.array([max(r["lag1"].values()) for r in rows])
    passed = int(np.sum(lag <= STRUCTURE_LIMIT))
    low = stats.beta.ppf(0.05, passed, len(rows) - passed + 1) if passed else 0.0
    z = np.array([[r["z"][n] for n in SIX] for r in rows])
    signals = sorted(rows[0]["lag1"])
    lines = [
        "# The structure test on a correct model (`python benchmarks/bench_structure_null.py`)",
        "",
        f"Generated on {datetime.datetime.now():%Y-%m-%d %H:%M} from {len(rows)} noise seeds "
        "(module docstring: patient a, the smooth law, chained beats, an ectopic beat, two "
        "clocks; fitted by the default mode).",
        "",
        f"**Passed: {passed} of {len(rows)}** (limit {STRUCTURE_LIMIT:g} on every signal's "
        f"lag-1 autocorrelation; one-sided 95 % lower bound of the pass rate {low:.2f}). "
        f"Largest lag-1 over the seeds: {lag.max():.3f}; results: "
        f"{', '.join(sorted({r['result'] for r in rows}))}.",
        "",
        "| signal | mean lag-1 | sd | largest |",
        "|---|---|---|---|",
        *[
            f"| {s} | {np.mean([r['lag1'][s] for r in rows]):+.3f} | "
            f"{np.std([r['lag1'][s] for r in rows]):.3f} | "
            f"{np.max([r['lag1'][s] for r in rows]):+.3f} |"
            for s in signals
        ],
        "",
        "| interval | parameter-seeds inside | share | expected |",
        "|---|---|---|---|",
        *[
            f"| Laplace {p:.0%} | {int((np.abs(z) <= stats.norm.ppf(0.5 + p / 2)).sum())} / "
            f"{z.size} | {(np.abs(z) <= stats.norm.ppf(0.5 + p / 2)).mean():.2f} | {p:.2f} |"
            for p in PROBS
        ],
        "",
        "| parameter | mean z | sd of z |",
        "|---|---|---|",
        *[f"| {n} | {z[:, i].mean():+.2f} | {z[:, i].std():.2f} |" for i, n in enumerate(SIX)],
    ]
    update_section("structure_null", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
