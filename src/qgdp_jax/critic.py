"""IQL critic (Kostrikov et al. 2021) as used by qGDP: eqs. 7-9, two Q nets, EMA target."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def expectile_loss(u: jax.Array, expectile: float) -> jax.Array:
    """Eq. 8, elementwise: L_2^tau(u) = |tau - 1(u < 0)| u^2."""
    weight = jnp.where(u < 0, 1.0 - expectile, expectile)
    return weight * jnp.square(u)


def td_target(rewards: jax.Array, terminals: jax.Array, v_next: jax.Array,
              discount: float) -> jax.Array:
    """r + gamma * (1 - terminal) * V(s'), all (B,). Timeouts are not terminals, so they
    bootstrap."""
    return rewards + discount * (1.0 - terminals) * v_next


def value_loss(v: jax.Array, q_target_min: jax.Array, expectile: float) -> jax.Array:
    """Eq. 7: mean_B L_2^tau(Q_target(s, a) - V(s)); q_target_min is min over the two target Qs."""
    return expectile_loss(jax.lax.stop_gradient(q_target_min) - v, expectile).mean()


def q_loss(q: jax.Array, target: jax.Array) -> jax.Array:
    """Eq. 9 for an ensemble: q (E, B) against target (B,); summed over E, mean over B (as IQL)."""
    return jnp.square(q - jax.lax.stop_gradient(target)[None]).sum(0).mean()


def ema(target, online, rate: float):
    """Polyak averaging target <- (1 - rate) * target + rate * online, leaf by leaf."""
    return jax.tree.map(lambda t, o: (1.0 - rate) * t + rate * o, target, online)
