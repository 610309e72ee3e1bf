"""qGDP agent: immutable train states and pure, jitted step functions (Algorithm 1).

Critic phase: IQL (two Q nets, expectile V, EMA target) and the quantile network, updated together
from one batch per step. Labels: the frozen critic labels every dataset action once. Actor phase:
the conditional diffusion policy, trained classifier-free on (s, a, y).

    agent = make_agent(cfg, obs_dim, action_dim)
    state = agent.init(key)
    state, metrics = agent.critic_step(state, batch, key)        # one step, batch = Dataset
    state, metrics = agent.critic_scan(state, dataset, key, 1000) # 1000 steps in one dispatch
    counts = agent.label_counts(state, dataset)                 # eq. 12 counts, once
    state, metrics = agent.actor_scan(state, dataset, counts, key, 1000)
    actions = agent.sample(state.actor.params, states, q, lam, key)

All functions are pure (inputs are never modified) and compose under jit and vmap.
"""

from __future__ import annotations

import dataclasses
import functools
import operator
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from qgdp_jax import critic as iql
from qgdp_jax import diffusion, labels, quantile, sampler
from qgdp_jax.config import QGDPConfig
from qgdp_jax.data import Dataset, sample_indices, take
from qgdp_jax.networks import (MLP, EpsNet, apply_ensemble, apply_members, critic_input,
                               init_ensemble, monotone_quantiles, stack_trees)

NUM_Q = 2  # two Q networks, min over their targets (IQL)
# Member indices of the packed critic stack.
Q_MEMBERS = slice(0, NUM_Q)
V_MEMBER = 2
Z_MEMBER = 3
NUM_CRITIC_MEMBERS = 4


@struct.dataclass
class CriticState:
    """The critic phase's networks, packed for speed (see ``make_agent``).

    params: one stacked pytree with leading axis 4 = [Q_1, Q_2, V, quantile], all of the same
    padded shape (input obs+action, output N); target_q: the EMA of members [Q_1, Q_2]; one Adam
    state over params. Use ``agent.q_value``, ``agent.value``, ``agent.quantiles`` to read them.
    """

    params: Any
    target_q: Any
    opt_state: Any
    step: jax.Array


@struct.dataclass
class ActorState:
    params: Any
    opt_state: Any
    step: jax.Array


@struct.dataclass
class AgentState:
    critic: CriticState
    actor: ActorState


@struct.dataclass
class ActorBatch:
    """observations (B, S), actions (B, A), counts (B,) int32 = eq. 12's exceed counts."""

    observations: jax.Array
    actions: jax.Array
    counts: jax.Array


@dataclasses.dataclass(frozen=True)
class Networks:
    """critic: the one padded MLP shape shared by Q_1, Q_2, V and the quantile net; eps: the
    diffusion policy's noise predictor."""

    critic: MLP
    eps: EpsNet


def make_networks(cfg: QGDPConfig, action_dim: int) -> Networks:
    h, l, rm = cfg.hidden_dim, cfg.num_layers, cfg.mish_backward == "recompute"
    return Networks(critic=MLP(h, l, cfg.num_quantiles, rm),
                    eps=EpsNet(action_dim, h, l, cfg.embed_dim, cfg.label_scale, rm))


class Agent(NamedTuple):
    """Pure functions bound to one config and one (obs_dim, action_dim)."""

    config: QGDPConfig
    obs_dim: int
    action_dim: int
    networks: Networks
    schedule: diffusion.Schedule
    init: Callable
    critic_step: Callable
    actor_step: Callable
    critic_scan: Callable
    actor_scan: Callable
    label_counts: Callable
    labels_for: Callable
    q_value: Callable
    value: Callable
    quantiles: Callable
    eps: Callable
    sample: Callable


def make_agent(cfg: QGDPConfig, obs_dim: int, action_dim: int) -> Agent:
    """Build the agent's pure functions. Shapes: observations (B, obs_dim), actions (B, action_dim).

    Cached per (config, dims): the agent is immutable, and handing out the same function objects
    lets programs jitted around them (grid evaluators, training phases) be reused in a process.
    Keyword or positional, Python or numpy integer dims: one cache entry.
    """
    return _make_agent(cfg, operator.index(obs_dim), operator.index(action_dim))


@functools.lru_cache(maxsize=16)
def _make_agent(cfg: QGDPConfig, obs_dim: int, action_dim: int) -> Agent:
    if obs_dim < 1 or action_dim < 1:
        raise ValueError(f"obs_dim and action_dim must be >= 1, got {obs_dim}, {action_dim}")
    nets = make_networks(cfg, action_dim)
    sched = diffusion.make_schedule(cfg.diffusion_steps, cfg.beta_min, cfg.beta_max)
    taus = jnp.asarray(quantile.quantile_levels(cfg.num_quantiles))
    critic_tx = optax.adam(cfg.learning_rate)
    actor_tx = optax.adam(cfg.learning_rate)

    # ---- init -------------------------------------------------------------------------
    def init(key: jax.Array) -> AgentState:
        k_c, k_e = jax.random.split(key)
        s = jnp.zeros((1, obs_dim))
        a = jnp.zeros((1, action_dim))
        params = init_ensemble(nets.critic, k_c, NUM_CRITIC_MEMBERS, critic_input(s, a))
        q_params = members(params, Q_MEMBERS)
        eps_params = nets.eps.init(k_e, a, jnp.zeros((1,), jnp.int32), jnp.zeros((1,)),
                                   jnp.zeros((1,), bool), s)["params"]
        zero = jnp.zeros((), jnp.int32)
        return AgentState(
            critic=CriticState(params, q_params, critic_tx.init(params), zero),
            actor=ActorState(eps_params, actor_tx.init(eps_params), zero))

    # ---- networks as functions of params ----------------------------------------------
    # Packing: Q_1, Q_2, V and the quantile net have one padded shape (input obs+action, output
    # N). V and the quantile net read the state with the action slots zeroed, so their action
    # weights get zero gradient and never move; Q and V read only output column 0. Each is thus
    # exactly the paper's separate network, while a critic step runs every layer of all seven
    # forward passes (2 Q, V(s), quantiles(s), 2 target Q, V(s')) as ONE batched matmul: the step
    # is launch-bound on a GPU at one seed, so fewer, larger kernels are what makes it fast.
    # (cfg.critic_pass="split" trades that for no backward pass through the frozen three.)
    zeros_a = lambda s: jnp.concatenate([s, jnp.zeros(s.shape[:-1] + (action_dim,), s.dtype)], -1)

    def q_value(target_q, s, a):
        """min over the two (target) Q nets: (B,). target_q: stacked (2, ...) params."""
        return apply_ensemble(nets.critic, target_q, critic_input(s, a))[..., 0].min(0)

    def value(critic_params, s):
        """V(s): (B,)."""
        return nets.critic.apply({"params": members(critic_params, V_MEMBER)}, zeros_a(s))[..., 0]

    def quantiles(critic_params, s):
        """(B, N) non-crossing quantiles of Q under the behaviour policy."""
        raw = nets.critic.apply({"params": members(critic_params, Z_MEMBER)}, zeros_a(s))
        return monotone_quantiles(raw)

    def eps(eps_params, a_t, t, label, is_null, s):
        return nets.eps.apply({"params": eps_params}, a_t, t, label, is_null, s)

    # ---- critic phase -----------------------------------------------------------------
    def critic_loss(params, target_q, batch: Dataset):
        sa = critic_input(batch.observations, batch.actions)
        s0 = zeros_a(batch.observations)
        s0_next = zeros_a(batch.next_observations)
        frozen = jax.lax.stop_gradient
        # members: Q_1, Q_2, V, Z (trainable) | target Q_1, Q_2, V on s' (frozen)
        v_copy = frozen(members(params, slice(V_MEMBER, V_MEMBER + 1)))
        if cfg.critic_pass == "packed":  # (7, B, N) in one pass
            # kept exactly as the recorded runs compiled it: building the same stack another way
            # (e.g. concatenating the two groups) changed float rounding under the seeds' vmap
            stack = stack_trees([params, frozen(target_q), v_copy])
            inputs = jnp.stack([sa, sa, s0, s0, sa, sa, s0_next])
            out = apply_members(nets.critic, stack, inputs)
            out_frozen = frozen(out[NUM_CRITIC_MEMBERS:])
        else:  # (4, B, N) with gradients, (3, B, N) forward only: no backward of frozen members
            out = apply_members(nets.critic, params, jnp.stack([sa, sa, s0, s0]))
            out_frozen = frozen(apply_members(nets.critic, stack_trees([frozen(target_q), v_copy]),
                                              jnp.stack([sa, sa, s0_next])))
        q = out[Q_MEMBERS, :, 0]
        v = out[V_MEMBER, :, 0]
        z = monotone_quantiles(out[Z_MEMBER])
        q_target_min = out_frozen[:NUM_Q, :, 0].min(0)
        v_next = out_frozen[NUM_Q, :, 0]
        target = iql.td_target(batch.rewards, batch.terminals, v_next, cfg.discount)
        loss_q = iql.q_loss(q, target)
        loss_v = iql.value_loss(v, q_target_min, cfg.expectile)
        loss_z = quantile.quantile_regression_loss(z, q_target_min, taus)
        metrics = {"q_loss": loss_q, "v_loss": loss_v, "quantile_loss": loss_z,
                   "q_mean": q.mean(), "v_mean": v.mean()}
        return loss_q + loss_v + loss_z, metrics

    def critic_step(state: AgentState, batch: Dataset, key: jax.Array | None = None):
        """One IQL + quantile update. (key is unused: the critic phase is deterministic given
        the batch; it is kept for the uniform step signature.)"""
        del key
        c = state.critic
        grads, metrics = jax.grad(critic_loss, has_aux=True)(c.params, c.target_q, batch)
        updates, opt_state = critic_tx.update(grads, c.opt_state, c.params)
        params = optax.apply_updates(c.params, updates)
        target_q = iql.ema(c.target_q, members(params, Q_MEMBERS), cfg.target_ema)
        return state.replace(critic=CriticState(params, target_q, opt_state, c.step + 1)), metrics

    def critic_scan(state: AgentState, dataset: Dataset, key: jax.Array, num_steps: int):
        """``num_steps`` critic steps in one lax.scan, batches drawn inside. Metrics: chunk means."""
        n = dataset.observations.shape[0]

        def body(st, k):
            batch = take(dataset, sample_indices(k, n, cfg.batch_size))
            return critic_step(st, batch)

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_steps),
                                      unroll=min(cfg.scan_unroll, num_steps))
        return state, jax.tree.map(jnp.mean, metrics)

    # ---- labels -----------------------------------------------------------------------
    def label_counts(state: AgentState, dataset: Dataset, chunk: int = 65_536) -> jax.Array:
        """Eq. 12 counts for every dataset transition from the frozen critic: (n,) int32.

        Computed once (the critic does not change in the actor phase), in chunks to bound memory.
        """
        c = state.critic
        n = dataset.observations.shape[0]
        chunk = min(chunk, n)
        pad = (-n) % chunk
        s = jnp.pad(dataset.observations, ((0, pad), (0, 0))).reshape(-1, chunk, obs_dim)
        a = jnp.pad(dataset.actions, ((0, pad), (0, 0))).reshape(-1, chunk, action_dim)

        def one(xs):
            s_c, a_c = xs
            return labels.exceed_counts(q_value(c.target_q, s_c, a_c),
                                        quantiles(c.params, s_c))

        return jax.lax.map(one, (s, a)).reshape(-1)[:n]

    def labels_for(key, counts):
        return labels.labels_for_batch(cfg.variant, key, counts, cfg.num_quantiles, cfg.label_unit)

    # ---- actor phase ------------------------------------------------------------------
    def actor_loss(eps_params, batch: ActorBatch, key):
        k_label, k_loss = jax.random.split(key)
        y = labels_for(k_label, batch.counts)
        eps_fn = lambda *args: eps(eps_params, *args)
        return diffusion.cfg_loss(eps_fn, sched, k_loss, batch.actions, batch.observations, y,
                                  cfg.label_dropout)

    def actor_step(state: AgentState, batch: ActorBatch, key: jax.Array):
        a = state.actor
        grads, metrics = jax.grad(actor_loss, has_aux=True)(a.params, batch, key)
        updates, opt_state = actor_tx.update(grads, a.opt_state, a.params)
        params = optax.apply_updates(a.params, updates)
        return state.replace(actor=ActorState(params, opt_state, a.step + 1)), metrics

    def actor_scan(state: AgentState, dataset: Dataset, counts: jax.Array, key: jax.Array,
                   num_steps: int):
        n = dataset.observations.shape[0]

        def body(st, k):
            k_idx, k_step = jax.random.split(k)
            idx = sample_indices(k_idx, n, cfg.batch_size)
            batch = ActorBatch(jnp.take(dataset.observations, idx, axis=0),
                               jnp.take(dataset.actions, idx, axis=0), jnp.take(counts, idx))
            return actor_step(st, batch, k_step)

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_steps),
                                      unroll=min(cfg.scan_unroll, num_steps))
        return state, jax.tree.map(jnp.mean, metrics)

    # ---- sampling ---------------------------------------------------------------------
    def sample(eps_params, states, quantile_label, guidance, key):
        """Actions (B, A) for states (B, S) at quantile q and guidance lambda (eq. 15-16)."""
        eps_fn = lambda *args: eps(eps_params, *args)
        return sampler.sample_actions(eps_fn, sched, key, states, quantile_label, guidance,
                                      action_dim, clip_denoised=cfg.clip_denoised,
                                      sample_variance=cfg.sample_variance,
                                      max_action=cfg.max_action)

    return Agent(cfg, obs_dim, action_dim, nets, sched, init, critic_step, actor_step,
                 critic_scan, actor_scan, label_counts, labels_for, q_value, value, quantiles, eps,
                 sample)


def members(stacked, index):
    """Member(s) of a stacked params pytree: an int drops the axis, a slice keeps it."""
    return jax.tree.map(lambda x: x[index], stacked)


CRITIC_PHASE, ACTOR_PHASE = 0, 1


def dispatch_key(key: jax.Array, phase: int, chunk) -> jax.Array:
    """The key of dispatch ``chunk`` of ``phase``: fold_in(fold_in(key, phase), chunk). The same
    schedule drives ``make_train`` and the chunked driver (``qgdp_jax.training``), so the two give
    the same result for the same key, and a resumed run redraws exactly the keys it would have."""
    return jax.random.fold_in(jax.random.fold_in(key, phase), chunk)


def make_train(cfg: QGDPConfig, obs_dim: int, action_dim: int):
    """purejaxrl-style: returns ``train(key, dataset) -> (AgentState, metrics)``, the whole of
    Algorithm 1 as one jittable function (critic phase, labels, actor phase as nested scans).

    Seeds train together with ``jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, dataset)``.
    The key initialises the agent and, through ``dispatch_key``, draws every dispatch's batches.
    Metrics: {"critic": per-dispatch means (C, ...), "actor": (A, ...)}, where C and A are the
    number of ``steps_per_dispatch`` chunks (the last chunk may be shorter).
    """
    agent = make_agent(cfg, obs_dim, action_dim)
    spd = cfg.steps_per_dispatch

    def run_phase(scan_fn, state, key, phase, total):
        full, rest = divmod(total, spd)
        metrics = []
        if full:
            state, m = jax.lax.scan(lambda st, c: scan_fn(st, dispatch_key(key, phase, c), spd),
                                    state, jnp.arange(full))
            metrics.append(m)
        if rest:
            state, m = scan_fn(state, dispatch_key(key, phase, full), rest)
            metrics.append(jax.tree.map(lambda x: x[None], m))
        if not metrics:
            return state, {}
        return state, jax.tree.map(lambda *xs: jnp.concatenate(xs), *metrics)

    def train(key: jax.Array, dataset: Dataset):
        state = agent.init(key)
        state, m_critic = run_phase(lambda st, k, n: agent.critic_scan(st, dataset, k, n), state,
                                    key, CRITIC_PHASE, cfg.critic_steps)
        counts = agent.label_counts(state, dataset)
        state, m_actor = run_phase(lambda st, k, n: agent.actor_scan(st, dataset, counts, k, n),
                                   state, key, ACTOR_PHASE, cfg.actor_steps)
        return state, {"critic": m_critic, "actor": m_actor}

    return agent, train
