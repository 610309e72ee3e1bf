"""IQL (Kostrikov et al. 2021) as published: Q_1, Q_2, V (2 x 256 ReLU), expectile V, EMA
target Qs, and an AWR Gaussian actor; evaluated at the mean action.

One step follows IQL's order on one batch: actor (from the target Qs and the current V), then
V (expectile of the target Qs), then the Qs (TD target from the new V), then the target EMA.
The critic losses are ``qgdp_jax.critic``'s (qGDP's own eqs. 7-9); the actor loss reads the
critic but does not feed it, so the same actor update runs on qGDP's frozen critic
(``agents.shared.iql_awr``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from qgdp_jax import critic as iql_losses
from qgdp_jax.agents.common import (Baseline, BaselineConfig, GaussianActor, TrainState, adam,
                                    apply_gradients, ema, gaussian_log_prob, in_range, make_scan,
                                    new_train_state, positive, positive_int, relu_mlp)
from qgdp_jax.networks import apply_ensemble, critic_input, init_ensemble

NUM_Q = 2


@dataclasses.dataclass(frozen=True)
class IQLConfig(BaselineConfig):
    algo = "iql"
    knob = None
    knob_grid = (0.0,)

    learning_rate: float = 3e-4
    target_ema: float = 0.005
    expectile: float = 0.7   # locomotion; 0.9 antmaze (with r - 1)
    beta: float = 3.0        # AWR inverse temperature; 10 antmaze
    max_weight: float = 100.0
    hidden_dim: int = 256
    num_layers: int = 2
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    def validate(self) -> None:
        super().validate()
        positive("learning_rate", self.learning_rate)
        in_range("target_ema", self.target_ema, 0.0, 1.0, closed=True)
        in_range("expectile", self.expectile, 0.0, 1.0)
        positive("beta", self.beta)
        positive("max_weight", self.max_weight)
        positive_int("hidden_dim", self.hidden_dim)
        positive_int("num_layers", self.num_layers)
        if not self.log_std_min < self.log_std_max:
            from qgdp_jax.config import ConfigError
            raise ConfigError(f"need log_std_min < log_std_max, got {self.log_std_min!r}, "
                              f"{self.log_std_max!r}")


@struct.dataclass
class IQLState:
    actor: TrainState
    q: TrainState      # params stacked (2, ...): Q_1, Q_2
    target_q: object
    value: TrainState


def awr_loss(actor_params, actor_apply, observations, actions, q, v, beta: float,
             max_weight: float):
    """IQL's actor loss (AWR): -mean_B min(exp(beta (Q(s, a) - V(s))), max_weight)
    log pi(a | s). observations (B, S), actions (B, A), q and v (B,) (held fixed)."""
    w = jnp.minimum(jnp.exp(beta * jax.lax.stop_gradient(q - v)), max_weight)
    mean, log_std = actor_apply({"params": actor_params}, observations)
    loss = -(w * gaussian_log_prob(actions, mean, log_std)).mean()
    return loss, {"actor_loss": loss, "adv_weight": w.mean()}


def value_loss(v_params, v_apply, observations, q_target_min, expectile: float):
    """Eq. 7: mean_B L_2^tau(min_i Q_target_i(s, a) - V(s)); observations (B, S), q (B,)."""
    v = v_apply({"params": v_params}, observations)[..., 0]
    loss = iql_losses.value_loss(v, q_target_min, expectile)
    return loss, {"v_loss": loss, "v_mean": v.mean()}


def q_loss(q_params, q_net, batch, v_next, discount: float):
    """Eq. 9 for Q_1, Q_2: sum_i mean_B (Q_i(s, a) - r - gamma (1 - d) V(s'))^2; v_next (B,)."""
    q = apply_ensemble(q_net, q_params, critic_input(batch.observations, batch.actions))[..., 0]
    target = iql_losses.td_target(batch.rewards, batch.terminals, v_next, discount)
    loss = iql_losses.q_loss(q, target)
    return loss, {"q_loss": loss, "q_mean": q.mean()}


def make_critic_update(qnet, vnet, q_tx, v_tx, expectile: float, discount: float,
                       target_ema: float):
    """IQL's critic step ``(q_ts, target_q, v_ts, batch) -> (q_ts, target_q, v_ts, metrics)``:
    V on the target Qs' min, then Q_1, Q_2 towards r + gamma (1 - d) V_new(s'), then the EMA."""

    def critic_update(q_ts: TrainState, target_q, v_ts: TrainState, batch):
        s, a = batch.observations, batch.actions
        qt = apply_ensemble(qnet, target_q, critic_input(s, a))[..., 0].min(0)
        g_v, m_v = jax.grad(value_loss, has_aux=True)(v_ts.params, vnet.apply, s, qt, expectile)
        v_ts = apply_gradients(v_tx, v_ts, g_v)
        v_next = vnet.apply({"params": v_ts.params}, batch.next_observations)[..., 0]
        g_q, m_q = jax.grad(q_loss, has_aux=True)(q_ts.params, qnet, batch, v_next, discount)
        q_ts = apply_gradients(q_tx, q_ts, g_q)
        return q_ts, ema(target_q, q_ts.params, target_ema), v_ts, {**m_v, **m_q}

    return critic_update


def make_agent(cfg: IQLConfig, obs_dim: int, action_dim: int) -> Baseline:
    return _make_agent(cfg, int(obs_dim), int(action_dim))


@functools.lru_cache(maxsize=8)
def _make_agent(cfg: IQLConfig, obs_dim: int, action_dim: int) -> Baseline:
    actor = GaussianActor(action_dim, cfg.hidden_dim, cfg.num_layers, cfg.log_std_min,
                          cfg.log_std_max)
    qnet = relu_mlp(1, cfg.hidden_dim, cfg.num_layers)
    vnet = relu_mlp(1, cfg.hidden_dim, cfg.num_layers)
    actor_tx = adam(cfg.learning_rate, cfg.num_steps)  # cosine decay on the actor only
    q_tx = adam(cfg.learning_rate)
    v_tx = adam(cfg.learning_rate)

    def init(key, dataset=None):
        del dataset
        k_a, k_q, k_v = jax.random.split(key, 3)
        s, a = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
        qp = init_ensemble(qnet, k_q, NUM_Q, critic_input(s, a))
        return IQLState(new_train_state(actor_tx, actor.init(k_a, s)["params"]),
                        new_train_state(q_tx, qp), qp,
                        new_train_state(v_tx, vnet.init(k_v, s)["params"]))

    def q_min(q_params, s, a):
        """min_i Q_i(s, a): (B,)."""
        return apply_ensemble(qnet, q_params, critic_input(s, a))[..., 0].min(0)

    def value(v_params, s):
        return vnet.apply({"params": v_params}, s)[..., 0]

    def actor_update(actor_ts: TrainState, observations, actions, q, v):
        """One AWR step of the actor from fixed Q(s, a) and V(s) (B,): IQL's, or on a frozen
        critic of another method."""
        grads, m = jax.grad(awr_loss, has_aux=True)(actor_ts.params, actor.apply, observations,
                                                    actions, q, v, cfg.beta, cfg.max_weight)
        return apply_gradients(actor_tx, actor_ts, grads), m

    critic_update = make_critic_update(qnet, vnet, q_tx, v_tx, cfg.expectile, cfg.discount,
                                       cfg.target_ema)

    def train_step(state: IQLState, batch, key=None):
        del key
        s, a = batch.observations, batch.actions
        qt = q_min(state.target_q, s, a)
        new_actor, m_a = actor_update(state.actor, s, a, qt, value(state.value.params, s))
        q_ts, target, v_ts, m_c = critic_update(state.q, state.target_q, state.value, batch)
        return IQLState(new_actor, q_ts, target, v_ts), {**m_a, **m_c}

    def policy_params(state: IQLState):
        return state.actor.params

    def sample(params, states, knob=None, lam=None, key=None):
        """The mean action tanh(MLP(s)) (IQL's evaluation), clipped: (B, S) -> (B, A)."""
        del knob, lam, key
        mean, _ = actor.apply({"params": params}, states)
        return jnp.clip(mean * cfg.max_action, -cfg.max_action, cfg.max_action)

    extra = {"actor": actor, "qnet": qnet, "vnet": vnet, "q_min": q_min, "value": value,
             "actor_update": actor_update, "actor_tx": actor_tx, "critic_update": critic_update}
    return Baseline(cfg, obs_dim, action_dim, init, train_step,
                    make_scan(train_step, cfg.batch_size), policy_params, sample, extra)
