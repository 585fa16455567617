"""Speed benchmark of cohorts: a 1024-member sweep (data/cohort_imi.toml, n = 1024), after compile.

    python benchmarks/bench_cohort.py [--n 1024] [--scipy-members 3] [--integrators ...]

Runs `identification.studies.cohort.run_sweep` on the TOML config below (IMI; Ks uniform,
Ees_lvf normal, dc log-uniform) into a temporary folder, after one warm-up chunk that compiles the
chunk function, once per integrator (`--integrators rodas4 native`), with lane refill (the
default chunks, `cohort.LANES_PER_DEVICE` lanes each) and without (chunks of as many members
as lanes, each running to its slowest member); and, as the baseline
measured in the same run, SciPy steady states of the first few members
(tests/reference_scipy.py, LSODA, exact law, rtol 1e-6, brute force), extrapolated to the
cohort. Writes the "cohort" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import tempfile
import time

import jax
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
import reference_scipy  # noqa: E402
from _results import update_section  # noqa: E402

import cvsjax  # noqa: E402
from identification.studies import cohort  # noqa: E402

CONFIG = """preset = "imi"
n = {n}
seed = 0
[parameters]
Ks = {{ dist = "uniform", low = 0.035, high = 0.065 }}
Ees_lvf = {{ dist = "normal", mean = 1.44, std = 0.15 }}
dc = {{ dist = "loguniform", low = 0.05, high = 0.4 }}
"""


def _timed_sweep(n, integrator, chunk_size=None):
    """(sweep seconds, chunk seconds, compile seconds, table, members, chunk, config) on
    `integrator`, in chunks of `chunk_size` members (default `cohort.default_chunk_size`)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "sweep.toml")
        with open(path, "w") as f:
            size = f"chunk_size = {chunk_size}\n" if chunk_size else ""
            f.write(f'integrator = "{integrator}"\n' + size + CONFIG.format(n=n))
        config = cohort.load_sweep_config(path)
        members = config.members()
        chunk = config.chunk_size or cohort.default_chunk_size(len(members))
        solver = cohort.cohort_solver(config.rtol, integrator=integrator)

        def one_chunk():
            t0 = time.perf_counter()
            cohort.simulate_cohort(config.base(), members.iloc[:chunk], chunk_size=chunk,
                                   progress=False, solver=solver)  # fmt: skip
            return time.perf_counter() - t0

        warm = one_chunk()
        t0 = time.perf_counter()
        table = cohort.run_sweep(path, os.path.join(tmp, "out"), progress=True)
        seconds = time.perf_counter() - t0
        # the first chunk's members again (NativeRodas4 integrates a single call's lanes:
        # the memory of converged lanes lasts one batched call)
        chunk_seconds = one_chunk()
    return seconds, chunk_seconds, warm - chunk_seconds, table, members, chunk, config


def _utilisation(table, chunk):
    """Beats the members needed over the beats their chunks ran, each chunk of `chunk` lanes
    as long as its slowest member: what a loop without refill uses (`simulate_cohort` without
    refill measures the same, `attrs["lane_utilisation"]`). The native path integrates a
    stopped lane no more (`cvsjax.solve.native`), so for it this is the share of the loop's
    iterations in which a lane still works."""
    beats = table.sort_values("member")["beats"].to_numpy()
    chunks = [beats[i : i + chunk] for i in range(0, len(beats), chunk)]
    return sum(c.sum() for c in chunks) / sum(chunk * c.max() for c in chunks)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1024)
    ap.add_argument("--scipy-members", type=int, default=3)
    ap.add_argument("--integrators", nargs="+", default=list(cohort.INTEGRATORS),
                    choices=cohort.INTEGRATORS)  # fmt: skip
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    lanes = cohort.LANES_PER_DEVICE * jax.device_count()
    ways = {"refill": None, "no refill": lanes}  # chunk sizes: the default, one fill of lanes
    runs = {(name, way): _timed_sweep(args.n, name, size)
            for name in args.integrators for way, size in ways.items()}  # fmt: skip
    load1 = os.getloadavg()[0]
    *_, table, members, chunk, config = runs[(args.integrators[0], "refill")]
    scipy_times, scipy_beats = [], []
    base = config.base()
    for i in range(args.scipy_members):
        p = cvsjax.with_values(base, **members.iloc[i].to_dict())
        t0 = time.perf_counter()
        _, beats = reference_scipy.reference_steady_state(
            p.to_dict(), np.asarray(cvsjax.initial_state(p)), max_beats=300, tol=1e-6,
            rtol=1e-6, atol=1e-6,
        )  # fmt: skip
        scipy_times.append(time.perf_counter() - t0)
        scipy_beats.append(beats)
    per_scipy = statistics.mean(scipy_times)
    scipy_total = per_scipy * len(members)
    label = {"rodas4": "Rodas4 (XLA)", "native": "NativeRodas4 (numba)"}
    rows, verdicts, notes = [], [], []
    for (name, way), (seconds, chunk_seconds, compile_s, tab, _, size, _) in runs.items():
        statuses = {s: int((tab["status"] == s).sum()) for s in cohort.STATUSES}
        retried = int(tab["detail"].str.contains("run again").sum())
        what = f"{label[name]}, {way} ({size} members a chunk, {min(size, lanes)} lanes)"
        rows += [
            (f"{what}: sweep, after compile (incl. checkpoints, CSV, figure)",
             f"{seconds:.1f}", f"{len(members) / seconds:.1f}"),
            (f"{what}: one chunk again", f"{chunk_seconds:.2f}", f"{size / chunk_seconds:.1f}"),
            (f"{what}: compile of the chunk function", f"{compile_s:.1f}", ""),
        ]  # fmt: skip
        if way == "refill":
            verdict = "met" if seconds < 20 else f"missed by {seconds / 20:.2f}x"
            verdicts.append(f"{label[name]} {seconds:.1f} s ({verdict})")
        notes.append(f"{what}: beats per member mean {tab['beats'].mean():.1f}, max "
                     f"{tab['beats'].max()}; lane utilisation measured "
                     f"{tab.attrs['lane_utilisation']:.2f} (chunks of {lanes} to their "
                     f"slowest: {_utilisation(tab, lanes):.2f}); run again at "
                     f"{cohort.RETRY_RTOL:g}: {retried}; statuses {statuses}; SciPy / it "
                     f"{scipy_total / seconds:.0f}x.")  # fmt: skip
    rows.append((f"SciPy LSODA brute force, {args.scipy_members} members, extrapolated",
                 f"{scipy_total:.0f}", f"{1 / per_scipy:.2f}"))  # fmt: skip
    lines = "\n".join(f"| {a} | {b} | {c} |" for a, b, c in rows)
    text = f"""## Cohorts: a {len(members)}-member sweep (`identification.studies.cohort.run_sweep`)

Lane utilisation: the beats the members needed over the lane-beats the chunks' loops ran
(`simulate_cohort`'s `attrs["lane_utilisation"]`); with refill a lane whose member stops
takes the chunk's next waiting member, without it each chunk runs as long as its slowest
member.

Run {datetime.date.today().isoformat()} by `python benchmarks/bench_cohort.py` on this
machine ({os.cpu_count()} cores, CPU, one JAX device). Config: IMI, Ks uniform
[0.035, 0.065], Ees_lvf normal (1.44, 0.15), dc log-uniform [0.05, 0.4]; smooth law, Anderson
steady state to 1e-6 from the base's steady state moved along its slope
(`cohort.predicted_start`), the cohort
tolerance rtol = atol = {cohort.COHORT_RTOL:g} (members not steady within
{cohort.FIRST_PASS_BEATS} beats run again at {cohort.RETRY_RTOL:g}), metrics from 1001 samples;
each integrator (the sweep's `integrator` key) in turn, with refill ({chunk} members a chunk,
{lanes} lanes) and without ({lanes} members a chunk). Load
average (1 min) at start / end: {load0:.1f} / {load1:.1f}.

| what | seconds | members per second |
|---|---|---|
{lines}

{chr(10).join(notes)}
SciPy beats per member {", ".join(map(str, scipy_beats))}.
Target: under 20 s after compile: {"; ".join(verdicts)}.
"""
    print(text)
    update_section("cohort", text)


if __name__ == "__main__":
    main()
