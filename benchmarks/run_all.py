"""Regenerate benchmarks/RESULTS.md in one run: the speed benchmarks one after another, each
in a fresh process, on one quiet machine.

    python benchmarks/run_all.py [--with-posterior]

Runs bench_steady_state (steady state, per beat, shooting, traceable gradients against
SciPy), bench_native (the native baseline and NativeRodas4), bench_native_derivatives (a
fit's Jacobian on the native tangents), bench_family, profile_step,
bench_fit, bench_lm_rule (LM's noise-floor stop on the shipped fits), bench_record (a
chained recording's modes), bench_gradients (the two derivative rules) and bench_cohort, in
that order;
with `--with-posterior` also bench_posterior (~20 min). Each writes its own section; this
script adds the "run" section (date, commit, machine, load, each script's wall time and
exit status), so every section it lists comes from the same run. A script that fails is
recorded as failed and the rest go on. The run starts from an empty compilation cache (a
temporary `CVSJAX_CACHE_DIR`), so first calls and compile times are those of a fresh install.
"""

from __future__ import annotations

import argparse
import datetime
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _results import update_section  # noqa: E402
from bench_steady_state import code_version, machine  # noqa: E402

SCRIPTS = ("bench_steady_state.py", "bench_native.py", "bench_native_derivatives.py",
           "bench_family.py", "profile_step.py",
           "bench_fit.py", "bench_lm_rule.py", "bench_record.py", "bench_gradients.py",
           "bench_cohort.py")  # fmt: skip
"""The solver-speed benchmarks, in the order they run."""


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--with-posterior", action="store_true", help="also bench_posterior (~20 min)")
    args = ap.parse_args()
    scripts = SCRIPTS + (("bench_posterior.py",) if args.with_posterior else ())
    version, started = code_version(), datetime.datetime.now()
    rows = []
    cache = tempfile.mkdtemp(prefix="cvsjax-bench-cache-")
    env = {**os.environ, "CVSJAX_CACHE_DIR": cache}
    for k, script in enumerate(scripts, 1):
        load = os.getloadavg()[0]
        print(f"[{k}/{len(scripts)}] {script} (load {load:.1f})", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call([sys.executable, os.path.join(HERE, script)], env=env)
        seconds = time.perf_counter() - t0
        rows.append(f"| {script} | {seconds / 60:.1f} | {load:.1f} | "
                    f"{'ok' if rc == 0 else f'failed (exit {rc})'} |")  # fmt: skip
        print(f"[{k}/{len(scripts)}] {script}: {seconds:.0f} s, exit {rc}", flush=True)
    text = "\n".join([
        "# This run (`python benchmarks/run_all.py`)",
        "",
        f"Started {started:%Y-%m-%d %H:%M}, cvsjax at {version}. Machine: {machine()}.",
        "The sections written by the scripts below come from this run, one script after",
        "another on an otherwise idle machine, from an empty compilation cache; the others",
        "(hand-written summaries, posterior and coverage unless listed) keep their own dates.",
        "",
        "| script | minutes | load at start | status |",
        "|---|---|---|---|",
        *rows,
    ])  # fmt: skip
    update_section("run", text)
    print(text)


if __name__ == "__main__":
    main()
