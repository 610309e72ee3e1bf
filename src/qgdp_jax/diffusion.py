"""Variance-preserving diffusion (Song et al. 2020 schedule, DDPM chain) and the classifier-free
training loss of eq. 14."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


def vp_betas(num_steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> np.ndarray:
    """Discrete VP schedule: alpha_t = exp(-b_min/T - (b_max - b_min)(2t - 1) / (2 T^2)),
    beta_t = 1 - alpha_t, t = 1..T. T = 5 gives ~[0.19587, 0.45882, 0.63578, 0.75488, 0.83503]."""
    t = np.arange(1, num_steps + 1, dtype=np.float64)
    alpha = np.exp(-beta_min / num_steps - 0.5 * (beta_max - beta_min) * (2 * t - 1) / num_steps**2)
    return (1.0 - alpha).astype(np.float32)


@struct.dataclass
class Schedule:
    """Per-step constants of the chain, each (T,), index i = 0..T-1 standing for t = i + 1."""

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array
    alphas_cumprod_prev: jax.Array
    posterior_variance: jax.Array

    @property
    def num_steps(self) -> int:
        return int(self.betas.shape[0])


def make_schedule(num_steps: int, beta_min: float = 0.1, beta_max: float = 10.0) -> Schedule:
    betas = vp_betas(num_steps, beta_min, beta_max).astype(np.float64)
    alphas = 1.0 - betas
    acp = np.cumprod(alphas)
    acp_prev = np.concatenate([[1.0], acp[:-1]])
    post_var = betas * (1.0 - acp_prev) / (1.0 - acp)
    f = lambda x: jnp.asarray(x, jnp.float32)
    return Schedule(f(betas), f(alphas), f(acp), f(acp_prev), f(post_var))


def q_sample(sched: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Forward noising: sqrt(abar_t) x0 + sqrt(1 - abar_t) eps. x0, noise (B, A);
    t (B,) in [0, T)."""
    abar = sched.alphas_cumprod[t][:, None]
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise


@struct.dataclass
class NoisedBatch:
    """Eq. 14's inputs for one batch: noised actions a_t (B, A), steps t (B,) in [0, T), labels
    (B,), the null-label mask is_null (B,) and the noise eps the network must predict (B, A)."""

    a_t: jax.Array
    t: jax.Array
    labels: jax.Array
    is_null: jax.Array
    noise: jax.Array


def cfg_inputs(sched: Schedule, key: jax.Array, actions: jax.Array, labels: jax.Array,
               label_dropout: float) -> NoisedBatch:
    """Draw eq. 14's step, noise and null mask for a batch and noise the actions."""
    k_t, k_eps, k_drop = jax.random.split(key, 3)
    b = actions.shape[0]
    t = jax.random.randint(k_t, (b,), 0, sched.num_steps)
    noise = jax.random.normal(k_eps, actions.shape)
    is_null = jax.random.bernoulli(k_drop, label_dropout, (b,))
    return NoisedBatch(q_sample(sched, actions, t, noise), t, labels, is_null, noise)


def cfg_loss_from(pred: jax.Array, x: NoisedBatch):
    """Eq. 14's loss mean_B ||eps - eps_theta||^2 / A from the prediction (B, A):
    (loss, metrics)."""
    loss = jnp.mean(jnp.square(pred - x.noise))
    return loss, {"diffusion_loss": loss, "null_fraction": x.is_null.mean()}


def cfg_loss(eps_fn, sched: Schedule, key: jax.Array, actions: jax.Array, states: jax.Array,
             labels: jax.Array, label_dropout: float):
    """Eq. 14 with classifier-free label dropout.

    eps_fn(a_t, t, labels, is_null, s) -> (B, A). Each sample's label is replaced by the null
    label with probability ``label_dropout``, so one network learns both eps(.|s, y) and
    eps(.|s, null). Returns (loss, metrics) with loss = mean_B ||eps - eps_theta||^2 / A.
    """
    x = cfg_inputs(sched, key, actions, labels, label_dropout)
    return cfg_loss_from(eps_fn(x.a_t, x.t, x.labels, x.is_null, states), x)
