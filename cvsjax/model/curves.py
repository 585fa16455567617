"""Numerics on a beat's sampled curves that the metrics of every component share."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def trapezoid(t, f):
    """The trapezoid integral of samples `f` on times `t` (jax.numpy, differentiable)."""
    return jnp.sum(0.5 * (f[1:] + f[:-1]) * (t[1:] - t[:-1]))


def parabola_vertex(fm, f0, fp):
    """(shift in samples, value) of the parabola through three samples around a maximum."""
    denom = fm - 2 * f0 + fp
    shift = float(np.clip(0.5 * (fm - fp) / denom, -0.5, 0.5)) if denom < 0 else 0.0
    return shift, float(f0 - 0.25 * (fm - fp) * shift)


__all__ = ["trapezoid", "parabola_vertex"]
