"""Forward tangents of a pytree's leaves in custom derivative rules: which leaves carry one
(symbolic zeros do not), a tree with some leaves replaced, and tangents contracted from
Jacobians so that reverse mode can transpose them."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def live_leaves(tree, tangents):
    """The leaves of `tree`, their tangents and the indices of those not symbolically zero
    (the only ones a derivative rule differentiates with respect to)."""
    from jax.custom_derivatives import SymbolicZero

    leaves, treedef = jax.tree.flatten(tree)
    t_leaves = treedef.flatten_up_to(tangents)
    live = tuple(i for i, t in enumerate(t_leaves) if not isinstance(t, SymbolicZero))
    return leaves, t_leaves, live


def with_leaves(tree, live, values):
    """`tree` with its leaves numbered `live` replaced by `values`."""
    leaves, treedef = jax.tree.flatten(tree)
    for i, v in zip(live, values):
        leaves[i] = v
    return jax.tree.unflatten(treedef, leaves)


def contract(jacobians, leaves, t_leaves, live, like):
    """Tangents of the outputs `like` from their Jacobians with respect to the `live` leaves
    (per output, a tuple over `live`): linear in the tangents, with no solve inside, so that
    reverse mode transposes it."""
    if not live:
        return [jnp.zeros_like(x) for x in like]
    return [sum(jnp.tensordot(j[k], jnp.asarray(t_leaves[i]), axes=jnp.ndim(leaves[i]))
                for k, i in enumerate(live)) for j in jacobians]  # fmt: skip


__all__ = ["live_leaves", "with_leaves", "contract"]
