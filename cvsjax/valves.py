"""Valve laws: Smith's "open on pressure, close on flow" and the Paeme mitral aperture.

Both laws share one code path: a law supplies the gate and the positive part, exactly
(event-driven modes, hard max) or smoothly (`smoothing` surrogates).
"""

from __future__ import annotations

import jax.numpy as jnp

from .smoothing import or_gate, positive_part, step

PA_PER_MMHG = 133.322
"""1 mmHg in Pa."""
SI_PER_MMHG_S_PER_ML = 1.33322e8
"""1 mmHg s/ml in Pa s/m^3 (also 1 mmHg s^2/ml in Pa s^2/m^3)."""
CM2_TO_M2 = 1e-4


def smith_flow_rate(dp, q, resistance, inertance, gate):
    """dQ/dt = gate (dP - R Q) / L [ml/s^2] of a valve with inertance."""
    return gate * (dp - resistance * q) / inertance


def smith_gate_smooth(dp, q, smoothing):
    """Smooth H(dP > 0 or Q > 0)."""
    return or_gate(step(dp, smoothing.pressure), step(q, smoothing.flow))


def smith_flow_seen(q, law, smoothing):
    """The flow a chamber sees through a gated valve: max(Q, 0) [ml/s]."""
    if law == "exact":
        return jnp.maximum(q, 0.0)
    return positive_part(q, smoothing.flow)


def regularised_area(area, params):
    """A + eps [cm^2], floored at eps / 100 so that trial states of an implicit solver
    with A < -eps stay finite (the model itself keeps A >= dc >= 0)."""
    return jnp.maximum(area + params.eps, 0.01 * params.eps)


def mitral_resistance_inertance(area, params):
    """R_mt(A) [mmHg s/ml] and L_mt(A) [mmHg s^2/ml] of the aperture model (docs/model.md
    section 7.4)."""
    a = regularised_area(area, params)
    if params.rl_form == "scaled":
        return params.R_mt * (params.Amax / a) ** 2, params.L_mt * params.Amax / a
    a_si = a * CM2_TO_M2
    r = 8.0 * jnp.pi * params.mu * params.l_mt / a_si**2 / SI_PER_MMHG_S_PER_ML
    ell = params.rho * params.l_mt / a_si / SI_PER_MMHG_S_PER_ML
    return r, ell


def aperture_gate_smooth(dp, area, params, smoothing):
    """Smooth H(dP > 0 or A > dc), the A step centred `offset` widths above dc."""
    centre = params.dc + smoothing.offset * smoothing.area
    return or_gate(step(dp, smoothing.pressure), step(area - centre, smoothing.area))


def aperture_acceleration(dp, area, d_area, params):
    """omega^2 (Amax - A) Ks dP_Pa - 2 D omega dA - omega^2 A [cm^2/s^2]."""
    w2 = params.omega**2
    return (
        w2 * (params.Amax - area) * params.Ks * dp * PA_PER_MMHG
        - 2.0 * params.D * params.omega * d_area
        - w2 * area
    )
