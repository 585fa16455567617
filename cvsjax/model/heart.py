"""The ventricular driver, free walls, septum and pericardium (docs/model.md sections 3-4)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

SEPTUM_MAX_ITER = 60
SEPTUM_TOL = 1e-13
"""Newton on the septal balance stops at a step below 1e-13 relative (60 steps at most)."""
MAX_EXPONENT = 60.0
"""Cap on lambda (V - V0) in the exponential P-V laws (e^60 mmHg is no heart); keeps the
vector field finite at the wild trial states of an implicit solver's Newton iterations."""


def _exp_arg(x):
    return jnp.minimum(x, MAX_EXPONENT)


def wrapped_distance(tau, centre, period):
    """tau - centre on the beat's circle, in [-T/2, T/2) [s] (a pulse may wrap past T)."""
    return jnp.mod(tau - centre + 0.5 * period, period) - 0.5 * period


def driver(tau, params, periodic=False):
    """Activation e = exp(-B (tau - C)^2) at time `tau` within the beat [s], 0 <= tau < T;
    `periodic` (a chamber group's `periodic_driver`: active atria, section 11.2):
    exp(-B d^2) with d the wrapped distance."""
    if periodic:
        return jnp.exp(-params.B * wrapped_distance(tau, params.C, params.period) ** 2)
    return jnp.exp(-params.B * (tau - params.C) ** 2)


def driver_mod(t, params, periodic=False):
    """Activation at absolute time `t` [s]: the driver of `t mod T`."""
    return driver(jnp.mod(t, params.period), params, periodic)


WALLS = {"lvf": "LV free wall", "rvf": "RV free wall", "spt": "septum"}
"""The ventricles' walls (section 4) -> what each is."""
WALL_FIELDS = ("Ees", "Vd", "V0", "lambda", "P0")
"""A wall's parameters (`Ees_lvf`, ...), in the order `wall_pressure` reads them."""


def _wall(params, wall):
    return tuple(getattr(params, f"{n}_{wall}") for n in WALL_FIELDS)


def wall_pressure(volume, e, params, wall):
    """P = e Ees (V - Vd) + (1 - e) P0 (exp(lambda (V - V0)) - 1) [mmHg] of wall lvf/rvf/spt."""
    ees, vd, v0, lam, p0 = _wall(params, wall)
    return e * ees * (volume - vd) + (1.0 - e) * p0 * jnp.expm1(_exp_arg(lam * (volume - v0)))


def wall_stiffness(volume, e, params, wall):
    """dP/dV of `wall_pressure` [mmHg/ml]."""
    ees, _, v0, lam, p0 = _wall(params, wall)
    return e * ees + (1.0 - e) * p0 * lam * jnp.exp(_exp_arg(lam * (volume - v0)))


def _septum_residual(s, v_lv, v_rv, e, params):
    return (
        wall_pressure(s, e, params, "spt")
        - wall_pressure(v_lv - s, e, params, "lvf")
        + wall_pressure(v_rv + s, e, params, "rvf")
    )


def _septum_slope(s, v_lv, v_rv, e, params):
    return (
        wall_stiffness(s, e, params, "spt")
        + wall_stiffness(v_lv - s, e, params, "lvf")
        + wall_stiffness(v_rv + s, e, params, "rvf")
    )


def septum_volume(v_lv, v_rv, e, params):
    """V_spt [ml] solving P_spt(V_spt) = P_lvf(V_lv - V_spt) - P_rvf(V_rv + V_spt).

    Newton to round-off on stopped-gradient inputs, then one Newton step on the live
    inputs: the value is unchanged and its derivative is the exact implicit one.
    """
    args = jax.lax.stop_gradient((v_lv, v_rv, e, params))

    def body(carry):
        s, _, i = carry
        ds = _septum_residual(s, *args) / _septum_slope(s, *args)
        ds = jnp.clip(ds, -10.0, 10.0)
        return s - ds, ds, i + 1

    def cond(carry):
        s, ds, i = carry
        return (jnp.abs(ds) > SEPTUM_TOL * (1.0 + jnp.abs(s))) & (i < SEPTUM_MAX_ITER)

    s0 = jnp.asarray(args[3].V0_spt, dtype=jnp.float64)
    s, ds, _ = lax.while_loop(cond, body, (s0, jnp.asarray(jnp.inf), 0))
    # not converged (a last step above 1e-6 relative, far from round-off): NaN, so the
    # integrator rejects the step (a solver failure if no smaller step converges) instead
    # of going on with a wrong septum
    converged = jnp.abs(ds) <= 1e-6 * (1.0 + jnp.abs(s))
    s = jax.lax.stop_gradient(jnp.where(converged, s, jnp.nan))
    return s - _septum_residual(s, v_lv, v_rv, e, params) / _septum_slope(s, v_lv, v_rv, e, params)


def ventricles(v_lv, v_rv, e, params):
    """Pressures of the interacting ventricles [mmHg] and the septal volume [ml]."""
    v_spt = septum_volume(v_lv, v_rv, e, params)
    p_pcd = params.P0_pcd * jnp.expm1(_exp_arg(params.lambda_pcd * (v_lv + v_rv - params.V0_pcd)))
    p_peri = p_pcd + params.P_th
    p_lv = wall_pressure(v_lv - v_spt, e, params, "lvf") + p_peri
    p_rv = wall_pressure(v_rv + v_spt, e, params, "rvf") + p_peri
    return p_lv, p_rv, v_spt, p_peri


__all__ = [
    "SEPTUM_MAX_ITER", "SEPTUM_TOL", "MAX_EXPONENT", "WALLS", "WALL_FIELDS", "wrapped_distance",
    "driver",
    "driver_mod", "wall_pressure", "wall_stiffness",
    "septum_volume", "ventricles",
]  # fmt: skip
