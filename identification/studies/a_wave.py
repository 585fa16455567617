"""With and without a measured A wave: which valve and atrial parameters can be recovered?

The clinical question of the paper's next step (active atria): at the `imi_atria` point, the
local identifiability (`identification.studies.identifiability`, 2 % noise, 500 Hz, one beat) of
the atrial and mitral parameters and the LV elastance from P_lv, P_la (or P_pu), Q_mt and
A_mt (or echo alone: Q_mt and A_mt), with Q_mt's A wave measured or left out
(`a_wave_window`). One Jacobian through the steady state serves every row.
Run: `python -m identification.studies.a_wave [OUT.md]`.
"""

from __future__ import annotations

import sys

import cvsjax
from cvsjax.files import atomic_write_text
from identification.studies.identifiability import a_wave_window, observation_jacobian

NAMES = ("E_act_la", "E_pass_la", "AV_delay", "Ks", "omega", "D", "Amax", "dc", "Ees_lvf")
SETS = (
    ("P_lv", "P_la", "Q_mt", "A_mt"),
    ("P_lv", "P_pu", "Q_mt", "A_mt"),
    ("P_lv", "P_la", "Q_mt"),
    ("P_lv", "P_pu", "Q_mt"),
    ("Q_mt", "A_mt"),
)
"""Catheter and echo together, each pressure, without the area, and echo alone."""


def _cell(result, name):
    kind = result.kinds[name]
    if kind == "identifiable":
        return f"{100 * result.rel_stderr[name]:.2g} %"
    pairs = [c["identifiable"] for c in result.null_combinations
             if name in c["parameters"] and c["identifiable"]]  # fmt: skip
    return f"only {pairs[0]}" if pairs else ("correlated" if kind == "correlated" else "not")


def table(preset: str = "imi_atria", names=NAMES, sets=SETS) -> str:
    """The markdown table: one row per measurement set, with and without the A wave."""
    params = cvsjax.preset(preset)
    signals = tuple(dict.fromkeys(s for group in sets for s in group))
    sens = observation_jacobian(params, names, signals)
    lo, hi = a_wave_window(params)
    lines = [
        f"Relative standard errors at `{preset}` (2 % noise, 500 Hz, one beat); the A wave "
        f"left out = Q_mt's samples in {lo:.3f}-{hi:.3f} s (mod T).",
        "",
        "| measured | A wave | rank of " + f"{len(names)} | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    for group in sets:
        for without in (False, True):
            r = sens.identifiability(group, without_a_wave=without)
            cells = " | ".join(_cell(r, n) for n in names)
            lines.append(
                f"| {', '.join(group)} | {'no' if without else 'yes'} | {r.rank} | {cells} |"
            )
    return "\n".join(lines) + "\n"


__all__ = ["NAMES", "SETS", "table"]


if __name__ == "__main__":
    text = table()
    print(text)
    if len(sys.argv) > 1:
        atomic_write_text(sys.argv[1], text)
