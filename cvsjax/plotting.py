"""Matplotlib figures: PV loops, pressures, aperture and flows (the paper's figures 4-11)."""

from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure

from .files import atomic_write

# The paper's convention: reference red dotted, new model blue solid.
REFERENCE_STYLE = dict(color="tab:red", linestyle=":", linewidth=2.0)
NEW_STYLE = dict(color="tab:blue", linestyle="-", linewidth=1.6)


def new_figure(nrows=1, ncols=1, **kwargs):
    """`(figure, axes)` outside pyplot (`fig.subplots` arguments; `figsize` too): the
    backend is left alone (a notebook's inline figures keep working) and nothing stays open."""
    fig = Figure(figsize=kwargs.pop("figsize", None))
    return fig, fig.subplots(nrows, ncols, **kwargs)


def save_figure(fig, path, dpi=120) -> None:
    """Write `fig` as PNG atomically (tight layout)."""
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format="png"))


def aperture_trace(sol) -> np.ndarray:
    """A_mt [cm^2]; for a Heaviside mitral valve, Amax while it carries flow, else 0."""
    if sol.params.mitral == "aperture":
        return sol["A_mt"]
    return np.where(sol["Q_mt"] > 1e-6, float(sol.params.Amax), 0.0)


def _pair(sol_ref, sol_new, labels, title, ylabel, xlabel, series):
    fig, ax = new_figure(figsize=(6.4, 4.6))
    for sol, label, style in (
        (sol_ref, labels[0], REFERENCE_STYLE),
        (sol_new, labels[1], NEW_STYLE),
    ):
        for x, y, suffix in series(sol):
            ax.plot(x, y, label=f"{label}{suffix}", **style)
    ax.set(title=title, xlabel=xlabel, ylabel=ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9)
    fig.tight_layout()
    return fig


def pv_loops(sol_ref, sol_new, labels, chamber="lv", title=None):
    """PV loops of two solutions, reference red dotted and new blue solid."""
    c = chamber.upper()
    return _pair(
        sol_ref, sol_new, labels, title or f"{c} pressure-volume loop", f"P_{chamber} [mmHg]",
        f"V_{chamber} [ml]", lambda s: [(s[f"V_{chamber}"], s[f"P_{chamber}"], "")],
    )  # fmt: skip


def pressures_across_mitral(sol_ref, sol_new, labels, title=None):
    """P_pu (green) and P_lv (black) over the beat; reference dotted, new solid."""
    fig, ax = new_figure(figsize=(6.4, 4.6))
    for sol, label, style in (
        (sol_ref, labels[0], REFERENCE_STYLE),
        (sol_new, labels[1], NEW_STYLE),
    ):
        for name, color in (("P_pu", "tab:green"), ("P_lv", "black")):
            ax.plot(sol.t, sol[name], label=f"{name}, {label}", **{**style, "color": color})
    ax.set(
        title=title or "Pressures across the mitral valve",
        xlabel="time in beat [s]",
        ylabel="pressure [mmHg]",
        ylim=(-5, 30),
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def mitral_area(sol_ref, sol_new, labels, title=None):
    """Mitral aperture area over the beat for two solutions."""
    return _pair(
        sol_ref, sol_new, labels, title or "Mitral valve aperture area", "A_mt [cm^2]",
        "time in beat [s]", lambda s: [(s.t, aperture_trace(s), "")],
    )  # fmt: skip


def transmitral_flow(sol_ref, sol_new, labels, title=None):
    """Transmitral flow Q_mt over the beat for two solutions."""
    fig = _pair(
        sol_ref, sol_new, labels, title or "Transmitral flow", "Q_mt [ml/s]", "time in beat [s]",
        lambda s: [(s.t, s["Q_mt"], "")],
    )  # fmt: skip
    fig.axes[0].axhline(0.0, color="k", linewidth=0.6)
    return fig


def single_pv_loop(sol, title):
    """LV and RV PV loops of one solution."""
    fig, axes = new_figure(1, 2, figsize=(10, 4.4))
    for ax, ch in zip(axes, ("lv", "rv")):
        ax.plot(sol[f"V_{ch}"], sol[f"P_{ch}"], **NEW_STYLE)
        ax.set(title=f"{ch.upper()} PV loop", xlabel=f"V_{ch} [ml]", ylabel=f"P_{ch} [mmHg]")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def paper_figures(solutions: dict, out_dir) -> list[str]:
    """Write fig04.png ... fig11.png from solutions of healthy_heaviside, healthy and imi."""
    hh, h, imi = solutions["healthy_heaviside"], solutions["healthy"], solutions["imi"]
    new = ("Heaviside mitral (previously validated)", "mitral dynamics (new)")
    dis = ("healthy", "IMI")
    figs = {
        "fig04": pv_loops(hh, h, new, "lv", "Fig. 4: LV PV loops, healthy valve"),
        "fig05": pv_loops(hh, h, new, "rv", "Fig. 5: RV PV loops, healthy valve"),
        "fig06": pressures_across_mitral(hh, h, new, "Fig. 6: P_pu and P_lv, healthy valve"),
        "fig07": mitral_area(hh, h, new, "Fig. 7: mitral aperture, healthy valve"),
        "fig08": transmitral_flow(hh, h, new, "Fig. 8: transmitral flow, healthy valve"),
        "fig09": mitral_area(h, imi, dis, "Fig. 9: mitral aperture, healthy vs IMI"),
        "fig10": pv_loops(h, imi, dis, "lv", "Fig. 10: LV PV loops, healthy vs IMI"),
        "fig11": transmitral_flow(h, imi, dis, "Fig. 11: transmitral flow, healthy vs IMI"),
    }
    paths = []
    for name, fig in figs.items():
        path = os.path.join(out_dir, f"{name}.png")
        save_figure(fig, path)
        paths.append(path)
    return paths
