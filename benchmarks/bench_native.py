"""Speed benchmark: cvsjax's smooth law against the same equations compiled natively (numba).

    python benchmarks/bench_native.py [--repeats N] [--presets imi healthy] [--cpu K]

The native baseline is cvsjax/solve/native.py (`cvsjax.NativeRodas4`): the same vector field
(tested equal to cvsjax's to 1e-11, tests/test_native.py), an analytic Jacobian, and the same
Rodas4 as cvsjax/solve/rosenbrock.py in one compiled loop (no Python call per step). Timed in
the same run, after compilation, median of N: one beat from the steady state (ms per beat, steps,
us per step, error against a tight reference), the steady state by brute force and by
Anderson (seconds, beats), and the SciPy reference of bench_steady_state.py (exact law,
LSODA, brute force) for the ratios. A second native baseline is SUNDIALS CVODE (BDF,
scikit-sundae) on the same compiled vector field and Jacobian (`native.beat_cvode`): one beat
at a range of tolerances, and brute force at the tolerance where its beat is as accurate as
Rodas4's at 1e-6. Writes the `native` section of benchmarks/RESULTS.md (`--output`
elsewhere). Needs the `bench` extra (numba, scikit-sundae).
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import sys
import time
import timeit

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _pin(cpus):
    """Pin this process (and the threads XLA starts later) to `cpus` before JAX starts."""
    if cpus:
        os.sched_setaffinity(0, set(range(cpus)))


if __name__ == "__main__":  # before jax is imported: XLA sizes its thread pool at start
    _pin(int(sys.argv[sys.argv.index("--cpu") + 1]) if "--cpu" in sys.argv else 0)

import jax  # noqa: E402
import numpy as np  # noqa: E402

import cvsjax  # noqa: E402
from cvsjax.solve.integrate import beat  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "tests"))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
from _results import RESULTS, update_section  # noqa: E402
from bench_steady_state import code_version, machine, time_scipy  # noqa: E402

from cvsjax.solve import native  # noqa: E402

TOL = 1e-6  # steady state; the integrators' rtol = atol unless stated
RTOLS = (1e-5, 1e-6, 1e-7)
REF_RTOL = 1e-11
CVODE_RTOLS = (1e-6, 1e-7, 1e-8, 1e-9, 1e-10)


def _median_time(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def _error(y, ref):
    """max over the states of |y - ref| / (|ref| + 1) (as bench_steady_state's per-beat table)."""
    return float(np.max(np.abs(np.asarray(y) - ref) / (np.abs(ref) + 1.0)))


def per_beat(name, y0, repeats):
    """One beat from `y0`: native and cvsjax Rodas4 at each rtol, errors against native 1e-11."""
    params = cvsjax.preset(name)
    model = native.Model(params.to_dict())
    ref, _, _ = native.beat(model, y0, REF_RTOL, REF_RTOL, max_steps=10**6)
    rows = []
    for rtol in RTOLS:
        native.beat(model, y0, rtol, rtol)
        t_n, (y_n, steps_n, _) = _median_time(lambda r=rtol: native.beat(model, y0, r, r), repeats)
        row = dict(rtol=rtol, native=(t_n, steps_n, _error(y_n, ref)))
        for who, kind in (("cvsjax", cvsjax.Rodas4), ("NativeRodas4", cvsjax.NativeRodas4)):
            solver = kind(rtol=rtol, atol=rtol)
            fn = jax.jit(lambda y, s=solver: beat(params, y, valve_law="smooth", solver=s,
                                                  n_points=2))  # fmt: skip
            jax.block_until_ready(fn(y0))
            t_j, out = _median_time(lambda f=fn: f(y0), repeats)
            row[who] = (t_j, int(out.steps), _error(out.y_end, ref))
        rows.append(row)
        print(name, rows[-1], flush=True)
    tight = jax.jit(lambda y: beat(params, y, valve_law="smooth", n_points=2,
                                   solver=cvsjax.Rodas4(rtol=1e-10, atol=1e-10)))(y0)  # fmt: skip
    return rows, _error(tight.y_end, ref)


def per_beat_cvode(name, y0, repeats):
    """One beat from `y0` by CVODE at each of CVODE_RTOLS, errors against native 1e-11."""
    model = native.Model(cvsjax.preset(name).to_dict())
    ref, _, _ = native.beat(model, y0, REF_RTOL, REF_RTOL, max_steps=10**6)
    native.beat_cvode(model, y0)  # compiles the callbacks
    yp, (sc, walls, valves, cfg) = np.zeros(model.n), model.args
    call = lambda: native._field_into(0.3, y0, yp, sc, walls, valves, cfg)  # noqa: E731
    per_call = min(timeit.repeat(call, number=2000, repeat=5)) / 2000
    rows = []
    for rtol in CVODE_RTOLS:
        t, (y, steps, evals, ok) = _median_time(
            lambda r=rtol: native.beat_cvode(model, y0, r, r), repeats
        )
        rows.append(dict(rtol=rtol, seconds=t, steps=steps, evals=evals, error=_error(y, ref)))
        print(name, "cvode", rows[-1], flush=True)
    return rows, per_call


def cvode_brute(model, y0, tol, rtol, max_beats=300, min_beats=2):
    """CVODE beat by beat until a beat changes its start by < `tol` (as native's brute force,
    one Python call per beat): (that start state, beats, total steps, converged)."""
    y, steps = np.asarray(y0, np.float64), 0
    for k in range(1, max_beats + 1):
        y1, s, _, ok = native.beat_cvode(model, y, rtol, rtol)
        steps += s
        if not ok:
            return y, k, steps, False
        if native.state_change(model, y, y1) < tol and k >= min_beats:
            return y, k, steps, True
        y = y1
    return y, max_beats, steps, False


def equal_accuracy(cvode_rows, rodas_error):
    """The first (loosest) CVODE row at least as accurate as `rodas_error`, else the last."""
    return next((r for r in cvode_rows if r["error"] <= rodas_error), cvode_rows[-1])


def steady_cvode(name, rtol, repeats):
    """Seconds to the steady state by CVODE brute force at `rtol` (the steady tol is TOL)."""
    params = cvsjax.preset(name)
    model = native.Model(params.to_dict())
    y0 = np.asarray(cvsjax.initial_state(params))
    t, (y, beats, steps, ok) = _median_time(lambda: cvode_brute(model, y0, TOL, rtol), repeats)
    return dict(seconds=t, beats=beats, steps=steps / beats, ok=ok, y=y, rtol=rtol)


def steady(name, repeats):
    """Seconds to the steady state, native and cvsjax, brute force and Anderson."""
    params = cvsjax.preset(name)
    model = native.Model(params.to_dict())
    y0 = np.asarray(cvsjax.initial_state(params))
    out = {}
    for method in ("brute", "anderson"):
        run = getattr(native, f"steady_state_{method}")
        run(model, y0, tol=TOL, max_beats=1)  # compile
        t, (y, beats, steps, ok) = _median_time(lambda r=run: r(model, y0, tol=TOL), repeats)
        out["native", method] = dict(seconds=t, beats=beats, steps=steps / beats, ok=ok, y=y)
        for who, kind in (("cvsjax", cvsjax.Rodas4), ("NativeRodas4", cvsjax.NativeRodas4)):
            solver = kind(rtol=TOL, atol=TOL)
            sim = lambda m=method, s=solver: cvsjax.simulate(  # noqa: E731
                params, method=m, tol=TOL, solver=s, n_points=2
            )
            sim()  # compiles (max_beats is static in the Anderson loop: warm up the same call)
            sols = [sim() for _ in range(repeats)]
            s = sols[-1]
            out[who, method] = dict(
                seconds=statistics.median(x.seconds for x in sols), beats=s.beats,
                steps=s.steps_per_beat, ok=s.result == "converged", y=np.asarray(s.y_start),
            )  # fmt: skip
        print(name, method, {k: v["seconds"] for k, v in out.items()}, flush=True)
    return out


def _sundae_version():
    from importlib.metadata import version

    return version("scikit-sundae")


def section(results, args, load):
    lines = [
        "# Native baseline: the smooth law in numba against cvsjax (benchmarks/bench_native.py)",
        "",
        f"Generated by `python benchmarks/bench_native.py --repeats {args.repeats}"
        f"{f' --cpu {args.cpu}' if args.cpu else ''}` on "
        f"{datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}, cvsjax at {code_version()}; "
        f"numba {native.numba.__version__}, scikit-sundae {_sundae_version()}.",
        f"Machine: {machine()}. Load average (1 min) at start / end: {load[0]:.1f} / "
        f"{load[1]:.1f}; {'pinned to ' + str(args.cpu) + ' core(s)' if args.cpu else 'not pinned'}"
        " (the native code is single-threaded; XLA's CPU runtime uses every core it may).",
        "",
        "Native: cvsjax/solve/native.py, cvsjax's smooth vector field with an analytic",
        "Jacobian and cvsjax's Rodas4 (same coefficients, error norm, controller and step",
        "count), one compiled loop per beat (brute force: per steady state); tested equal to",
        "cvsjax (right-hand side to 1e-11, brute-force steady state to 1e-7, same beats).",
        "cvsjax: `cvsjax.solve.integrate.beat` jitted, `cvsjax.simulate` (`Solution.seconds`), "
        "with",
        "the XLA `Rodas4` (cvsjax) and with `NativeRodas4` (the native loop behind one",
        "`jax.pure_callback` per beat).",
        f"Median of {args.repeats} after compilation. Error: max over the states of",
        "|y(T) - y_ref(T)| / (|y_ref| + 1), y_ref the native beat at rtol = atol = 1e-11.",
        "",
        "## One beat from the steady state",
        "",
        "| preset | rtol | native ms | native steps | native us/step | native error | "
        "cvsjax ms | cvsjax steps | cvsjax us/step | cvsjax error | cvsjax / native | "
        "NativeRodas4 ms | NativeRodas4 / native |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        for row in r["beat"]:
            (tn, sn, en), (tj, sj, ej) = row["native"], row["cvsjax"]
            tc = row["NativeRodas4"][0]
            lines.append(
                f"| {name} | {row['rtol']:.0e} | {1e3 * tn:.2f} | {sn} | {1e6 * tn / sn:.1f} | "
                f"{en:.1e} | {1e3 * tj:.1f} | {sj} | {1e6 * tj / sj:.1f} | {ej:.1e} | "
                f"{tj / tn:.1f} | {1e3 * tc:.2f} | {tc / tn:.2f} |"
            )
    lines += [
        "",
        "Both run the same method on the same equations, so equal tolerance is equal",
        "accuracy (the errors above agree); cvsjax at rtol 1e-10 against the native",
        "reference: " + ", ".join(f"{n} {r['tight']:.0e}" for n, r in results.items()) + ".",
        "",
        f"## Steady state (tol = rtol = atol = {TOL:g}, from `cvsjax.initial_state`)",
        "",
        "| preset | what | seconds | beats | steps/beat | SciPy / it | converged |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        s, sp = r["steady"], r["scipy"]
        lines.append(f"| {name} | SciPy LSODA, exact law, brute force | {sp['seconds']:.2f} | "
                     f"{sp['beats']} | {sp['steps']} | 1.0 | |")  # fmt: skip
        for (who, method), v in s.items():
            lines.append(
                f"| {name} | {who} {method} | {v['seconds']:.3f} | {v['beats']} | "
                f"{v['steps']:.0f} | {sp['seconds'] / v['seconds']:.1f} | {v['ok']} |"
            )
        beats_a = s["cvsjax", "anderson"]["beats"]
        cv = r["cvode"]["steady"]
        for who, v in (("native", s["native", "brute"]), (f"CVODE (rtol {cv['rtol']:.0e})", cv)):
            if who != "native":
                lines.append(
                    f"| {name} | {who} brute force | {v['seconds']:.3f} | {v['beats']} | "
                    f"{v['steps']:.0f} | {sp['seconds'] / v['seconds']:.1f} | {v['ok']} |"
                )
            at_anderson = v["seconds"] / v["beats"] * beats_a
            lines.append(
                f"| {name} | {who} at cvsjax's Anderson beats ({beats_a} x its brute-force "
                f"s/beat) | {at_anderson:.3f} | {beats_a} | | "
                f"{sp['seconds'] / at_anderson:.1f} | |"
            )
    lines += ["", "Differences of the steady states (max over the states, ml, ml/s, cm^2):"]
    for name, r in results.items():
        s = r["steady"]
        d_b = np.max(np.abs(s["native", "brute"]["y"] - s["cvsjax", "brute"]["y"]))
        d_a = np.max(np.abs(s["native", "anderson"]["y"] - s["cvsjax", "anderson"]["y"]))
        d_c = np.max(np.abs(r["cvode"]["steady"]["y"] - s["cvsjax", "brute"]["y"]))
        lines.append(
            f"{name}: native - cvsjax brute force {d_b:.1e}, Anderson {d_a:.1e}; "
            f"CVODE - cvsjax brute force {d_c:.1e}."
        )
    lines += [
        "",
        "## SUNDIALS CVODE, a second native baseline",
        "",
        "`native.beat_cvode`: CVODE (SUNDIALS, through scikit-sundae; BDF orders 1-5, Newton",
        "with a dense LU) on the same numba vector field and analytic Jacobian, each",
        "evaluation a Python call into compiled code. One beat from the steady state; error as",
        "above. Ratios: the time of NativeRodas4 and of XLA Rodas4 at rtol 1e-6 (the first",
        "table) over CVODE's at each rtol.",
        "",
        "| preset | rtol | CVODE ms | steps | f evaluations | us/step | error | "
        "NativeRodas4 (1e-6) / CVODE | cvsjax (1e-6) / CVODE |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        at6 = next(row for row in r["beat"] if row["rtol"] == 1e-6)
        for c in r["cvode"]["beat"]:
            lines.append(
                f"| {name} | {c['rtol']:.0e} | {1e3 * c['seconds']:.2f} | {c['steps']} | "
                f"{c['evals']} | {1e6 * c['seconds'] / c['steps']:.1f} | {c['error']:.1e} | "
                f"{at6['NativeRodas4'][0] / c['seconds']:.2f} | "
                f"{at6['cvsjax'][0] / c['seconds']:.2f} |"
            )
    calls = ", ".join(f"{n} {1e6 * r['cvode']['per_call']:.2f} us" for n, r in results.items())
    lines += ["", f"One f evaluation called from Python, as CVODE calls it: {calls}.", ""]
    for name, r in results.items():
        at6, eq = next(row for row in r["beat"] if row["rtol"] == 1e-6), r["cvode"]["equal"]
        lines.append(
            f"{name} at equal accuracy: CVODE needs rtol {eq['rtol']:.0e} (error "
            f"{eq['error']:.1e}, {1e3 * eq['seconds']:.2f} ms) for NativeRodas4's error at 1e-6 "
            f"({at6['NativeRodas4'][2]:.1e}, {1e3 * at6['NativeRodas4'][0]:.2f} ms): "
            f"NativeRodas4 {at6['NativeRodas4'][0] / eq['seconds']:.2f}x, XLA Rodas4 "
            f"{at6['cvsjax'][0] / eq['seconds']:.2f}x CVODE's time."
        )
    return "\n".join(lines) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per case (median)")
    ap.add_argument("--presets", nargs="+", default=["imi", "healthy"])
    ap.add_argument("--cpu", type=int, default=0, help="pin the process to this many cores")
    ap.add_argument("--output", default=RESULTS)
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    results = {}
    for name in args.presets:
        st = steady(name, args.repeats)
        rows, tight = per_beat(name, st["cvsjax", "brute"]["y"], args.repeats)
        cvode_rows, per_call = per_beat_cvode(name, st["cvsjax", "brute"]["y"], args.repeats)
        at6 = next(row for row in rows if row["rtol"] == 1e-6)
        equal = equal_accuracy(cvode_rows, at6["NativeRodas4"][2])
        cvode = dict(beat=cvode_rows, equal=equal, per_call=per_call,
                     steady=steady_cvode(name, equal["rtol"], args.repeats))  # fmt: skip
        results[name] = dict(steady=st, beat=rows, tight=tight, cvode=cvode,
                             scipy=time_scipy(name, args.repeats))  # fmt: skip
    text = section(results, args, (load0, os.getloadavg()[0]))
    print(text)
    update_section("native", text, args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
