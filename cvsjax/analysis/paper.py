"""The numbers Paeme et al. 2011 report, and cvsjax's values of the same quantities."""

from __future__ import annotations

import numpy as np

from ..model.metrics import PV_EVENTS

# (case, metric, paper value, unit). Timings are times within the beat [s].
PAPER_VALUES = (
    ("healthy", "t_mv_open", 0.589, "s"),
    ("healthy", "t_A_max", 0.666, "s"),
    ("healthy", "t_mv_close", 0.921, "s"),
    ("healthy", "mv_open_duration", 0.332, "s"),
    ("healthy", "Q_mt_peak", 569.7, "ml/s"),
    ("healthy", "ESV", 47.47, "ml"),
    ("healthy", "SV", 79.43, "ml"),
    ("imi", "ESV", 83.20, "ml"),
    ("imi", "SV", 92.80, "ml"),
)
# Mean errors of the new (healthy) against the Heaviside PV loop at its four corners,
# (P [mmHg], V [ml]); the paper does not name the corners, we take them in the order
# mitral closure, aortic opening, aortic closure, mitral opening.
PAPER_CORNER_ERRORS = ((0.0, 0.000), (-0.01, 1.176), (0.0, 0.130), (0.0, 0.0))


def open_duration(m: dict, period: float) -> float:
    """Time the mitral valve is open in a beat [s]."""
    return float(np.mod(m["t_mv_close"] - m["t_mv_open"], period))


def comparison_rows(metrics_by_case: dict, periods: dict) -> list[dict]:
    """Rows `case, metric, paper, cvsjax, unit` for every number the paper reports."""
    rows = []
    for case, name, paper, unit in PAPER_VALUES:
        m = metrics_by_case[case]
        ours = open_duration(m, periods[case]) if name == "mv_open_duration" else m[name]
        rows.append(dict(case=case, metric=name, paper=paper, cvsjax=ours, unit=unit))
    new, ref = (
        metrics_by_case["healthy"]["pv_corners"],
        metrics_by_case["healthy_heaviside"]["pv_corners"],
    )
    for event, (dp, dv) in zip(PV_EVENTS, PAPER_CORNER_ERRORS):
        for q, paper, unit in (("P_lv", dp, "mmHg"), ("V_lv", dv, "ml")):
            rows.append(dict(
                case="healthy_vs_heaviside", metric=f"d{q}_{event}", paper=paper,
                cvsjax=new[event][q] - ref[event][q], unit=unit,
            ))  # fmt: skip
    return rows


def format_table(rows: list[dict]) -> str:
    """The comparison as an aligned text table."""
    lines = [f"{'case':22s} {'metric':18s} {'paper':>10s} {'cvsjax':>10s}  unit"]
    for r in rows:
        lines.append(
            f"{r['case']:22s} {r['metric']:18s} {r['paper']:10.4g} {r['cvsjax']:10.4g}  {r['unit']}"
        )
    return "\n".join(lines)


__all__ = [
    "PAPER_VALUES", "PAPER_CORNER_ERRORS", "open_duration", "comparison_rows", "format_table",
]  # fmt: skip
