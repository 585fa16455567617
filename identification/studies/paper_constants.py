"""Which unstated constants of Paeme 2011 bring the model nearest to the paper's numbers?

    python -m identification.studies.paper_constants [--out DIR]

The paper does not state R_sys, R_pul or the stressed volume V_total (docs/model.md sections 8
and 10), and its Ks unit is ambiguous. This fits R_sys, V_total and Ks of the `healthy`
preset to the paper's healthy scalar results (ESV, SV, peak transmitral flow; 2 % sigma
each) through `identification.fitting.fit.fit` on scalar observations alone, then simulates healthy
and IMI (`imi` with the same three constants) with the exact law at the fitted constants
and prints paper / preset / fitted values, including the valve timings, which have no
derivative and were not fitted. Writes DIR/paper_study.json and DIR/paper_study.md.
"""

from __future__ import annotations

import argparse
import json
import os

import cvsjax
from cvsjax.analysis.paper import PAPER_VALUES
from cvsjax.files import atomic_write_text
from cvsjax.io.data import scalar_dataset
from identification.fitting.fit import fit

CONSTANTS = ("R_sys", "V_total", "Ks")
FITTED_TO = ("ESV", "SV", "Q_mt_peak")
REPORTED = ("ESV", "SV", "Q_mt_peak", "t_mv_open", "t_A_max", "t_mv_close")


def _paper(case, metric):
    return next(v for c, m, v, _ in PAPER_VALUES if (c, m) == (case, metric))


def run(out=None):
    healthy = cvsjax.preset("healthy")
    obs = {m: _paper("healthy", m) for m in FITTED_TO}
    data = scalar_dataset({**obs, "HR": float(healthy.HR)}, "Paeme 2011, healthy")
    result = fit(data, healthy, CONSTANTS, fit_shift=False, max_iter=40)
    fitted = {n: result.estimates[n] for n in CONSTANTS}
    rows = []
    for case in ("healthy", "imi"):
        preset = cvsjax.preset(case)
        for label, params in (("preset", preset), ("fitted", cvsjax.with_values(preset, **fitted))):
            sol = cvsjax.simulate(params, valve_law="exact")
            m = cvsjax.metrics(sol)
            for metric in REPORTED if case == "healthy" else ("ESV", "SV"):
                rows.append(
                    dict(
                        case=case,
                        metric=metric,
                        paper=_paper(case, metric),
                        constants=label,
                        cvsjax=m[metric],
                    )
                )
    table = [
        "| case | metric | paper | preset constants | fitted constants |",
        "|---|---|---|---|---|",
    ]
    for case, metric in dict.fromkeys((r["case"], r["metric"]) for r in rows):
        v = {
            r["constants"]: r["cvsjax"] for r in rows if (r["case"], r["metric"]) == (case, metric)
        }
        table.append(f"| {case} | {metric} | {_paper(case, metric):.4g} | {v['preset']:.4g} | "
                     f"{v['fitted']:.4g} |")  # fmt: skip
    consts = ", ".join(
        f"{n} {float(getattr(healthy, n)):.4g} -> {fitted[n]:.4g} {cvsjax.UNITS[n]}"
        for n in CONSTANTS
    )
    text = (f"Fitted to the paper's healthy {', '.join(FITTED_TO)} (smooth law): {consts}; "
            f"converged {result.converged} in {result.iterations} iterations.\n\n"
            + "\n".join(table) + "\n")  # fmt: skip
    print(text)
    if out:
        os.makedirs(out, exist_ok=True)
        atomic_write_text(os.path.join(out, "paper_study.md"), text)
        summary = json.dumps({"fitted": fitted, "rows": rows}, indent=2) + "\n"
        atomic_write_text(os.path.join(out, "paper_study.json"), summary)
    return fitted, rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="folder for paper_study.json and paper_study.md")
    run(ap.parse_args().out)


__all__ = ["CONSTANTS", "FITTED_TO", "REPORTED", "run", "main"]


if __name__ == "__main__":
    main()
