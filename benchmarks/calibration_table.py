"""The calibration table of docs/calibration.md: the presets of docs/model.md section 11
against the targets of 11.4 (exact law, 1 ms samples), and each aperture valve's kinetics.

    python benchmarks/calibration_table.py            # print the tables (markdown)
    python benchmarks/calibration_table.py --update   # and write them into docs/calibration.md

About 2-4 minutes on a laptop CPU (three configurations to compile).
"""

from __future__ import annotations

import argparse
import os
import re
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import cvsjax  # noqa: E402
from cvsjax.analysis import targets  # noqa: E402
from cvsjax.files import atomic_write_text  # noqa: E402
from cvsjax.model.metrics import aperture_kinetics  # noqa: E402
from cvsjax.model.options import VALVES  # noqa: E402
from cvsjax.model.valves import law_of  # noqa: E402

PRESETS = ("healthy_atria", "imi_atria", "healthy_dynamic_valves", "healthy_mynard")
DOC = os.path.join(ROOT, "docs", "calibration.md")
MARK = "<!-- calibration-table -->", "<!-- /calibration-table -->"


def _simulate(name):
    sys.stderr.write(f"{name} ...\n")
    return cvsjax.simulate(cvsjax.preset(name), valve_law="exact", n_points=1001, throw=True)


def kinetics_table(sols) -> str:
    """Opening, rapid closing, closing from 90 % [ms] and regurgitant fraction per aperture
    valve other than the mitral."""
    lines = ["| preset | valve | opening [ms] | closing [ms] | closing from 90 % [ms] | "
             "regurgitant fraction |", "|---|---|---|---|---|---|"]  # fmt: skip
    for name, sol in sols.items():
        m = cvsjax.metrics(sol)
        for v in VALVES[1:]:
            if not law_of(sol.params, v).moving_area:
                continue
            k = aperture_kinetics(sol.t, sol.traces, sol.params, v)
            lines.append(f"| {name} | {v} | {1e3 * k['opening']:.1f} | {1e3 * k['closing']:.1f} "
                         f"| {1e3 * k['closing_from_90']:.1f} | "
                         f"{m[f'regurgitant_fraction_{v}']:.4f} |")  # fmt: skip
    return "\n".join(lines)


def tables() -> str:
    reference = cvsjax.metrics(_simulate("healthy"))
    sols = {name: _simulate(name) for name in PRESETS}
    rows = {name: targets.target_table(sol, reference) for name, sol in sols.items()}
    return targets.format_table(rows) + "\n\n" + kinetics_table(sols)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--update", action="store_true", help=f"write the tables into {DOC}")
    args = ap.parse_args(argv)
    text = tables()
    print(text)
    if args.update:
        doc = open(DOC).read()
        pattern = re.escape(MARK[0]) + ".*?" + re.escape(MARK[1])
        new = f"{MARK[0]}\n{text}\n{MARK[1]}"
        atomic_write_text(DOC, re.sub(pattern, lambda _: new, doc, flags=re.S))
    return 0


if __name__ == "__main__":
    sys.exit(main())
