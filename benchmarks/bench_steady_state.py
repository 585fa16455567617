"""Speed benchmark: time to periodic steady state, cvsjax (both valve laws) vs the SciPy reference.

    python benchmarks/bench_steady_state.py [--repeats N] [--quick] [--method brute|anderson]

For each preset and valve law: median wall time of `cvsjax.simulate` after compilation, the
compile time of the beat function (jax AOT lower + compile in a fresh subprocess, so no cache
is warm), beats and solver steps per beat; and for each preset the SciPy reference of the same
equations (tests/reference_scipy.py, LSODA, exact law) from the same start state at the same
tolerances. Prints a table and writes benchmarks/RESULTS.md (atomically).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import jax
import numpy as np

import cvsjax
from cvsjax.solve.integrate import compiled_beat
from cvsjax.solve.solver import default_solver, with_tolerance

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests"))
import reference_scipy  # noqa: E402
from _results import update_section  # noqa: E402

PRESETS = ("smith2004", "healthy_heaviside", "healthy", "imi")
QUICK_PRESETS = ("healthy", "imi")
LAWS = ("exact", "smooth")
TOL = dict(tol=1e-6, rtol=1e-6, atol=1e-6)  # steady state; integrator (both sides)
MAX_BEATS = 300


def solver(law):
    """The law's integrator at the benchmark's tolerances."""
    return with_tolerance(default_solver(law), TOL["rtol"], TOL["atol"])


def steady_kw(law):
    return dict(tol=TOL["tol"], solver=solver(law))


METHOD: dict = {}  # {"method": ...} when cvsjax.simulate has a steady-state method argument


def simulate(name, law):
    return cvsjax.simulate(cvsjax.preset(name), valve_law=law, max_beats=MAX_BEATS,
                           **steady_kw(law), **METHOD)  # fmt: skip


def time_cvsjax(name, law, repeats):
    """Median beat-loop wall time after a one-beat warm-up call (which compiles)."""
    cvsjax.simulate(cvsjax.preset(name), valve_law=law, max_beats=1, **steady_kw(law), **METHOD)
    sols = [simulate(name, law) for _ in range(repeats)]
    times = [s.seconds for s in sols]
    s = sols[-1]
    return dict(
        seconds=statistics.median(times),
        runs=times,
        beats=s.beats,
        steps=s.steps_per_beat,
        segments=s.segments_per_beat,
        result=f"{s.result} ({getattr(s, 'method', 'brute')})",
    )


def compile_in_process(name, law):
    """Lower and compile the beat function as `simulate` would call it (run in a subprocess)."""
    p = cvsjax.preset(name)
    smoothing = cvsjax.Smoothing() if law == "smooth" else None
    t0 = time.perf_counter()
    lowered = compiled_beat.lower(p, smoothing, cvsjax.initial_state(p), solver(law), law, 1001)
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    return dict(lower=t1 - t0, compile=t2 - t1)


def time_compile(name, law):
    """Trace + XLA compile time of the beat function in a fresh Python process (cold caches)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env[cvsjax.CACHE_ENV] = "off"  # cvsjax's persistent cache would answer the compilation
    out = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--compile-only", name, law],
        capture_output=True,
        text=True,
        check=True,
        env=env,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def time_scipy(name, repeats):
    """Median time of reference_steady_state (LSODA) and the steps of one more beat from it."""
    params = cvsjax.preset(name).to_dict()
    y0 = np.asarray(cvsjax.initial_state(cvsjax.preset(name)))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        y, beats = reference_scipy.reference_steady_state(params, y0, max_beats=MAX_BEATS, **TOL)
        times.append(time.perf_counter() - t0)
    _, _, info = reference_scipy.reference_beat_info(
        params, y, rtol=TOL["rtol"], atol=TOL["atol"], method="LSODA"
    )
    return dict(
        seconds=statistics.median(times),
        runs=times,
        beats=beats,
        steps=info["steps"],
        nfev=info["nfev"],
        segments=info["segments"],
    )


def code_version():
    def git(*a):
        return subprocess.run(["git", "-C", ROOT, *a], capture_output=True, text=True).stdout

    dirty = " (cvsjax/ has uncommitted changes)" if git("status", "--porcelain", "cvsjax") else ""
    return f"commit {git('rev-parse', '--short', 'HEAD').strip() or 'unknown'}{dirty}"


def machine():
    cpu = "unknown"
    with open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    import diffrax
    import jax
    import scipy

    return (
        f"{cpu}, {os.cpu_count()} cores; Python {platform.python_version()}, "
        f"jax {jax.__version__} ({jax.default_backend()}), diffrax {diffrax.__version__}, "
        f"SciPy {scipy.__version__}, NumPy {np.__version__}"
    )


HEADER = (
    "| preset | law | cvsjax s (median) | runs s | compile s | beats | steps/beat | "
    "segments/beat | result | SciPy s (median) | SciPy beats | SciPy steps/beat | "
    "SciPy / cvsjax |"
)


def table(rows):
    lines = [HEADER, "|" + "---|" * (HEADER.count("|") - 1)]
    for r in rows:
        j, c, s = r["cvsjax"], r["compile"], r["scipy"]
        lines.append(
            f"| {r['preset']} | {r['law']} | {j['seconds']:.2f} | "
            f"{', '.join(f'{t:.2f}' for t in j['runs'])} | {c['lower'] + c['compile']:.1f} | "
            f"{j['beats']} | {j['steps']} | {j['segments']} | {j['result']} | "
            f"{s['seconds']:.2f} | {s['beats']} | {s['steps']} | "
            f"{s['seconds'] / j['seconds']:.2f} |"
        )
    return "\n".join(lines)


def observations(rows, method):
    """Figures derived from this run, then what they mean."""

    def us_per_step(t, beats, steps):
        return 1e6 * t / (beats * steps)

    per = {
        law: [
            us_per_step(r["cvsjax"]["seconds"], r["cvsjax"]["beats"], r["cvsjax"]["steps"])
            for r in rows
            if r["law"] == law
        ]
        for law in LAWS
    }
    sp = [
        us_per_step(r["scipy"]["seconds"], r["scipy"]["beats"], r["scipy"]["steps"])
        for r in rows
        if r["law"] == LAWS[0]
    ]
    ratios = {
        law: [r["scipy"]["seconds"] / r["cvsjax"]["seconds"] for r in rows if r["law"] == law]
        for law in LAWS
    }
    comp = [r["compile"]["lower"] + r["compile"]["compile"] for r in rows]
    rng = lambda xs, f: f"{f.format(min(xs))}-{f.format(max(xs))}"  # noqa: E731
    t = {law: sum(r["cvsjax"]["seconds"] for r in rows if r["law"] == law) for law in LAWS}
    fast, slow = sorted(LAWS, key=t.get)
    steps = {law: [r["cvsjax"]["steps"] for r in rows if r["law"] == law] for law in LAWS}
    spread = {
        law: max(
            max(r["cvsjax"]["runs"]) / min(r["cvsjax"]["runs"]) for r in rows if r["law"] == law
        )
        for law in LAWS
    }
    spread["scipy"] = max(max(r["scipy"]["runs"]) / min(r["scipy"]["runs"]) for r in rows)
    beats = [r["cvsjax"]["beats"] for r in rows] + [r["scipy"]["beats"] for r in rows]
    if method == "brute":
        beats_note = f"""Both are brute force, beat by beat to a change < 1e-6: {rng(beats, "{}")}
  beats, set by the model's slowest beat-to-beat mode, not by the integrator. The beat count
  is the largest factor left: accelerating the beat map (`--method anderson` where cvsjax has
  it; see /work/shared/NUMERICS.md) needs ~15 beat-equivalents."""
    else:
        cb = [r["cvsjax"]["beats"] for r in rows]
        beats_note = f"""cvsjax used `{method}` ({rng(cb, "{}")} beat-equivalents), SciPy brute
  force ({rng([r["scipy"]["beats"] for r in rows], "{}")} beats): the ratio mixes the steady-state
  algorithm with the integrator; run `--method brute` for a like-for-like comparison."""
    return f"""\
Figures from this run: SciPy / cvsjax time ratio {rng(ratios["exact"], "{:.1f}")} for the
exact law and {rng(ratios["smooth"], "{:.1f}")} for the smooth law; cost per solver step
(time / (beats x steps per beat)) {rng(per["exact"], "{:.0f}")} us for cvsjax exact,
{rng(per["smooth"], "{:.0f}")} us for cvsjax smooth, {rng(sp, "{:.0f}")} us for SciPy LSODA;
compile time {rng(comp, "{:.1f}")} s per configuration.

- {beats_note}
- Within a beat, cvsjax's time is its solver steps, both laws on Rodas4 (`cvsjax.solve.rosenbrock`,
  one Jacobian and one 12x12 inverse per step, no Newton iterations); the exact law in ~9
  event segments, each event located by bisection on the event step's continuous extension.
  Steps per beat: exact {rng(steps["exact"], "{}")}, smooth {rng(steps["smooth"], "{}")} (the
  smooth law's steep gates, aperture width 5e-5 cm^2, cost steps). Summed
  over the presets, the {fast} law was {t[slow] / t[fast]:.1f}x faster than the {slow} law.
  The per-beat table below compares the integrators at equal tolerance and accuracy.
- SciPy LSODA runs on Python floats with an analytic Jacobian (see the cost per step
  above). Its step counts are accepted steps only (len(sol.t) - 1); cvsjax counts
  accepted and rejected steps.
- `anderson` runs as one compiled loop (no host round trip per beat); `brute` dispatches
  one compiled beat per beat, a round trip that is small next to the steps of a beat.
- This is a shared 2-core machine: timings are noisy, ~1.5x in general, so read ratios within
  a factor 1.5 as equal. Largest max/min over the runs of one case in this run: exact
  {spread["exact"]:.2f}, smooth {spread["smooth"]:.2f}, SciPy {spread["scipy"]:.2f}. Compile
  time is paid once per process and configuration.
"""


GRAD_NAMES = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
BATCH_SIZES = (1, 64, 256, 1024)
INTEGRATOR_CASES = (
    ("exact", "kvaerno5"), ("exact", "rodas4"), ("smooth", "kvaerno5"), ("smooth", "rodas4"),
)  # fmt: skip


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0, out


def per_beat_section(repeats):
    """One beat from the IMI steady state per (law, integrator, rtol): time, steps, error."""
    from cvsjax.solve.integrate import beat

    p = cvsjax.preset("imi")
    y0 = simulate("imi", "exact").y_start
    lines = [
        "## One beat: integrators at equal tolerance and at equal accuracy (IMI)",
        "",
        "One beat from the IMI steady state, `cvsjax.solve.integrate.beat` jitted, median of "
        f"{repeats} after compilation. Error: max over the states of |y(T) - y_ref(T)| / "
        "(|y_ref| + 1) against the same law and integrator at rtol = atol = 1e-10.",
        "",
        "| law | integrator | rtol | ms per beat | steps per beat | us per step | error |",
        "|---|---|---|---|---|---|---|",
    ]
    for law, integrator in INTEGRATOR_CASES:
        smoothing = cvsjax.Smoothing() if law == "smooth" else None

        def run(rtol, law=law, integrator=integrator, smoothing=smoothing):
            kind = cvsjax.Rodas4 if integrator == "rodas4" else cvsjax.Kvaerno5
            cfg = kind(rtol=rtol, atol=rtol)
            fn = jax.jit(lambda y: beat(p, y, valve_law=law, smoothing=smoothing, solver=cfg,
                                        n_points=2))  # fmt: skip
            return fn

        ref = run(1e-10)(y0).y_end
        for rtol in (1e-5, 1e-6, 1e-7):
            fn = run(rtol)
            _, out = _timed(fn, y0)
            t = statistics.median(_timed(fn, y0)[0] for _ in range(repeats))
            steps = int(out.steps)
            err = float(np.max(np.abs(out.y_end - ref) / (np.abs(ref) + 1.0)))
            lines.append(
                f"| {law} | {integrator} | {rtol:.0e} | {1e3 * t:.1f} | {steps} | "
                f"{1e6 * t / steps:.0f} | {err:.1e} |"
            )
            print(lines[-1], flush=True)
    lines += [
        "",
        "Rodas4 is the default of both laws: at equal tolerance it is faster than Kvaerno5",
        "per beat and far more accurate (its error estimate is pessimistic), so faster still",
        "at equal accuracy (compare Rodas4 at 1e-5 with Kvaerno5 at 1e-6). Its forward-mode",
        "derivatives also match finite differences of the beat map to ~3e-6 at rtol 1e-6,",
        "where diffrax's Kvaerno5 (`ForwardMode`) is off by ~1 % (one-off check of the 12x12",
        "beat-map Jacobian against central differences at rtol 1e-10, 2026-12-14). The exact",
        "law's events on Rodas4 are located by bisection on the event step's continuous",
        "extension (`cvsjax.solve.rosenbrock.solve(event=...)`); Kvaerno5's by diffrax.",
    ]
    return "\n".join(lines) + "\n"


def shooting_section(repeats):
    """Newton shooting (`steady.periodic_state`) after 4 plain beats, smooth law."""
    from cvsjax.solve.steady import periodic_state

    lines = [
        "## Newton shooting (smooth law)",
        "",
        "`cvsjax.solve.steady.periodic_state` (Newton on the 11 free states, Jacobian of the beat "
        "map",
        "by `jax.jacfwd` through one Rodas4 beat) from 4 plain beats, stopped at a Newton step",
        f"< 1e-7 relative; median of {repeats} after compilation. One Newton iteration costs a",
        "beat with 11 tangents.",
        "",
        "| preset | seconds | Newton iterations | converged |",
        "|---|---|---|---|",
    ]
    for name in QUICK_PRESETS:
        p = cvsjax.preset(name)

        def run(p=p):
            t0 = time.perf_counter()
            sol = cvsjax.simulate(p, method="brute", max_beats=4, tol=0.0, n_points=2)
            y, it, ok = periodic_state(p, sol.y_start, tol=1e-7)
            jax.block_until_ready(y)
            return time.perf_counter() - t0, it, ok

        run()
        runs = [run() for _ in range(repeats)]
        t = statistics.median(r[0] for r in runs)
        lines.append(f"| {name} | {t:.2f} | {runs[-1][1]} | {runs[-1][2]} |")
        print(lines[-1], flush=True)
    return "\n".join(lines) + "\n"


def traceable_section(repeats):
    """Compile, forward and gradient time of `steady.steady_state`, and vmapped throughput."""
    import jax.numpy as jnp

    from cvsjax.model.metrics import beat_metrics
    from cvsjax.solve.integrate import beat
    from cvsjax.solve.steady import steady_state

    base = cvsjax.preset("imi")

    def esv(theta):
        q = cvsjax.with_values(base, **dict(zip(GRAD_NAMES, theta)))
        b = beat(q, steady_state(q, tol=1e-6).y_start)
        return beat_metrics(q, b.ts, b.trace)["ESV"]

    def esv_public(theta):  # the front door: simulate's traced path (steady_beat)
        q = cvsjax.with_values(base, **dict(zip(GRAD_NAMES, theta)))
        return cvsjax.metrics(cvsjax.simulate(q, tol=1e-6))["ESV"]

    theta = jnp.array([float(getattr(base, n)) for n in GRAD_NAMES])
    fwd, grad = jax.jit(esv), jax.jit(jax.jacfwd(esv))
    fwd_public, reverse = jax.jit(esv_public), jax.jit(jax.grad(esv_public))
    c_fwd, _ = _timed(fwd, theta)
    c_grad, _ = _timed(grad, theta)
    c_reverse, _ = _timed(reverse, theta)
    _timed(fwd_public, theta)
    t_fwd = statistics.median(_timed(fwd, theta)[0] for _ in range(repeats))
    t_grad = statistics.median(_timed(grad, theta)[0] for _ in range(repeats))
    t_fwd_public = statistics.median(_timed(fwd_public, theta)[0] for _ in range(repeats))
    t_reverse = statistics.median(_timed(reverse, theta)[0] for _ in range(repeats))
    lines = [
        "## Traceable steady state (`cvsjax.solve.steady.steady_state`, IMI, smooth law)",
        "",
        "ESV at the steady state (Anderson in one `lax.while_loop`, then one saved beat), and",
        "its forward-mode gradient with respect to 6 parameters "
        f"({', '.join(GRAD_NAMES)}) through the implicit-function-theorem rule.",
        "",
        "| quantity | seconds |",
        "|---|---|",
        f"| first call of forward (compile + run) | {c_fwd:.1f} |",
        f"| first call of gradient (compile + run) | {c_grad:.1f} |",
        f"| forward, median of {repeats} | {t_fwd:.2f} |",
        f"| gradient (6 parameters), median of {repeats} | {t_grad:.2f} |",
        f"| gradient / forward | {t_grad / t_fwd:.2f} |",
        f"| (gradient - forward) / forward | {(t_grad - t_fwd) / t_fwd:.2f} |",
        f"| first call of reverse mode, `jax.grad` through `simulate` (compile + run) "
        f"| {c_reverse:.1f} |",
        f"| forward through `simulate` (1001 samples), median of {repeats} | {t_fwd_public:.2f} |",
        f"| reverse mode (6 parameters), median of {repeats} | {t_reverse:.2f} |",
        f"| (reverse - forward) / forward | {(t_reverse - t_fwd_public) / t_fwd_public:.2f} |",
        "",
        "Reverse mode transposes the same rule: the Jacobian in the 6 parameters is taken in",
        "forward mode from the primal values, so `jax.grad` costs what `jax.jacfwd` costs.",
        "",
        "The gradient includes the forward steady state. Its extra cost is one beat from y*",
        "with 17 tangents (the 11 of dPhi/dz and 6 of dPhi/dtheta, in one pass), plus the",
        "metric beat with 6 (here a separate `beat`; through `simulate` it is the same pass):",
        "forward mode through Rodas4 also differentiates the Jacobian inside each step",
        "(second derivatives of the vector field). docs/numerics.md section 6.",
        "",
        "Vmapped batches (smooth law, Rodas4; IMI with Ks, Ees_lvf and dc drawn uniformly",
        "within +-30 %): `jax.jit(jax.vmap(steady_state))`, one run each after compilation",
        "(compile time per batch shape in the last column). Every lane of a batch runs until",
        "the slowest has converged, and each beat until its slowest lane has finished.",
        "",
        "| batch | seconds | steady states per second | all converged | compile s |",
        "|---|---|---|---|---|",
    ]
    solve = jax.jit(jax.vmap(lambda p: steady_state(p)))  # a SteadyState of batched fields
    rng = np.random.default_rng(0)
    for n in BATCH_SIZES:
        vals = {
            k: float(getattr(base, k)) * rng.uniform(0.7, 1.3, n) for k in ("Ks", "Ees_lvf", "dc")
        }
        members = [cvsjax.with_values(base, **{k: v[i] for k, v in vals.items()}) for i in range(n)]
        batch = jax.tree.map(lambda *xs: jnp.stack(xs), *members)
        t0 = time.perf_counter()
        compiled = solve.lower(batch).compile()
        compile_s = time.perf_counter() - t0
        t, out = _timed(compiled, batch)
        done = bool(np.all(out.converged))
        lines.append(f"| {n} | {t:.2f} | {n / t:.2f} | {done} | {compile_s:.1f} |")
        print(lines[-1], flush=True)
    return "\n".join(lines) + "\n"


def write_results(sections, args, path, load, version, extra=""):
    text = (
        f"""# Steady-state speed benchmark

Generated by `python benchmarks/bench_steady_state.py{" --quick" if args.quick else ""} \
--repeats {args.repeats} --method {args.method}` on \
{datetime.datetime.now().strftime("%Y-%m-%d %H:%M")}, cvsjax at {version}.

Machine: {machine()}. Load average (1 min) at start / end of the run: {load[0]:.1f} / \
{load[1]:.1f} (other work shares this machine).

Task: from Smith's start state (`cvsjax.initial_state`) to a start-of-beat state that one beat
changes by < 1e-6 (`state_change`; max {MAX_BEATS} beats), rtol = atol = 1e-6. cvsjax:
`cvsjax.simulate`, time = `Solution.seconds` (steady-state loop), median of {args.repeats}
runs after compilation; compile = trace + XLA compile of the beat function
(`compiled_beat.lower(...).compile()`) in a fresh process.
SciPy: `tests/reference_scipy.py` `reference_steady_state` (exact law, LSODA), median of
{args.repeats} runs; its steps per beat are from one more beat (`reference_beat_info`) from the
returned state. The SciPy columns repeat on every row of a preset.

"""
        + "\n".join(
            f"## cvsjax steady-state method `{m}`\n\n{table(rows)}\n\n### Observations\n\n"
            f"{observations(rows, m)}"
            for m, rows in sections
        )
        + ("\n" + extra if extra else "")
    )
    update_section("steady_state", text, path)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per case (median)")
    ap.add_argument("--quick", action="store_true", help="1 run, presets healthy and imi only")
    ap.add_argument("--compile-only", nargs=2, metavar=("PRESET", "LAW"), help=argparse.SUPPRESS)
    ap.add_argument(
        "--method",
        default="both",
        choices=("both", "brute", "anderson"),
        help="cvsjax steady-state method(s) to time (SciPy is brute force)",
    )
    ap.add_argument("--output", default=os.path.join(ROOT, "benchmarks", "RESULTS.md"))
    args = ap.parse_args()
    if args.compile_only:
        print(json.dumps(compile_in_process(*args.compile_only)))
        return
    if args.quick:
        args.repeats = 1
    methods = ("brute", "anderson") if args.method == "both" else (args.method,)
    presets = QUICK_PRESETS if args.quick else PRESETS
    load0 = os.getloadavg()[0]
    scipy_res, comp = {}, {}
    for name in presets:
        scipy_res[name] = time_scipy(name, args.repeats)
        print(f"{name}: SciPy {scipy_res[name]['seconds']:.2f} s", flush=True)
        for law in LAWS:
            comp[name, law] = time_compile(name, law)
    sections = []
    for method in methods:
        METHOD["method"] = method
        rows = []
        for name in presets:
            for law in LAWS:
                res = time_cvsjax(name, law, args.repeats)
                rows.append(
                    dict(
                        preset=name,
                        law=law,
                        cvsjax=res,
                        compile=comp[name, law],
                        scipy=scipy_res[name],
                    )
                )
                print(
                    f"{name} {law} {method}: {res['seconds']:.2f} s, {res['beats']} beats",
                    flush=True,
                )
        print(table(rows))
        sections.append((method, rows))
    extra = per_beat_section(args.repeats)
    if not args.quick:
        extra += "\n" + shooting_section(args.repeats) + "\n" + traceable_section(args.repeats)
    write_results(sections, args, args.output, (load0, os.getloadavg()[0]), code_version(), extra)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
