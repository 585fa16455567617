"""Smooth surrogates of the Heaviside valve law, each with its own width and unit.

As every width goes to 0 the surrogates tend to the exact law: `step` -> H(x),
`positive_part` -> max(x, 0), `or_gate` -> logical OR of two 0/1 gates.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp


class Smoothing(eqx.Module):
    """Widths of the smooth valve law (leaves are arrays: changing them does not recompile).

    **Arguments:**
    - `pressure`: width of the pressure step H(dP) [mmHg].
    - `flow`: width of the flow step H(Q) and of the positive part max(Q, 0) [ml/s].
    - `area`: width of the aperture step H(A - dc) [cm^2]; it sets the accuracy.
    - `offset`: centre of the aperture step above dc, in widths (the step must be ~0 at
      A = dc, or a frozen healthy valve creeps below A = 0).
    - `relax`: time constant of the decay of dA_mt while the valve is frozen [s].
    """

    pressure: jax.Array = eqx.field(converter=jnp.asarray, default=0.1)
    flow: jax.Array = eqx.field(converter=jnp.asarray, default=0.1)
    area: jax.Array = eqx.field(converter=jnp.asarray, default=5e-5)
    offset: jax.Array = eqx.field(converter=jnp.asarray, default=10.0)
    relax: jax.Array = eqx.field(converter=jnp.asarray, default=1e-3)

    @classmethod
    def or_default(cls, smoothing: Smoothing | None) -> Smoothing:
        """`smoothing`, or the default widths when None (the one place they are built)."""
        return cls() if smoothing is None else smoothing

    def scaled(self, factor: float) -> Smoothing:
        """The same surrogate with every width multiplied by `factor` (relax and offset kept)."""
        return Smoothing(
            self.pressure * factor, self.flow * factor, self.area * factor, self.offset, self.relax
        )


def step(x, width):
    """Smooth Heaviside: 0.5 (1 + tanh(x / width)); H(x) as width -> 0."""
    return 0.5 * (1.0 + jnp.tanh(x / width))


def positive_part(x, width):
    """Smooth max(x, 0): width * softplus(x / width); error at most width * log 2."""
    return width * jax.nn.softplus(x / width)


def or_gate(a, b):
    """Smooth OR of two gates in [0, 1]: a + b - a b (exact on {0, 1})."""
    return a + b - a * b


__all__ = ["Smoothing", "step", "positive_part", "or_gate"]
