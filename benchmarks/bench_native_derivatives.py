"""Speed benchmark: a fit's Jacobian through the steady state, on the native integrator's own
tangents against the XLA Rodas4's, beside the forward steady states and SciPy.

    python benchmarks/bench_native_derivatives.py [--repeats N] [--presets imi healthy_atria]
        [--cpu K]

Timed in the same run, after compilation, median of N, per preset: the steady state from the
start state (`cvsjax.steady_state`, NativeRodas4 and Rodas4), and a fit's Jacobian: `jax.jacfwd`
of the steady beat sampled at 100 times (`cvsjax.solve.steady.steady_beat`) with respect to
the six parameters of the README's fit (Ks, omega, D, Amax, dc, Ees_lvf), from the steady
state as the guess (as in a fit's iteration: the steady state again, then the fixed point's
derivative, one beat carrying the n - 1 + 6 tangents). The SciPy reference steady state of
bench_steady_state.py (exact law, LSODA) gives the ratios. Writes the `native_derivatives`
section of benchmarks/RESULTS.md (`--output` elsewhere). Needs the `native` extra.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

if __name__ == "__main__":  # before jax is imported: XLA sizes its thread pool at start
    if "--cpu" in sys.argv:
        os.sched_setaffinity(0, set(range(int(sys.argv[sys.argv.index("--cpu") + 1]))))

import dataclasses  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import cvsjax  # noqa: E402
from cvsjax.solve.steady import steady_beat  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
from _results import RESULTS, update_section  # noqa: E402
from bench_native import _median_time  # noqa: E402
from bench_steady_state import code_version, machine, time_scipy  # noqa: E402

FIT_NAMES = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
SAMPLES = 100
TARGET = 1.5
"""A fit's Jacobian on the native path: at most 1.5x a native forward steady state."""


def _median(fn, repeats):
    """(median seconds, last output) of `fn()` after one call that compiles."""
    jax.block_until_ready(fn())
    return _median_time(fn, repeats)


def measure(name, repeats):
    params = cvsjax.preset(name)
    y0 = cvsjax.initial_state(params)
    ts = jnp.linspace(0.0, float(params.period), SAMPLES + 1)[:-1]
    theta = jnp.array([float(getattr(params, n)) for n in FIT_NAMES])
    row = {"preset": name}
    jacobians = {}
    for label, solver in (("native", cvsjax.NativeRodas4()), ("xla", cvsjax.Rodas4())):
        steady = jax.jit(lambda p, y, s=solver: cvsjax.steady_state(p, y, solver=s).y_start)
        seconds, y_star = _median(lambda: steady(params, y0), repeats)
        row[f"steady_{label}"] = seconds

        def trace(th, guess, s=solver):
            p = dataclasses.replace(params, **{n: th[i] for i, n in enumerate(FIT_NAMES)})
            return steady_beat(p, guess, solver=s, ts=ts)[1].trace

        jac = jax.jit(jax.jacfwd(trace))
        row[f"jacobian_{label}"], jacobians[label] = _median(lambda: jac(theta, y_star), repeats)
    a, b = np.asarray(jacobians["native"]), np.asarray(jacobians["xla"])
    cols = a.reshape(-1, len(FIT_NAMES)), b.reshape(-1, len(FIT_NAMES))
    row["agreement"] = float(np.max(np.abs(cols[0] - cols[1]).max(0) / np.abs(cols[1]).max(0)))
    row["scipy"] = time_scipy(name, max(1, repeats // 2))["seconds"]
    return row


def section(rows, args) -> str:
    lines = [
        "# A fit's Jacobian on the native integrator's tangents "
        "(`python benchmarks/bench_native_derivatives.py`)",
        "",
        f"Generated on {datetime.datetime.now():%Y-%m-%d %H:%M} on {machine()}, this process "
        f"on {len(os.sched_getaffinity(0))} of them, {code_version()}; median of {args.repeats} "
        "after compilation. The Jacobian: `jax.jacfwd` of the steady beat sampled at "
        f"{SAMPLES} times with respect to {', '.join(FIT_NAMES)}, from the steady state as "
        "the guess (a fit's iteration). Target: the native Jacobian <= "
        f"{TARGET:g}x the native forward steady state.",
        "",
        "| preset | steady native s | steady XLA s | Jacobian native s | Jacobian XLA s | "
        "native Jacobian / native steady | XLA / native Jacobian | SciPy steady s | "
        "SciPy / native Jacobian | native vs XLA Jacobian |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = r["jacobian_native"] / r["steady_native"]
        lines.append(
            f"| {r['preset']} | {r['steady_native']:.3f} | {r['steady_xla']:.3f} | "
            f"{r['jacobian_native']:.3f} | {r['jacobian_xla']:.3f} | {ratio:.2f} "
            f"({'met' if ratio <= TARGET else f'missed by {ratio / TARGET:.2f}x'}) | "
            f"{r['jacobian_xla'] / r['jacobian_native']:.2f} | {r['scipy']:.2f} | "
            f"{r['scipy'] / r['jacobian_native']:.1f} | {r['agreement']:.1e} |"
        )
    lines += [
        "",
        "The native tangents are the exact derivative of the discrete Rodas4 steps with the "
        "step sizes held (cvsjax/solve/native.py `_tangent_step`), as the XLA Rodas4's: the "
        "last column is their largest column-wise difference relative to the column's size.",
    ]
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--presets", nargs="+", default=["imi", "healthy_atria"])
    ap.add_argument("--cpu", type=int, default=0, help="run on the first K cores")
    ap.add_argument("--output", default=RESULTS)
    args = ap.parse_args()
    rows = []
    for name in args.presets:
        rows.append(measure(name, args.repeats))
        print(rows[-1], flush=True)
    text = section(rows, args)
    update_section("native_derivatives", text, args.output)
    print(text)


if __name__ == "__main__":
    main()
