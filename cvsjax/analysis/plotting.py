"""Matplotlib figures: PV loops, pressures, aperture and flows (the paper's figures 4-11),
and the model family's (docs/model.md section 11): atrial filling, the LA loop, valve areas."""

from __future__ import annotations

import os

import numpy as np
from matplotlib.figure import Figure

from ..files import atomic_write
from ..model.chambers import chambers_of
from ..model.metrics import event_metrics, has_valve_metrics
from ..model.options import VALVE_OPTIONS, VALVES
from ..model.valves import law_of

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
    return valve_area(sol, "mt")


def valve_area(sol, valve) -> np.ndarray:
    """A_v [cm^2] of valve `valve` (mt, av, tc, pv) over the beat, as its law draws it
    (`ValveLaw.area`): an aperture's A_v; a Smith (Heaviside) valve's open/closed state,
    its Amax (`Amax`, `Amax_av`, ...) while it carries flow (Q_v > 1e-6 ml/s), else 0."""
    return law_of(sol.params, valve).area(valve, sol, sol.params)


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


# --- The model family (docs/model.md section 11): active atria and aperture valves ---------

LA_COLOR, LV_COLOR, AO_COLOR = "tab:green", "black", "tab:red"
A_WAVE_LEVEL = float(np.exp(-2.0))
"""The atrial activation at +-2 sigma of its pulse (sigma = 1/sqrt(2 B_a)): the a-wave
window of docs/model.md 11.3, shaded as atrial systole."""


FILLING_MARKS = ("t_mv_open", "t_mv_close", "t_E_peak", "t_A_peak", "E_peak", "A_peak")


def filling_marks(sol) -> dict:
    """Mitral opening and closing and the E and A waves of a beat with active atria, as
    `cvsjax.model.metrics.event_metrics` locates them: t_mv_open, t_mv_close,
    t_E_peak, t_A_peak [s, mod T], E_peak, A_peak [ml/s]; NaN where there is none (no A
    wave without atrial contraction or when the waves merge)."""
    ev = event_metrics(sol.t, sol.traces, sol.params, sol.valve_law, sol.smoothing)
    return {k: float(ev.get(k, np.nan)) for k in FILLING_MARKS}


def family_start(sol) -> float:
    """Where the family's time axes start [s]: at the peak of P_lv, in mid-ejection, when
    every valve is fully open or closed; diastole, with the A wave across tau = 0, and every
    valve's opening and closing then lie in one piece of the axis."""
    return float(sol.t[int(np.argmax(np.asarray(sol["P_lv"])[:-1]))])


def _cyclic(sol, start):
    """(sample indices, times [s]) of one beat from `start` to `start + T`: times past T
    belong to the next beat (the periodic steady state repeats)."""
    t = np.asarray(sol.t)[:-1]
    period = float(sol.t[-1])
    i0 = int(np.searchsorted(t, start % period))
    idx = np.r_[np.arange(i0, len(t)), np.arange(0, i0 + 1)]
    return idx, np.r_[t[i0:], t[: i0 + 1] + period]


def _unwrap(time, start, period):
    """A time within the beat [s] on the axis that starts at `start`."""
    return start + (time - start) % period


def _time_label(start):
    return f"time in beat [s] (from {start:.2f} s; past T the next beat)"


def _atrial_systole(ax, sol, idx, x):
    """Shade where the atrial activation is above `A_WAVE_LEVEL` (if the atria contract)."""
    if float(sol.params.E_act_la) == 0:
        return
    on = np.asarray(sol["e_a"])[idx] >= A_WAVE_LEVEL
    ax.fill_between(x, 0, 1, where=on, transform=ax.get_xaxis_transform(), color="tab:orange",
                    alpha=0.12, linewidth=0, label="atrial systole (+-2 sigma)")  # fmt: skip


def atrial_filling(sol, title=None, marks=None):
    """LA and LV pressures [mmHg] over one beat with the transmitral flow Q_mt [ml/s] below
    on the same time axis: the E and A peaks marked, mitral opening (MO) and closure (MC)
    as vertical lines, atrial systole shaded. Needs active atria. `marks`: those of
    `filling_marks` (computed if not given)."""
    m = marks or filling_marks(sol)
    start, period = family_start(sol), float(sol.t[-1])
    idx, x = _cyclic(sol, start)
    fig, (top, bottom) = new_figure(2, 1, sharex=True, figsize=(7.6, 6.4),
                                    gridspec_kw={"height_ratios": [1.2, 1.0]})  # fmt: skip
    p_la, p_lv, q = (np.asarray(sol[n])[idx] for n in ("P_la", "P_lv", "Q_mt"))
    top.plot(x, p_la, color=LA_COLOR, linewidth=1.8, label="P_la")
    top.plot(x, p_lv, color=LV_COLOR, linewidth=1.4, label=f"P_lv (peak {p_lv.max():.0f})")
    low = min(p_la.min(), p_lv.min()) - 1.0
    top.set(ylabel="pressure [mmHg]", ylim=(low, max(2.5 * p_la.max(), 10.0)))
    bottom.plot(x, q, color="tab:blue", linewidth=1.6, label="Q_mt")
    bottom.axhline(0.0, color="k", linewidth=0.6)
    bottom.set(xlabel=_time_label(start), ylabel="Q_mt [ml/s]", xlim=(x[0], x[-1]))
    for ax in (top, bottom):
        _atrial_systole(ax, sol, idx, x)
        for key, label in (("t_mv_open", "MO"), ("t_mv_close", "MC")):
            if np.isfinite(m[key]):
                ax.axvline(_unwrap(m[key], start, period), color="grey", linestyle="--",
                           linewidth=0.9)  # fmt: skip
                if ax is top:
                    ax.text(_unwrap(m[key], start, period), 0.97, f" {label}", ha="left",
                            va="top", transform=ax.get_xaxis_transform(), fontsize=9)  # fmt: skip
        ax.grid(alpha=0.3)
    for wave in ("E", "A"):
        if np.isfinite(m[f"t_{wave}_peak"]):
            tx = _unwrap(m[f"t_{wave}_peak"], start, period)
            bottom.plot(tx, m[f"{wave}_peak"], "o", color="tab:blue", markersize=6)
            bottom.annotate(f"{wave} {m[f'{wave}_peak']:.0f} ml/s", (tx, m[f"{wave}_peak"]),
                            textcoords="offset points", xytext=(6, 6), fontsize=9)  # fmt: skip
    if np.isfinite(m["A_peak"]):
        lag = (m["t_mv_close"] - m["t_A_peak"]) % period
        note = f"E/A = {m['E_peak'] / m['A_peak']:.2f}; MC {lag:.2f} s after the A peak"
    else:
        note = "no A wave (no atrial contraction)" if float(sol.params.E_act_la) == 0 else ""
    bottom.set_title(note, loc="left", fontsize=9)
    bottom.set_ylim(top=1.25 * max(q.max(), 1.0))
    top.legend(fontsize=8, loc="upper center")
    top.set_title(title or "Atrial filling: LA and LV pressures, E and A waves")
    fig.tight_layout()
    return fig


def la_pv_loop(sol, title=None, marks=None):
    """The left atrium's pressure-volume loop (P_la [mmHg] against V_la [ml]) with mitral
    opening and closure and the atrial activation's peak marked, and the passive line
    P_th + E_pass_la (V - V0_la). With a linear passive elastance the passive limb
    (reservoir and conduit, the 'v loop') is that one line, traversed forth and back: the
    loop is the active 'a loop' only, no figure of eight. Needs active atria."""
    p, m = sol.params, marks or filling_marks(sol)
    period = float(sol.t[-1])
    v, pr = np.asarray(sol["V_la"]), np.asarray(sol["P_la"])
    fig, ax = new_figure(figsize=(6.4, 5.0))
    ax.plot(v, pr, color=LA_COLOR, linewidth=1.8, label="LA loop")
    line = np.linspace(v.min(), v.max(), 2)
    passive = float(p.P_th) + float(p.E_pass_la) * (line - float(p.V0_la))
    ax.plot(line, passive, color="grey", linestyle="--", linewidth=1.0,
            label="passive: P_th + E_pass_la (V - V0_la)")  # fmt: skip
    n = len(v) - 1
    for k in np.linspace(0, n, 13, endpoint=False).astype(int)[1:]:  # direction of travel
        ax.annotate("", (v[k + 2], pr[k + 2]), (v[k], pr[k]),
                    arrowprops=dict(arrowstyle="->", color=LA_COLOR, lw=1.2))  # fmt: skip
    centre = (float(p.C) - float(p.AV_delay)) % period
    points = (("t_mv_open", "MO"), ("t_mv_close", "MC"))
    if float(p.E_act_la) > 0:
        points += ((centre, "activation peak"),)
    for key, label in points:
        time = m[key] if isinstance(key, str) else key
        if np.isfinite(time):
            vk = np.interp(time, sol.t, v)
            pk = np.interp(time, sol.t, pr)
            ax.plot(vk, pk, "o", color="black", markersize=5)
            ax.annotate(label, (vk, pk), textcoords="offset points", xytext=(5, 5), fontsize=9)
    ax.set(title=title or "LA pressure-volume loop", xlabel="V_la [ml]", ylabel="P_la [mmHg]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    caption = ("Linear passive elastance: the passive limb is one line, so no figure of eight "
               "(only the active a loop).")  # fmt: skip
    fig.text(0.01, 0.005, caption, fontsize=8, ha="left", va="bottom")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    return fig


def valve_areas(sol, title=None):
    """The four valves' areas [cm^2] over one beat (one panel each, shared time axis): a
    moving valve's A_v (dynamic) with its closed area (an aperture's dc), a Smith valve's
    open/closed state drawn as its Amax while it carries flow (`valve_area`)."""
    start = family_start(sol)
    idx, x = _cyclic(sol, start)
    fig, axes = new_figure(4, 1, sharex=True, figsize=(7.6, 7.2))
    for ax, valve in zip(axes, VALVES):
        law = law_of(sol.params, valve)
        dynamic = law.moving_area
        area = valve_area(sol, valve)[idx]
        ax.plot(x, area, color="tab:blue" if dynamic else "tab:grey", linewidth=1.6)
        if dynamic:
            ax.fill_between(x, 0, area, color="tab:blue", alpha=0.08, linewidth=0)
        else:
            ax.fill_between(x, 0, area, color="tab:grey", alpha=0.15, linewidth=0, step="mid")
        ax.set_title(f"{VALVE_OPTIONS[valve]} ({valve}): {law.description}", fontsize=9,
                     loc="left")  # fmt: skip
        closed, amax = law.area_range(valve, sol.params)
        if dynamic and closed > 0:
            ax.axhline(closed, color="tab:red", linestyle=":", linewidth=1.0)
            ax.text(x[-1], closed, "closed ", ha="right", va="bottom", color="tab:red",
                    fontsize=8)  # fmt: skip
        ax.set(ylabel=f"A_{valve} [cm^2]", ylim=(-0.05 * amax, 1.15 * amax))
        ax.grid(alpha=0.3)
    axes[-1].set(xlabel=_time_label(start), xlim=(x[0], x[-1]))
    fig.suptitle(title or "Valve areas over the beat")
    fig.tight_layout()
    return fig


def compare_family(sol_ref, sol_new, labels, title=None, note=None):
    """A configuration with active atria against its reference (dotted: `labels[0]`,
    solid: `labels[1]`), on the reference's time axis: LV PV loop [ml, mmHg]; P_lv and P_ao
    [mmHg]; aortic flow Q_av [ml/s]; LA PV loop; P_la [mmHg]; transmitral flow Q_mt [ml/s]
    (E and A waves). `note` (e.g. the metrics that change) goes under the title."""
    start, period = family_start(sol_ref), float(sol_ref.t[-1])
    fig, axes = new_figure(2, 3, figsize=(14, 7.6))
    (pv, pres, qav), (la, pla, qmt) = axes
    for sol, label, style in ((sol_ref, labels[0], ":"), (sol_new, labels[1], "-")):
        idx, x = _cyclic(sol, start)
        width = 2.0 if style == ":" else 1.5
        kw = dict(linestyle=style, linewidth=width)
        pv.plot(sol["V_lv"], sol["P_lv"], color=LV_COLOR, label=label, **kw)
        la.plot(sol["V_la"], sol["P_la"], color=LA_COLOR, label=label, **kw)
        pres.plot(x, np.asarray(sol["P_lv"])[idx], color=LV_COLOR, label=f"P_lv, {label}", **kw)
        pres.plot(x, np.asarray(sol["P_ao"])[idx], color=AO_COLOR, label=f"P_ao, {label}", **kw)
        qav.plot(x, np.asarray(sol["Q_av"])[idx], color=AO_COLOR, label=label, **kw)
        pla.plot(x, np.asarray(sol["P_la"])[idx], color=LA_COLOR, label=label, **kw)
        qmt.plot(x, np.asarray(sol["Q_mt"])[idx], color="tab:blue", label=label, **kw)
    time = _time_label(start)
    pv.set(title="LV pressure-volume loop", xlabel="V_lv [ml]", ylabel="P_lv [mmHg]")
    la.set(title="LA pressure-volume loop", xlabel="V_la [ml]", ylabel="P_la [mmHg]")
    pres.set(title="LV and aortic pressures", xlabel=time, ylabel="pressure [mmHg]")
    qav.set(title="Aortic flow", xlabel=time, ylabel="Q_av [ml/s]")
    pla.set(title="LA pressure", xlabel=time, ylabel="P_la [mmHg]")
    qmt.set(title="Transmitral flow (E and A waves)", xlabel=time, ylabel="Q_mt [ml/s]")
    for ax in (qav, qmt):
        ax.axhline(0.0, color="k", linewidth=0.6)
    for ax in (pres, qav, pla, qmt):
        ax.set_xlim(start, start + period)
    for ax in axes.flat:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle((title or f"{labels[1]} against {labels[0]}") + (f"\n{note}" if note else ""))
    fig.tight_layout()
    return fig


GROUP_FIGURES = {
    "atria.png": lambda sol, prefix, marks: atrial_filling(sol, f"{prefix}atrial filling", marks),
    "la_pv_loop.png": lambda sol, prefix, marks: la_pv_loop(
        sol, f"{prefix}LA pressure-volume loop", marks
    ),
}
"""The figures a chamber group may add (`ChamberGroup.figures`), by file name: (solution,
title prefix, `filling_marks`) -> figure."""


def family_figures(sol, out_dir, title="") -> list[str]:
    """Write the figures of the configuration's extensions to `out_dir` and return their
    file names: its chamber group's (`ChamberGroup.figures` of `GROUP_FIGURES`: active
    atria's `atria.png`, `atrial_filling`, and `la_pv_loop.png`, `la_pv_loop`); with
    `has_valve_metrics` (active atria, or an aperture aortic, tricuspid or pulmonary valve)
    `valve_areas.png` (`valve_areas`). None for the paper's configurations."""
    p, prefix = sol.params, f"{title}: " if title else ""
    figures = {}
    names = chambers_of(p).figures
    marks = filling_marks(sol) if names else None
    for name in names:
        figures[name] = GROUP_FIGURES[name](sol, prefix, marks)
    if has_valve_metrics(p):
        figures["valve_areas.png"] = valve_areas(sol, f"{prefix}valve areas")
    for name, fig in figures.items():
        save_figure(fig, os.path.join(out_dir, name))
    return list(figures)


__all__ = [
    "REFERENCE_STYLE", "NEW_STYLE", "new_figure", "save_figure", "aperture_trace", "valve_area",
    "pv_loops", "pressures_across_mitral", "mitral_area", "transmitral_flow", "single_pv_loop",
    "paper_figures", "LA_COLOR", "LV_COLOR", "AO_COLOR", "A_WAVE_LEVEL", "FILLING_MARKS",
    "filling_marks", "family_start", "atrial_filling", "la_pv_loop", "valve_areas",
    "compare_family", "GROUP_FIGURES", "family_figures",
]  # fmt: skip
