"""Diffusion-QL (Wang et al. 2023) as published: qGDP's eps-net (3 x 256 Mish, 16-d time
embedding; its null label stands in for the missing condition) as the policy, twin 3 x 256 Mish
critics, actor loss BC + eta (-Q_i(s, a^0) / mean|Q_j|) back-propagated through the whole T = 5
chain, per-task gradient-norm clipping, an EMA actor (0.995 every 5 steps from step 1000) that
draws the TD target's a' on s', cosine-decayed Adam on both. Evaluation: 50 candidates from
the actor, one drawn by softmax(min(Q_1, Q_2) / temperature) of the target critic (published:
temperature 1); the temperature is the test-time knob.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct

from qgdp_jax import critic as iql_losses
from qgdp_jax import diffusion, sampler
from qgdp_jax.agents.common import (Baseline, BaselineConfig, TrainState, adam, apply_gradients,
                                    check_chain, check_mish_backward, ema, in_range,
                                    make_scan, new_train_state, positive, positive_int,
                                    select_tree)
from qgdp_jax.networks import MLP, EpsNet, apply_ensemble, critic_input, init_ensemble

NUM_Q = 2


@dataclasses.dataclass(frozen=True)
class DQLConfig(BaselineConfig):
    algo = "dql"
    knob = "temperature"
    knob_grid = (0.1, 0.3, 1.0, 3.0, 10.0)

    num_steps: int = 2_000_000
    learning_rate: float = 3e-4
    target_ema: float = 0.005
    eta: float = 1.0
    max_grad_norm: float = 1.0  # per task (agents.task_defaults); 0 = no clipping
    ema_decay: float = 0.995
    ema_every: int = 5
    ema_start: int = 1000
    num_candidates: int = 50
    hidden_dim: int = 256
    num_layers: int = 3
    embed_dim: int = 16
    diffusion_steps: int = 5
    beta_min: float = 0.1
    beta_max: float = 10.0
    sample_variance: str = "posterior"  # DQL's p_sample: the posterior variance
    clip_denoised: bool = True
    # Mish's backward from its input alone in the eps-net and the critics (networks.
    # mish_recompute): the same updates to float rounding, fewer bytes per step
    mish_backward: str = "autodiff"
    # DQL's AntMaze backup (all but umaze): each target critic's max over backup_samples
    # actions of the EMA actor on s', then the min of the two; else one action
    max_q_backup: bool = False
    backup_samples: int = 10

    def validate(self) -> None:
        super().validate()
        from qgdp_jax.config import ConfigError
        positive("learning_rate", self.learning_rate)
        in_range("target_ema", self.target_ema, 0.0, 1.0, closed=True)
        positive("eta", self.eta)
        if not (isinstance(self.max_grad_norm, (int, float)) and self.max_grad_norm >= 0):
            raise ConfigError(f"max_grad_norm must be >= 0, got {self.max_grad_norm!r}")
        in_range("ema_decay", self.ema_decay, 0.0, 1.0)
        positive_int("ema_every", self.ema_every)
        if not (isinstance(self.ema_start, int) and self.ema_start >= 0):
            raise ConfigError(f"ema_start must be an integer >= 0, got {self.ema_start!r}")
        positive_int("num_candidates", self.num_candidates)
        positive_int("hidden_dim", self.hidden_dim)
        positive_int("num_layers", self.num_layers)
        positive_int("embed_dim", self.embed_dim)
        positive_int("diffusion_steps", self.diffusion_steps)
        check_chain(self)
        check_mish_backward(self)
        positive_int("backup_samples", self.backup_samples)


@struct.dataclass
class DQLState:
    actor: TrainState
    ema_actor: object
    critic: TrainState   # params stacked (2, ...)
    target_critic: object


def critic_loss(critic_params, critic_net, s, a, target):
    """DQL's critic loss: sum_i mean_B (Q_i(s, a) - y)^2, y = r + gamma (1 - d)
    min_i Q_target_i(s', a'), a' ~ EMA actor (B,), held fixed."""
    q = apply_ensemble(critic_net, critic_params, critic_input(s, a))[..., 0]
    loss = iql_losses.q_loss(q, target)
    return loss, {"critic_loss": loss, "q_mean": q.mean()}


def actor_loss(actor_params, bc_fn, sample_fn, q_fn, s, a, key, eta: float):
    """DQL: L_bc + eta L_q. L_bc: the unweighted eps-loss mean_{B,A} ||eps - eps_theta(a_t, t |
    s)||^2 (diffusion.cfg_loss, every label null); L_q = -mean_B Q_i(s, a^0) / mean_B |Q_j(s,
    a^0)| (the denominator held fixed), a^0 ~ the chain (differentiable), (i, j) = (1, 2) or
    (2, 1) with probability 1/2. q_fn(s, a) -> (2, B)."""
    k_bc, k_sample, k_pick = jax.random.split(key, 3)
    bc, _ = bc_fn(actor_params, k_bc, a, s)
    a0 = sample_fn(actor_params, s, k_sample)
    q = q_fn(s, a0)
    first = jax.random.bernoulli(k_pick)
    qi, qj = jnp.where(first, q[0], q[1]), jnp.where(first, q[1], q[0])
    lq = -qi.mean() / jax.lax.stop_gradient(jnp.abs(qj).mean())
    loss = bc + eta * lq
    return loss, {"actor_loss": loss, "bc_loss": bc, "q_loss": lq}


def make_agent(cfg: DQLConfig, obs_dim: int, action_dim: int) -> Baseline:
    return _make_agent(cfg, int(obs_dim), int(action_dim))


@functools.lru_cache(maxsize=8)
def _make_agent(cfg: DQLConfig, obs_dim: int, action_dim: int) -> Baseline:
    rm = cfg.mish_backward == "recompute"
    eps_net = EpsNet(action_dim, cfg.hidden_dim, cfg.num_layers, cfg.embed_dim,
                     recompute_mish=rm)
    critic_net = MLP(cfg.hidden_dim, cfg.num_layers, 1, recompute_mish=rm)
    sched = diffusion.make_schedule(cfg.diffusion_steps, cfg.beta_min, cfg.beta_max)
    actor_tx = adam(cfg.learning_rate, cfg.num_steps, cfg.max_grad_norm)
    critic_tx = adam(cfg.learning_rate, cfg.num_steps, cfg.max_grad_norm)

    def eps(params, *args):
        return eps_net.apply({"params": params}, *args)

    def bc_fn(params, key, a, s):
        """The unweighted eps-loss, every label null (eq. 14 without a condition)."""
        b = a.shape[0]
        return diffusion.cfg_loss(functools.partial(eps, params), sched, key, a, s,
                                  jnp.zeros((b,)), 1.0)

    def sample_fn(params, s, key):
        """One action per state from the chain (B, S) -> (B, A); differentiable in params."""
        return sampler.reverse_chain(sampler.null_eps(functools.partial(eps, params), s), sched,
                                     key, s.shape[0], action_dim,
                                     clip_denoised=cfg.clip_denoised,
                                     sample_variance=cfg.sample_variance,
                                     max_action=cfg.max_action)

    def q_all(critic_params, s, a):
        return apply_ensemble(critic_net, critic_params, critic_input(s, a))[..., 0]

    def init(key, dataset=None):
        del dataset
        k_a, k_c = jax.random.split(key)
        s, a = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
        ap = eps_net.init(k_a, a, jnp.zeros((1,), jnp.int32), jnp.zeros((1,)),
                          jnp.ones((1,), bool), s)["params"]
        cp = init_ensemble(critic_net, k_c, NUM_Q, critic_input(s, a))
        return DQLState(new_train_state(actor_tx, ap), ap, new_train_state(critic_tx, cp), cp)

    def next_value(ema_params, target_params, s_next, key):
        """The backup's value of s' (B,): min_i Q_target_i(s', a') with a' from the EMA actor,
        or with ``max_q_backup`` min_i max_k Q_target_i(s', a'_k) over backup_samples a'_k."""
        if not cfg.max_q_backup:
            return q_all(target_params, s_next, sample_fn(ema_params, s_next, key)).min(0)
        b, k = s_next.shape[0], cfg.backup_samples
        rep = jnp.repeat(s_next, k, axis=0)  # (B k, S), each state's k copies together
        q = q_all(target_params, rep, sample_fn(ema_params, rep, key))  # (2, B k)
        return q.reshape(NUM_Q, b, k).max(-1).min(0)

    def train_step(state: DQLState, batch, key):
        k_next, k_actor = jax.random.split(key)
        s, a = batch.observations, batch.actions
        q_next = next_value(state.ema_actor, state.target_critic, batch.next_observations,
                            k_next)
        target = iql_losses.td_target(batch.rewards, batch.terminals, q_next, cfg.discount)
        g_c, m_c = jax.grad(critic_loss, has_aux=True)(state.critic.params, critic_net, s, a,
                                                       target)
        critic = apply_gradients(critic_tx, state.critic, g_c)
        q_fn = functools.partial(q_all, critic.params)  # the updated critic, as DQL
        g_a, m_a = jax.grad(actor_loss, has_aux=True)(state.actor.params, bc_fn, sample_fn, q_fn,
                                                      s, a, k_actor, cfg.eta)
        actor = apply_gradients(actor_tx, state.actor, g_a)
        # DQL's step_ema: at (pre-increment) steps that are multiples of ema_every, from
        # ema_start on; before that the EMA actor stays the initial one
        step = state.actor.step
        due = (step % cfg.ema_every == 0) & (step >= cfg.ema_start)
        ema_actor = select_tree(due, ema(state.ema_actor, actor.params, 1.0 - cfg.ema_decay),
                                state.ema_actor)
        target_critic = ema(state.target_critic, critic.params, cfg.target_ema)
        return DQLState(actor, ema_actor, critic, target_critic), {**m_c, **m_a}

    def policy_params(state: DQLState):
        return {"actor": state.actor.params, "critic": state.target_critic}

    def sample(params, states, temperature=1.0, lam=None, key=None):
        """num_candidates actions per state from the actor, one drawn with probability
        softmax(min_i Q_target_i / temperature): (B, S) -> (B, A)."""
        del lam
        b, n = states.shape[0], cfg.num_candidates
        k_c, k_pick = jax.random.split(key)
        rep = jnp.repeat(states, n, axis=0)  # (B n, S)
        cand = sample_fn(params["actor"], rep, k_c)
        q = q_all(params["critic"], rep, cand).min(0).reshape(b, n)
        temp = jnp.broadcast_to(jnp.asarray(temperature, jnp.float32), (b,))[:, None]
        idx = jax.random.categorical(k_pick, q / temp, axis=-1)
        return cand.reshape(b, n, action_dim)[jnp.arange(b), idx]

    extra = {"eps_net": eps_net, "critic_net": critic_net, "schedule": sched, "bc_fn": bc_fn,
             "sample_fn": sample_fn, "q_all": q_all, "next_value": next_value}
    return Baseline(cfg, obs_dim, action_dim, init, train_step,
                    make_scan(train_step, cfg.batch_size), policy_params, sample, extra)
