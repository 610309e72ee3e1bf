"""TD3+BC (Fujimoto & Gu 2021) as published: 2 x 256 ReLU deterministic actor (tanh) and twin
critics, target policy smoothing (noise 0.2 clipped at 0.5), policy and target updates every 2nd
step, actor loss -lambda Q_1(s, pi(s)) + (pi(s) - a)^2 with lambda = alpha / mean|Q_1|,
observations normalized by the dataset's (s - mean) / (std + 1e-3).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from qgdp_jax import critic as iql_losses
from qgdp_jax.agents.common import (Baseline, BaselineConfig, ObsStats, TrainState, adam,
                                    apply_gradients, ema, in_range, make_scan, new_train_state,
                                    obs_stats, positive, positive_int, relu_mlp, select_tree)
from qgdp_jax.networks import apply_ensemble, critic_input, init_ensemble

NUM_Q = 2


@dataclasses.dataclass(frozen=True)
class TD3BCConfig(BaselineConfig):
    algo = "td3bc"
    knob = None
    knob_grid = (0.0,)

    learning_rate: float = 3e-4
    target_ema: float = 0.005
    alpha: float = 2.5
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    policy_delay: int = 2
    obs_eps: float = 1e-3
    hidden_dim: int = 256
    num_layers: int = 2

    def validate(self) -> None:
        super().validate()
        positive("learning_rate", self.learning_rate)
        in_range("target_ema", self.target_ema, 0.0, 1.0, closed=True)
        positive("alpha", self.alpha)
        positive("policy_noise", self.policy_noise)
        positive("noise_clip", self.noise_clip)
        positive_int("policy_delay", self.policy_delay)
        positive("obs_eps", self.obs_eps)
        positive_int("hidden_dim", self.hidden_dim)
        positive_int("num_layers", self.num_layers)


@struct.dataclass
class TD3BCState:
    actor: TrainState
    critic: TrainState   # params stacked (2, ...): Q_1, Q_2
    target_actor: object
    target_critic: object
    obs: ObsStats


def critic_loss(critic_params, critic_net, s, a, target):
    """TD3's critic loss: sum_i mean_B (Q_i(s, a) - y)^2, y (B,) held fixed; s normalized
    (B, S), a (B, A)."""
    q = apply_ensemble(critic_net, critic_params, critic_input(s, a))[..., 0]
    loss = iql_losses.q_loss(q, target)
    return loss, {"critic_loss": loss, "q_mean": q.mean()}


def actor_loss(actor_params, actor_fn, q1_fn, s, a, alpha: float):
    """TD3+BC: -lambda mean_B Q_1(s, pi(s)) + mean_{B,A} (pi(s) - a)^2, lambda = alpha /
    mean_B |Q_1(s, pi(s))| (held fixed). s normalized (B, S), a (B, A)."""
    pi = actor_fn(actor_params, s)
    q = q1_fn(s, pi)
    lam = jax.lax.stop_gradient(alpha / jnp.abs(q).mean())
    bc = jnp.mean(jnp.square(pi - a))
    loss = -lam * q.mean() + bc
    return loss, {"actor_loss": loss, "bc_mse": bc, "lambda": lam}


def make_agent(cfg: TD3BCConfig, obs_dim: int, action_dim: int) -> Baseline:
    return _make_agent(cfg, int(obs_dim), int(action_dim))


@functools.lru_cache(maxsize=8)
def _make_agent(cfg: TD3BCConfig, obs_dim: int, action_dim: int) -> Baseline:
    actor_net = relu_mlp(action_dim, cfg.hidden_dim, cfg.num_layers)
    critic_net = relu_mlp(1, cfg.hidden_dim, cfg.num_layers)
    actor_tx, critic_tx = adam(cfg.learning_rate), adam(cfg.learning_rate)

    def pi(params, s):
        return cfg.max_action * jnp.tanh(actor_net.apply({"params": params}, s))

    def normalize(stats: ObsStats, s):
        return (s - stats.mean) / (stats.std + cfg.obs_eps)

    def init(key, dataset):
        k_a, k_c = jax.random.split(key)
        s, a = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
        ap = actor_net.init(k_a, s)["params"]
        cp = init_ensemble(critic_net, k_c, NUM_Q, critic_input(s, a))
        return TD3BCState(new_train_state(actor_tx, ap), new_train_state(critic_tx, cp), ap, cp,
                          obs_stats(dataset))

    def train_step(state: TD3BCState, batch, key):
        s = normalize(state.obs, batch.observations)
        s_next = normalize(state.obs, batch.next_observations)
        a = batch.actions
        noise = jnp.clip(cfg.policy_noise * jax.random.normal(key, a.shape),
                         -cfg.noise_clip, cfg.noise_clip)
        a_next = jnp.clip(pi(state.target_actor, s_next) + noise, -cfg.max_action, cfg.max_action)
        q_next = apply_ensemble(critic_net, state.target_critic,
                                critic_input(s_next, a_next))[..., 0].min(0)
        target = iql_losses.td_target(batch.rewards, batch.terminals, q_next, cfg.discount)
        g_c, m_c = jax.grad(critic_loss, has_aux=True)(state.critic.params, critic_net, s, a,
                                                       target)
        critic = apply_gradients(critic_tx, state.critic, g_c)

        # delayed policy and target updates: every policy_delay-th step (TD3's total_it counts
        # from 1). Under the seeds' vmap both branches run anyway, so a select costs nothing more.
        q1 = lambda s_, a_: critic_net.apply(
            {"params": jax.tree.map(lambda x: x[0], critic.params)}, critic_input(s_, a_))[..., 0]
        g_a, m_a = jax.grad(actor_loss, has_aux=True)(state.actor.params, pi, q1, s, a, cfg.alpha)
        due = (critic.step % cfg.policy_delay) == 0
        actor = select_tree(due, apply_gradients(actor_tx, state.actor, g_a), state.actor)
        target_actor = select_tree(due, ema(state.target_actor, actor.params, cfg.target_ema),
                                   state.target_actor)
        target_critic = select_tree(due, ema(state.target_critic, critic.params, cfg.target_ema),
                                    state.target_critic)
        return (TD3BCState(actor, critic, target_actor, target_critic, state.obs),
                {**m_c, **m_a})

    def policy_params(state: TD3BCState):
        return {"actor": state.actor.params, "obs": state.obs}

    def sample(params, states, knob=None, lam=None, key=None):
        """pi(normalized s), deterministic: (B, S) -> (B, A)."""
        del knob, lam, key
        return pi(params["actor"], normalize(params["obs"], states))

    extra = {"pi": pi, "normalize": normalize, "actor_net": actor_net, "critic_net": critic_net}
    return Baseline(cfg, obs_dim, action_dim, init, train_step,
                    make_scan(train_step, cfg.batch_size), policy_params, sample, extra)
