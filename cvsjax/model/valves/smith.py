"""Smith's valve law, "open on pressure, close on flow" (docs/model.md section 6)."""

from __future__ import annotations

import jax.numpy as jnp

from ..smoothing import or_gate, positive_part, step
from ._law import ValveLaw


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


class SmithValve(ValveLaw):
    """Smith's law: dQ/dt = g (dP - R Q) / L, g = H(dP > 0 or Q > 0), the chambers see
    max(Q, 0); in the exact law a closing valve sets Q to 0 (docs/model.md section 6)."""

    name = "heaviside"
    description = "Smith law: Amax while it carries flow"
    native_code = 0

    @staticmethod
    def extra_states(valve: str) -> tuple[str, ...]:
        """States beyond the flow Q_v."""
        return ()

    @staticmethod
    def derivatives(valve, dp, s, vp, params, law, smoothing, mode):
        """({state: rate}, the flow the chambers see) at signals `s`, drop `dp` [mmHg]."""
        q = s[f"Q_{valve}"]
        gate = mode if law == "exact" else smith_gate_smooth(dp, q, smoothing)
        return {f"Q_{valve}": smith_flow_rate(dp, q, vp.R, vp.L, gate)}, smith_flow_seen(
            q, law, smoothing
        )

    @staticmethod
    def mode(valve, dp, s, vp):
        """Exact law: open (True) when dP > 0 or Q > 0."""
        return (dp > 0) | (s[f"Q_{valve}"] > 0)

    @staticmethod
    def event(valve, dp, s, vp, mode, params):
        """> 0 while the valve keeps `mode`, <= 0 when it switches."""
        return jnp.where(mode > 0.5, s[f"Q_{valve}"], -dp)

    @staticmethod
    def switch(valve, y, idx, vp, mode, switching, params):
        """(state, mode) after an event of this valve where `switching`: the mode flips, and
        a closing valve's flow is 0."""
        i = idx[f"Q_{valve}"]
        y = y.at[i].set(jnp.where(switching & (mode > 0.5), 0.0, y[i]))
        return y, jnp.where(switching, 1.0 - mode, mode)

    @staticmethod
    def jacobian_rows(valve, drop):
        """Rows of the sparsity pattern: state -> what its rate depends on."""
        return {f"Q_{valve}": [f"Q_{valve}", *drop]}


__all__ = ["smith_flow_rate", "smith_gate_smooth", "smith_flow_seen", "SmithValve"]
