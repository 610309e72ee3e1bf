"""Behaviour cloning: a Gaussian MLP (2 x 256 ReLU) with fixed std 0.1 fit by maximum
likelihood, Adam 1e-3 with cosine decay; evaluated at the mean action.

(Diffusion-BC, qGDP's own chain at lambda = 0, needs no training: ``agents.shared``.)
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

from qgdp_jax.agents.common import (Baseline, BaselineConfig, TrainState, adam, apply_gradients,
                                    gaussian_log_prob, make_scan, new_train_state, positive,
                                    positive_int, relu_mlp)


@dataclasses.dataclass(frozen=True)
class BCConfig(BaselineConfig):
    algo = "bc"
    knob = None
    knob_grid = (0.0,)

    learning_rate: float = 1e-3
    std: float = 0.1
    hidden_dim: int = 256
    num_layers: int = 2

    def validate(self) -> None:
        super().validate()
        positive("learning_rate", self.learning_rate)
        positive("std", self.std)
        positive_int("hidden_dim", self.hidden_dim)
        positive_int("num_layers", self.num_layers)


def nll_loss(params, apply_fn, batch, std: float):
    """-mean_B log N(a; mu(s), std^2 I) = mean_B [ sum_A (a - mu)^2 / (2 std^2) + A log std
    + A/2 log 2 pi ]. params: the mean MLP's; batch.observations (B, S), actions (B, A)."""
    mu = apply_fn({"params": params}, batch.observations)
    log_std = jnp.full((mu.shape[-1],), math.log(std), mu.dtype)
    loss = -gaussian_log_prob(batch.actions, mu, log_std).mean()
    return loss, {"bc_loss": loss, "mse": jnp.mean(jnp.square(mu - batch.actions))}


def make_agent(cfg: BCConfig, obs_dim: int, action_dim: int) -> Baseline:
    return _make_agent(cfg, int(obs_dim), int(action_dim))


@functools.lru_cache(maxsize=8)
def _make_agent(cfg: BCConfig, obs_dim: int, action_dim: int) -> Baseline:
    net = relu_mlp(action_dim, cfg.hidden_dim, cfg.num_layers)
    tx = adam(cfg.learning_rate, cfg.num_steps)
    loss = functools.partial(nll_loss, apply_fn=net.apply, std=cfg.std)

    def init(key, dataset=None):
        del dataset
        return new_train_state(tx, net.init(key, jnp.zeros((1, obs_dim)))["params"])

    def train_step(state: TrainState, batch, key=None):
        del key
        grads, metrics = jax.grad(loss, has_aux=True)(state.params, batch=batch)
        return apply_gradients(tx, state, grads), metrics

    def policy_params(state):
        return state.params

    def sample(params, states, knob=None, lam=None, key=None):
        """The mean action, clipped to the bounds: (B, S) -> (B, A)."""
        del knob, lam, key
        return jnp.clip(net.apply({"params": params}, states), -cfg.max_action, cfg.max_action)

    return Baseline(cfg, obs_dim, action_dim, init, train_step,
                    make_scan(train_step, cfg.batch_size),
                    policy_params, sample, {"loss": loss, "net": net})
