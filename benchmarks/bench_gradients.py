"""Which derivative rule is cheaper, per use: Rodas4's derivative of its own scheme (the
Jacobian inside each step differentiated: second derivatives of the vector field) against
ROS34PW2's forward sensitivity equations integrated with each step's own stage matrix
(first derivatives only, a W-method of order 3), both at the default rtol = atol = 1e-6.

    python benchmarks/bench_gradients.py [--repeats N]

For the IMI patient of the README (data/imi_a_noisy.csv, six parameters), in one process
pinned to one core: the forward steady state and, per use,
- a fit's Jacobian per iteration (`Problem.residuals_and_jacobian`, forward mode), which is
  also a posterior's gradient (`identification.bayes.nuts` contracts it with the residuals): from
  the model's initial state (a first iteration) and from the steady state at the same
  parameters (every later iteration: Levenberg-Marquardt asks for the Jacobian where its
  residuals call has just found the steady state, and passes that as the warm start),
- reverse mode: `jax.grad` of ESV through `cvsjax.simulate` (the steady beat's rule),
- a sensitivity table (`identification.studies.sensitivity.local`, metrics and waveforms),
each timed (median of N after the first call) and its error against the same quantity by
Rodas4 at rtol 1e-10 and steady states to 1e-10 (relative, in the Frobenius norm). Writes
the "gradients" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import cvsjax  # noqa: E402

cvsjax.pin_to_one_core()  # before JAX starts: one solve runs at its one-core speed

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from _results import update_section  # noqa: E402
from bench_steady_state import code_version, machine  # noqa: E402

from cvsjax.io.data import load_csv  # noqa: E402
from identification.fitting.problem import prepare  # noqa: E402
from identification.studies.sensitivity import local  # noqa: E402

SIX = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
RULES = {
    "Rodas4 (derivative of the scheme)": cvsjax.Rodas4(),
    "ROS34PW2 (first-order sensitivities)": cvsjax.Ros34PW2(),
}
REFERENCE = cvsjax.Rodas4(rtol=1e-10, atol=1e-10)


def _median(fn, repeats):
    """Median seconds of `repeats` calls after a first one (NaN, no call, for 0)."""
    if not repeats:
        return float("nan")
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _relative(x, ref):
    x, ref = np.asarray(x), np.asarray(ref)
    return float(np.linalg.norm(x - ref) / np.linalg.norm(ref))


def measure(solver, repeats, tol=1e-6):
    """Seconds and results of each use with the integrator `solver`, steady states to
    `tol`."""
    data = load_csv(os.path.join(ROOT, "data", "imi_a_noisy.csv"))
    setup = prepare(data, cvsjax.preset("imi"), SIX, solver=solver, tol=tol)
    problem, obs, u = setup.problem, setup.observations, jnp.asarray(setup.u0)
    y0, smoothing = jnp.asarray(setup.y0), cvsjax.Smoothing()
    steady = jax.jit(lambda u: problem.steady_state(u, y0, smoothing).y_start)
    residuals = jax.jit(lambda u: problem.residuals(u, y0, obs, smoothing)[0])
    jacobian = jax.jit(lambda u, y: problem.residuals_and_jacobian(u, y, obs, smoothing)[1])
    params = cvsjax.preset("imi")
    theta = jnp.array([float(getattr(params, n)) for n in SIX])

    def esv(theta):
        q = cvsjax.with_values(params, **dict(zip(SIX, theta)))
        return cvsjax.metrics(cvsjax.simulate(q, solver=solver, tol=tol))["ESV"]

    gradient = jax.jit(jax.grad(esv))
    out = {
        "steady state": (_median(lambda: steady(u), repeats), None),
        "residuals (steady state + sampled beat)": (_median(lambda: residuals(u), repeats), None),
        "fit Jacobian (forward mode; a posterior's gradient)": (
            _median(lambda: jacobian(u, y0), repeats),
            jacobian(u, y0),
        ),
        "jax.grad of ESV through simulate (reverse mode)": (
            _median(lambda: gradient(theta), repeats),
            gradient(theta),
        ),
    }
    y_star = steady(u)  # as Levenberg-Marquardt passes it: the residuals' steady state
    out["fit Jacobian at the iteration's steady state (every iteration after the first)"] = (
        _median(lambda: jacobian(u, y_star), repeats),
        jacobian(u, y_star),
    )
    table = lambda: local(params, SIX, solver=solver, tol=tol)[0].to_numpy()  # noqa: E731
    out["sensitivity table"] = (_median(table, repeats), table())
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    started, load0 = datetime.datetime.now(), os.getloadavg()[0]
    reference = measure(REFERENCE, 0, tol=1e-10)  # values only
    results = {name: measure(solver, args.repeats) for name, solver in RULES.items()}
    names = list(RULES)
    head = "| use | " + " | ".join(f"{n}: s | error" for n in names) + " |"
    rows = [head, "|---|" + "---|---|" * len(names)]
    steady = {n: results[n]["steady state"][0] for n in names}
    for use in reference:
        cells = []
        for n in names:
            seconds, value = results[n][use]
            error = "" if value is None else f"{_relative(value, reference[use][1]):.1e}"
            ratio = f" ({seconds / steady[n]:.2f}x)" if use != "steady state" else ""
            cells.append(f"{seconds:.3f}{ratio} | {error}")
        rows.append(f"| {use} | " + " | ".join(cells) + " |")
    text = "\n".join([
        "## Derivative rules (`python benchmarks/bench_gradients.py`)",
        "",
        f"Generated on {started:%Y-%m-%d %H:%M}, cvsjax at {code_version()}; machine: "
        f"{machine()}; load at start / end {load0:.1f} / {os.getloadavg()[0]:.1f}; one core.",
        "",
        "IMI patient data/imi_a_noisy.csv, six parameters (" + ", ".join(SIX) + "), from the",
        "fit's start (the model's initial state, as a first iteration). Each use by each",
        f"integrator at rtol = atol = 1e-6: seconds (median of {args.repeats} after the first",
        "call; in brackets, over that integrator's steady state) and the relative error",
        "(Frobenius norm) against the same quantity by Rodas4 at rtol 1e-10 (steady states",
        "to tol 1e-10).",
        "",
        *rows,
    ])  # fmt: skip
    update_section("gradients", text)
    print(text)


if __name__ == "__main__":
    main()
