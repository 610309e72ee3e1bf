"""Quantile network training (eqs. 10-11): N quantiles of Q(s, a), a ~ behaviour policy."""

from __future__ import annotations

import jax
import numpy as np

# The paper replaces the end levels 0 and 1 by these, so every level is a proper quantile.
TAU_FIRST = 1e-4
TAU_LAST = 0.9999


def quantile_levels(num_quantiles: int) -> np.ndarray:
    """tau_i, i = 0..N-1: i / (N - 1), with tau_0 = 1e-4 and tau_{N-1} = 0.9999. (N,) float32."""
    if num_quantiles < 2:
        raise ValueError(f"num_quantiles must be >= 2, got {num_quantiles}")
    taus = np.arange(num_quantiles, dtype=np.float64) / (num_quantiles - 1)
    taus[0], taus[-1] = TAU_FIRST, TAU_LAST
    return taus.astype(np.float32)


def nominal_levels(num_quantiles: int) -> np.ndarray:
    """The label value of each quantile in quantile units: i / (N - 1). (N,) float32."""
    return (np.arange(num_quantiles, dtype=np.float64) / (num_quantiles - 1)).astype(np.float32)


def pinball_loss(u: jax.Array, taus: jax.Array) -> jax.Array:
    """Eq. 11, elementwise: L^tau(u) = u * (tau - 1(u < 0)); u (..., N), taus (N,)."""
    return u * (taus - (u < 0).astype(u.dtype))


def quantile_regression_loss(v_quantiles: jax.Array, q_target: jax.Array,
                             taus: jax.Array) -> jax.Array:
    """Eq. 10: sum_i mean_B L^{tau_i}(Q(s, a) - V^i(s)). v_quantiles (B, N), q_target (B,)."""
    u = jax.lax.stop_gradient(q_target)[:, None] - v_quantiles
    return pinball_loss(u, taus).sum(-1).mean()
