"""Reverse process (eq. 15) with classifier-free guided noise (eq. 16) for any (q, lambda).

Everything here is a pure function of arrays, so it can be jitted and vmapped over states,
quantile q, guidance lambda and keys: a whole (q, lambda) grid is one call.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qgdp_jax.diffusion import Schedule


def cfg_eps(eps_cond: jax.Array, eps_null: jax.Array, guidance: jax.Array) -> jax.Array:
    """Eq. 16: eps(.|null) + lambda (eps(.|y) - eps(.|null)). lambda 0 -> unconditional,
    1 -> conditional."""
    return eps_null + guidance * (eps_cond - eps_null)


def guided_eps(eps_fn, a_t, t, states, quantile, guidance):
    """One network call on the stacked [conditional; null] batch, then eq. 16.

    a_t (B, A), t (B,), states (B, S), quantile and guidance scalars or (B,).
    """
    b = a_t.shape[0]
    label = jnp.broadcast_to(jnp.asarray(quantile, jnp.float32), (b,))
    lam = jnp.broadcast_to(jnp.asarray(guidance, jnp.float32), (b,))[:, None]
    both = eps_fn(
        jnp.concatenate([a_t, a_t]), jnp.concatenate([t, t]), jnp.concatenate([label, label]),
        jnp.concatenate([jnp.zeros((b,), bool), jnp.ones((b,), bool)]),
        jnp.concatenate([states, states]))
    return cfg_eps(both[:b], both[b:], lam)


def reverse_step(sched: Schedule, a_t, t_index: int | jax.Array, eps, noise, *,
                 clip_denoised: bool, sample_variance: str, max_action: float):
    """a^{i-1} from a^i and the guided eps (eq. 15).

    Mean: 1/sqrt(alpha_i) (a^i - beta_i / sqrt(1 - abar_i) eps); with ``clip_denoised`` the mean is
    the posterior mean given x0 = (a^i - sqrt(1 - abar_i) eps)/sqrt(abar_i) clipped to the action
    bounds (identical to eq. 15 when nothing is clipped). Variance beta_i ("beta", eq. 15) or the
    posterior beta~_i ("posterior"); no noise is added on the last step (i = 1).
    """
    beta = sched.betas[t_index]
    alpha = sched.alphas[t_index]
    abar = sched.alphas_cumprod[t_index]
    abar_prev = sched.alphas_cumprod_prev[t_index]
    if clip_denoised:
        x0 = (a_t - jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(abar)
        x0 = jnp.clip(x0, -max_action, max_action)
        mean = (jnp.sqrt(abar_prev) * beta / (1.0 - abar)) * x0 + (
            jnp.sqrt(alpha) * (1.0 - abar_prev) / (1.0 - abar)) * a_t
    else:
        mean = (a_t - beta / jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(alpha)
    var = sched.posterior_variance[t_index] if sample_variance == "posterior" else beta
    nonzero = (jnp.asarray(t_index) > 0).astype(a_t.dtype)
    return mean + nonzero * jnp.sqrt(var) * noise


def sample_actions(eps_fn, sched: Schedule, key: jax.Array, states: jax.Array, quantile, guidance,
                   action_dim: int, *, clip_denoised: bool = True, sample_variance: str = "beta",
                   max_action: float = 1.0) -> jax.Array:
    """Draw one action per state from the guided reverse chain. states (B, S) -> (B, A),
    clipped to [-max_action, max_action]. Same key -> same actions. The defaults are
    QGDPConfig's (eq. 15's variance beta_i, x0 clipped)."""
    guided = lambda a, t: guided_eps(eps_fn, a, t, states, quantile, guidance)
    return reverse_chain(guided, sched, key, states.shape[0], action_dim,
                         clip_denoised=clip_denoised, sample_variance=sample_variance,
                         max_action=max_action)


def null_eps(eps_fn, states):
    """eps(. | s, null) as ``eps_at(a_t, t)``: the unconditional network alone, one call per
    step (what eq. 16 gives at lambda = 0, at half the cost)."""
    b = states.shape[0]
    return lambda a, t: eps_fn(a, t, jnp.zeros((b,), jnp.float32), jnp.ones((b,), bool), states)


def reverse_chain(eps_at, sched: Schedule, key: jax.Array, batch: int, action_dim: int, *,
                  clip_denoised: bool = True, sample_variance: str = "beta",
                  max_action: float = 1.0, clip_every_step: bool = False) -> jax.Array:
    """The reverse chain of eq. 15 for any noise predictor ``eps_at(a_t (B, A), t (B,)) ->
    (B, A)``: a^T ~ N(0, I), T reverse steps, clipped to the action bounds. (B, A).
    ``clip_every_step`` clips each a^{i-1} to the bounds (IDQL's published sampler) instead of
    only the last. Differentiable in eps_at's parameters (DQL's actor loss backpropagates
    through it)."""
    k_init, k_steps = jax.random.split(key)
    a = jax.random.normal(k_init, (batch, action_dim))
    step_keys = jax.random.split(k_steps, sched.num_steps)

    def body(a, i):
        t_index = sched.num_steps - 1 - i
        t = jnp.full((batch,), t_index, jnp.int32)
        eps = eps_at(a, t)
        noise = jax.random.normal(step_keys[i], a.shape)
        a = reverse_step(sched, a, t_index, eps, noise, clip_denoised=clip_denoised,
                         sample_variance=sample_variance, max_action=max_action)
        if clip_every_step:
            a = jnp.clip(a, -max_action, max_action)
        return a, None

    a, _ = jax.lax.scan(body, a, jnp.arange(sched.num_steps))
    return jnp.clip(a, -max_action, max_action)
