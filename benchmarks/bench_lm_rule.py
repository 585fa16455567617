"""Levenberg-Marquardt's noise-floor stop measured on every shipped fit: with and without it.

    python benchmarks/bench_lm_rule.py

Each shipped synthetic record (data/*.csv with a truth, the README's and data/README.md's
commands: the six parameters, or the atria preset's five) is fitted twice in this process
from the preset's values: with `levenberg_marquardt.NOISE_FLOOR` as shipped, and with the
rule switched off (the loop as it was: it stops on a small step, a flat loss or a tiny
predicted reduction only). Reported: iterations, time, and the largest difference of the
estimates in units of their standard errors (the rule must keep it below 0.1). Writes the
"lm_noise_floor" section of benchmarks/RESULTS.md.
"""

from __future__ import annotations

import datetime
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
from _results import update_section  # noqa: E402

import cvsjax  # noqa: E402
import identification.fitting.levenberg_marquardt as lm  # noqa: E402
from cvsjax.io.data import load_csv  # noqa: E402
from identification.fitting.fit import fit  # noqa: E402

SIX = ("Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
FITS = (
    ("imi_a_noisy", "imi", SIX),
    ("imi_b_noisy", "imi", SIX),
    ("imi_a_noisy_no_area", "imi", SIX),
    ("imi_atria_noisy", "imi_atria", ("E_act_la", "AV_delay", "Ks", "dc", "Ees_lvf")),
)


def once(name, preset, names, floor):
    lm.NOISE_FLOOR = floor
    data = load_csv(os.path.join(ROOT, "data", f"{name}.csv"))
    t0 = time.perf_counter()
    res = fit(data, cvsjax.preset(preset), names, progress=False)
    return res, time.perf_counter() - t0


def main():
    shipped = lm.NOISE_FLOOR
    rows = []
    for name, preset, names in FITS:
        once(name, preset, names, shipped)  # compiles
        new, t_new = once(name, preset, names, shipped)
        old, t_old = once(name, preset, names, -float("inf"))
        diff = max(abs(new.estimates[n] - old.estimates[n]) / old.stderr[n] for n in names)
        rows.append(f"| {name} | {old.iterations} | {t_old:.1f} | {new.iterations} | "
                    f"{t_new:.1f} | {diff:.3f} | {new.result} |")  # fmt: skip
        print(rows[-1], flush=True)
    lm.NOISE_FLOOR = shipped
    lines = [
        "# Levenberg-Marquardt's noise-floor stop (`python benchmarks/bench_lm_rule.py`)",
        "",
        f"Generated on {datetime.datetime.now():%Y-%m-%d %H:%M} (2-core machine, warm: each fit "
        "compiled once before it is timed). The rule: stop when a rejected trial lost less "
        f"than {shipped:g} of the loss and more than the step predicted it would gain.",
        "",
        "| record | iterations without | s without | iterations with | s with | "
        "largest difference / stderr | result with |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]
    update_section("lm_noise_floor", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
