"""Figures of a posterior (`identification.bayes.posterior.PosteriorResult`): trace plots, a pair
(corner) plot with the Laplace ellipse of the fit over the draws, and posterior-predictive
bands of every fitted signal over the data. PNGs; the matplotlib backend is left alone."""

from __future__ import annotations

import numpy as np

from cvsjax.analysis.plotting import new_figure, save_figure

CHI2_95_2D = 5.991464547107979
"""95 % quantile of chi-square with 2 degrees of freedom (a 2-D 95 % ellipse)."""
DEPARTS = 0.25
"""A label's posterior departs from the Laplace approximation when its sd differs from the
Laplace sd by more than this fraction, or its mean by more than this many Laplace sds."""


def _label(result, n: str) -> str:
    unit = result.units()[n]
    return f"{n} [{unit}]" if unit else n


def departures(result) -> dict[str, str]:
    """Label -> how its draws depart from the Laplace approximation (`DEPARTS`); empty when
    they agree."""
    mean, cov = result.laplace()
    out = {}
    for i, n in enumerate(result.labels):
        x = result.draws[n].reshape(-1)
        sd = float(np.sqrt(cov[i, i]))
        ratio = float(np.std(x)) / sd if sd > 0 else np.inf
        shift = abs(float(np.mean(x)) - mean[n]) / sd if sd > 0 else np.inf
        if abs(ratio - 1) > DEPARTS or shift > DEPARTS:
            out[n] = f"sd {ratio:.2f}x Laplace's, mean off by {shift:.2f} sd"
    return out


def plot_trace(result, path) -> None:
    """Per label: each chain's draws against iteration, and each chain's histogram."""
    from matplotlib.ticker import MaxNLocator

    labels = result.labels
    k = len(labels)
    fig, axes = new_figure(
        k, 2, figsize=(9, 1.5 * k + 0.6), squeeze=False, gridspec_kw=dict(width_ratios=(3, 1))
    )
    for i, n in enumerate(labels):
        x = result.draws[n]
        for c in range(x.shape[0]):
            axes[i, 0].plot(x[c], lw=0.5, color=f"C{c}", alpha=0.8)
            axes[i, 1].hist(x[c], bins=30, histtype="step", color=f"C{c}", density=True)
        axes[i, 0].set_ylabel(_label(result, n), fontsize=8)
        axes[i, 1].set_yticks([])
        axes[i, 1].xaxis.set_major_locator(MaxNLocator(3))
        div = np.flatnonzero(result.chains.diverging.any(axis=0))
        if div.size:
            axes[i, 0].plot(div, np.full(div.size, x.min()), "|", color="k", ms=6)
    axes[-1, 0].set_xlabel("draw (after warmup)")
    ch = result.chains
    fig.suptitle(
        f"NUTS: {ch.lp.shape[0]} chains x {ch.lp.shape[1]} draws, "
        f"{result.divergences} divergent (ticks)",
        fontsize=10,
    )
    save_figure(fig, path)


def _ellipse(mean2, cov2, n=200):
    w, v = np.linalg.eigh(cov2)
    a = np.linspace(0, 2 * np.pi, n)
    circle = np.stack([np.cos(a), np.sin(a)])
    return mean2[:, None] + v @ (np.sqrt(np.maximum(w, 0) * CHI2_95_2D)[:, None] * circle)


def plot_pair(result, path, max_points: int = 2000, table=None) -> None:
    """Corner plot of the draws (lower triangle), histograms on the diagonal with the
    Laplace normal density, and the Laplace 95 % ellipse of each pair; the title names the
    labels whose draws depart from it (`departures`), and says when the chains disagree
    (`PosteriorResult.not_converged`; `table`: its `summary()`, if already made)."""
    labels = result.labels
    k = len(labels)
    mean, cov = result.laplace()
    pooled = np.stack([result.draws[n].reshape(-1) for n in labels], axis=1)
    pick = np.linspace(0, len(pooled) - 1, min(max_points, len(pooled))).astype(int)
    pts = pooled[pick]
    m = np.array([mean[n] for n in labels])
    fig, axes = new_figure(k, k, figsize=(1.7 * k + 1, 1.7 * k + 1), squeeze=False)
    for i in range(k):
        for j in range(k):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                ax.hist(pooled[:, i], bins=40, density=True, color="0.6")
                sd = np.sqrt(cov[i, i])
                xs = np.linspace(pooled[:, i].min(), pooled[:, i].max(), 200)
                ax.plot(
                    xs,
                    np.exp(-0.5 * ((xs - m[i]) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)),
                    color="C3",
                    lw=1,
                )
                ax.set_yticks([])
            else:
                ax.plot(pts[:, j], pts[:, i], ".", ms=1, color="0.35", alpha=0.5)
                e = _ellipse(m[[j, i]], cov[np.ix_([j, i], [j, i])])
                ax.plot(e[0], e[1], color="C3", lw=1)
            if i == k - 1:
                ax.set_xlabel(_label(result, labels[j]), fontsize=7)
            else:
                ax.set_xticklabels([])
            if j == 0 and i > 0:
                ax.set_ylabel(_label(result, labels[i]), fontsize=7)
            elif j > 0:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=6)
    off = departures(result)
    title = "draws (grey) and the fit's Laplace approximation (red: density, 95 % ellipse)"
    if off:
        title += "\nfar from Laplace: " + "; ".join(f"{n} ({v})" for n, v in off.items())
    else:
        title += "\nthe draws agree with the Laplace approximation"
    warning = result.not_converged(table)
    if warning:
        title += "\n" + warning
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path)


def plot_predictive(result, path, curves, noise_draws: int = 20) -> None:
    """Per fitted signal, three panels, groups (beats) one after another: the data (dots)
    and the posterior median model (line); the residuals (data minus that median) inside
    the 90 % band of new data (each posterior draw's curve of `curves` plus `noise_draws`
    draws of the noise); and the model's own 90 % band about its median, on its own scale
    (at the data's noise it is far narrower than the noise). `curves`: (model curves of
    posterior draws, their noise std), as `identification.bayes.posterior.predictive_curves`
    gives them."""
    from matplotlib.ticker import MaxNLocator

    from cvsjax.model.equations import SIGNAL_UNITS

    model_curves, noise = curves
    problem, obs = result.model.problem, result.model.setup.observations
    t = np.asarray(obs.t)
    values, sig = np.asarray(obs.values), np.asarray(obs.sigmas)
    rng = np.random.default_rng(0)
    signals = problem.signals
    fig, axes = new_figure(
        len(signals), 3, figsize=(13, 1.9 * len(signals) + 0.8), squeeze=False,
        gridspec_kw=dict(width_ratios=(3, 2, 2)),
    )  # fmt: skip
    for i, s in enumerate(signals):
        ax, res, band = axes[i]
        row = problem.row_of_signal[i]
        offset = 0.0
        inside = total = 0
        for g in range(t.shape[0]):
            first = g == 0
            used = np.isfinite(sig[g, i])
            tt = t[g, row][used] + offset
            curves = model_curves[:, g, i][:, used]
            median = np.median(curves, axis=0)
            eps = rng.standard_normal((noise_draws, *curves.shape))
            new = (curves + noise[:, i, None] * eps).reshape(-1, curves.shape[-1])
            data = values[g, i][used]
            ax.plot(tt, data, ".", ms=1.5, color="0.55", label="data" if first else None)
            ax.plot(tt, median, color="C3", lw=0.8, label="median model" if first else None)
            lo, hi = np.quantile(new - median, [0.05, 0.95], axis=0)
            res.fill_between(tt, lo, hi, color="C0", alpha=0.3, lw=0,
                             label="90 % new data" if first else None)  # fmt: skip
            res.plot(tt, data - median, ".", ms=1.5, color="0.4")
            inside += int(np.sum((data - median >= lo) & (data - median <= hi)))
            total += data.size
            lo, hi = np.quantile(curves - median, [0.05, 0.95], axis=0)
            band.fill_between(tt, lo, hi, color="C0", alpha=0.8, lw=0,
                              label="90 % model" if first else None)  # fmt: skip
            if tt.size:
                offset = tt[-1] + (tt[-1] - tt[0]) / max(tt.size - 1, 1)
        for a in (res, band):
            a.axhline(0.0, color="C3", lw=0.6)
            a.yaxis.set_major_locator(MaxNLocator(4))
        unit = SIGNAL_UNITS[s]
        ax.set_ylabel(f"{s} [{unit}]", fontsize=8)
        res.set_ylabel(f"data - median [{unit}]", fontsize=8)
        band.set_ylabel(f"model - median [{unit}]", fontsize=8)
        if total:
            res.set_title(f"{inside / total:.0%} of the data inside the 90 % band", fontsize=8)
    axes[0, 0].legend(loc="upper right", fontsize=7, markerscale=4)
    axes[0, 1].legend(loc="lower right", fontsize=7)
    axes[0, 2].legend(loc="lower right", fontsize=7)
    label = "t [s]" + (" (beats one after another)" if t.shape[0] > 1 else "")
    for a in axes[-1]:
        a.set_xlabel(label)
    fig.suptitle(
        f"posterior predictive over {model_curves.shape[0]} draws: data and median model; "
        "residuals and new data; the model's own spread",
        fontsize=10,
    )
    save_figure(fig, path)


def plot_along(along, path, draws=None) -> None:
    """The posterior along one parameter (`identification.bayes.along_axis.Along`): its marginal
    density (Laplace along the grid, black) against the fit's Laplace approximation (red),
    and per other label its conditional mode against the Laplace conditional mean with the
    Laplace 95 % contour (mapped to the units); NUTS `draws` (label -> array) in grey when
    given. The title says whether the marginal departs from Laplace's (`DEPARTS`)."""
    model, name, p = along.model, along.name, along.index
    others = [n for n in model.labels if n != name]
    units = {n: (f" [{u}]" if u else "") for n, u in model.units().items()}
    x = along.values
    fig, axes = new_figure(
        1, 1 + len(others), figsize=(3.1 * (1 + len(others)), 3.3), squeeze=False
    )
    ax = axes[0, 0]
    top = 1.3 * max(np.max(along.density), np.max(along.laplace_density))
    if draws is not None:
        heights, _, _ = ax.hist(np.ravel(draws[name]), bins=40, density=True, color="0.8")
        clipped = np.max(heights) > top  # draws far narrower than the curves: keep the curves
        ax.patches[0].set_label("NUTS draws" + (" (bars clipped)" if clipped else ""))
        top = top if clipped else max(top, 1.05 * np.max(heights))
    ax.plot(x, along.density, color="k", lw=1.3, label="along the grid")
    ax.plot(x, along.laplace_density, color="C3", lw=1, ls="--", label="fit's Laplace")
    ax.set_ylim(0, top)
    ax.set_xlabel(name + units[name], fontsize=8)
    ax.set_ylabel("density", fontsize=8)
    ax.legend(fontsize=7)
    modes, lap = along.modes(), along.laplace_modes()
    kept = along.converged | ~along.negligible
    m, c = along.laplace_z, along.laplace_cov_z
    for ax, n in zip(axes[0, 1:], others):
        q = model.labels.index(n)
        if draws is not None:
            ax.plot(np.ravel(draws[name]), np.ravel(draws[n]), ".", ms=1, color="0.6", alpha=0.5)
        e = _ellipse(m[[p, q]], c[np.ix_([p, q], [p, q])])
        z = np.tile(m, (e.shape[1], 1))
        z[:, p], z[:, q] = e[0], e[1]
        contour = model.values(z)
        ax.plot(contour[name], contour[n], color="C3", lw=0.8)
        ax.plot(x, lap[n], color="C3", lw=1, ls="--")
        ax.plot(x[kept], modes[n][kept], color="k", lw=1.3)
        shown = np.concatenate([modes[n][kept], contour[n]])  # not the Laplace line's tails
        lo, hi = np.min(shown), np.max(shown)
        ax.set_ylim(lo - 0.1 * (hi - lo), hi + 0.1 * (hi - lo))
        ax.set_xlabel(name + units[name], fontsize=8)
        ax.set_ylabel(n + units[n], fontsize=8)
    for ax in axes[0]:
        ax.tick_params(labelsize=7)
    title = (
        f"posterior along {name} (black: conditional modes, Laplace in the others; red: the "
        f"fit's Laplace, dashed, and its 95 % contour)\n{along.summary(DEPARTS)}"
    )
    notes = []
    if along.edge() > 0.01:
        notes.append(f"the grid cuts the density (its ends at {100 * along.edge():.1f} % of "
                     "the peak in z)")  # fmt: skip
    stuck = ~along.converged
    faint = stuck & along.negligible
    if faint.any():
        notes.append(f"{int(faint.sum())} grid values did not converge where the density is "
                     f"below {along.negligible_fraction:g} of its peak (e.g. beyond a prior's "
                     "bound)")  # fmt: skip
    if (stuck & ~faint).any():
        notes.append(f"{int((stuck & ~faint).sum())} grid values did not converge: the "
                     "density there is a lower bound")  # fmt: skip
    if notes:
        title += "\n" + "; ".join(notes)
    fig.suptitle(title, fontsize=8)
    save_figure(fig, path)


__all__ = ["departures", "plot_trace", "plot_pair", "plot_predictive", "plot_along"]
