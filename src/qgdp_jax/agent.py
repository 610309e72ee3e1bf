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
    seed_state = jax.vmap(agent.init)(seed_keys)                # S seeds: leading seed axis
    seed_state, metrics = agent.seeds.critic_scan(seed_state, dataset, seed_keys, 1000)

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
                               eps_members, fold_members, init_ensemble, mlp_members,
                               monotone_quantiles, stack_trees, unfold_members)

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


class SeedSteps(NamedTuple):
    """The agent's steps and scans for S seeds at once, the seed axis folded into the networks'
    member axis (``QGDPConfig.seed_batching="fold"``): the same signatures as the one-seed
    functions, with a leading seed axis on the state, the keys and the counts (the dataset is
    shared). Equal to ``jax.vmap`` of the one-seed functions up to float rounding."""

    critic_step: Callable
    actor_step: Callable
    critic_scan: Callable
    actor_scan: Callable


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
    seeds: SeedSteps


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
    # A critic step is: member groups (stacked params and inputs) -> their forward passes ->
    # losses. The three parts are separate so that several seeds' steps (``agent.seeds``) can
    # run the middle one with the seed axis folded into the member axis; one seed composes them
    # in ``critic_loss``, exactly as before.
    frozen = jax.lax.stop_gradient

    def critic_groups(params, target_q, batch: Dataset):
        """[(stacked params (E, ...), inputs (E, B, obs+act))]: one group of 7 members
        ("packed"), or the 4 trainable ones and the 3 frozen ones ("split")."""
        sa = critic_input(batch.observations, batch.actions)
        s0 = zeros_a(batch.observations)
        s0_next = zeros_a(batch.next_observations)
        # members: Q_1, Q_2, V, Z (trainable) | target Q_1, Q_2, V on s' (frozen)
        v_copy = frozen(members(params, slice(V_MEMBER, V_MEMBER + 1)))
        if cfg.critic_pass == "packed":  # (7, B, N) in one pass
            # kept exactly as the recorded runs compiled it: building the same stack another way
            # (e.g. concatenating the two groups) changed float rounding under the seeds' vmap
            return [(stack_trees([params, frozen(target_q), v_copy]),
                     jnp.stack([sa, sa, s0, s0, sa, sa, s0_next]))]
        # (4, B, N) with gradients, (3, B, N) forward only: no backward of frozen members
        return [(params, jnp.stack([sa, sa, s0, s0])),
                (stack_trees([frozen(target_q), v_copy]), jnp.stack([sa, sa, s0_next]))]

    def critic_losses(outs, batch: Dataset):
        """Eqs. 7, 9, 10 from the groups' outputs [(E, B, N)]: (total loss, metrics)."""
        if cfg.critic_pass == "packed":
            out = outs[0]
            out_frozen = frozen(out[NUM_CRITIC_MEMBERS:])
        else:
            out, out_frozen = outs[0], frozen(outs[1])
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

    def critic_loss(params, target_q, batch: Dataset):
        outs = [apply_members(nets.critic, p, x) for p, x in critic_groups(params, target_q, batch)]
        return critic_losses(outs, batch)

    def critic_update(c: CriticState, grads) -> CriticState:
        """Adam on the packed params, then the EMA of the target Q nets."""
        updates, opt_state = critic_tx.update(grads, c.opt_state, c.params)
        params = optax.apply_updates(c.params, updates)
        target_q = iql.ema(c.target_q, members(params, Q_MEMBERS), cfg.target_ema)
        return CriticState(params, target_q, opt_state, c.step + 1)

    def critic_step(state: AgentState, batch: Dataset, key: jax.Array | None = None):
        """One IQL + quantile update. (key is unused: the critic phase is deterministic given
        the batch; it is kept for the uniform step signature.)"""
        del key
        c = state.critic
        grads, metrics = jax.grad(critic_loss, has_aux=True)(c.params, c.target_q, batch)
        return state.replace(critic=critic_update(c, grads)), metrics

    def critic_scan(state: AgentState, dataset: Dataset, key: jax.Array, num_steps: int):
        """``num_steps`` critic steps in one lax.scan, batches drawn inside. Metrics: chunk
        means."""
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
    def actor_inputs(batch: ActorBatch, key):
        """Labels (eq. 12/13) and eq. 14's noised inputs for one batch."""
        k_label, k_loss = jax.random.split(key)
        y = labels_for(k_label, batch.counts)
        return diffusion.cfg_inputs(sched, k_loss, batch.actions, y, cfg.label_dropout)

    def actor_loss(eps_params, batch: ActorBatch, key):
        x = actor_inputs(batch, key)
        pred = eps(eps_params, x.a_t, x.t, x.labels, x.is_null, batch.observations)
        return diffusion.cfg_loss_from(pred, x)

    def actor_update(a: ActorState, grads) -> ActorState:
        updates, opt_state = actor_tx.update(grads, a.opt_state, a.params)
        return ActorState(optax.apply_updates(a.params, updates), opt_state, a.step + 1)

    def actor_step(state: AgentState, batch: ActorBatch, key: jax.Array):
        grads, metrics = jax.grad(actor_loss, has_aux=True)(state.actor.params, batch, key)
        return state.replace(actor=actor_update(state.actor, grads)), metrics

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

    # ---- several seeds in one program ------------------------------------------------
    # The same updates as jax.vmap(critic_step) / jax.vmap(actor_step) over a leading seed axis
    # of the state, batch and keys, but the networks' forward and backward passes run with the
    # seed axis folded into the member axis: each layer of S seeds' packed critic is one batched
    # matmul over S x 7 (or S x 4 and S x 3) members, and the actor's over S members (its
    # embedding blocks over S x 2), instead of dots with a seed and a member batch axis. Seeds
    # stay independent: the loss is the sum of the seeds' losses, so each seed's parameters get
    # exactly their own seed's gradient; Adam and the EMA are vmapped (elementwise) per seed.
    rm = cfg.mish_backward == "recompute"

    def seeds_critic_loss(params, target_q, batch: Dataset):
        groups = jax.vmap(critic_groups)(params, target_q, batch)
        n_seeds = batch.observations.shape[0]
        outs = [unfold_members(mlp_members(fold_members(p), fold_members(x), rm), n_seeds)
                for p, x in groups]
        total, metrics = jax.vmap(critic_losses)(outs, batch)
        return total.sum(), metrics

    def seeds_critic_step(state: AgentState, batch: Dataset):
        """``critic_step`` of S seeds: state and batch with a leading seed axis S."""
        c = state.critic
        grads, metrics = jax.grad(seeds_critic_loss, has_aux=True)(c.params, c.target_q, batch)
        return state.replace(critic=jax.vmap(critic_update)(c, grads)), metrics

    def seeds_actor_loss(eps_params, batch: ActorBatch, keys):
        x = jax.vmap(actor_inputs)(batch, keys)
        pred = eps_members(eps_params, x.a_t, x.t, x.labels, x.is_null, batch.observations,
                           embed_dim=cfg.embed_dim, label_scale=cfg.label_scale,
                           recompute_mish=rm)
        total, metrics = jax.vmap(diffusion.cfg_loss_from)(pred, x)
        return total.sum(), metrics

    def seeds_actor_step(state: AgentState, batch: ActorBatch, keys: jax.Array):
        """``actor_step`` of S seeds: state, batch and keys (S,) with a leading seed axis."""
        grads, metrics = jax.grad(seeds_actor_loss, has_aux=True)(state.actor.params, batch, keys)
        return state.replace(actor=jax.vmap(actor_update)(state.actor, grads)), metrics

    def step_keys(keys, num_steps):
        """(S,) keys -> (num_steps, S): seed i's keys are those ``*_scan`` draws from keys[i]."""
        return jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, num_steps))(keys), 0, 1)

    def seeds_critic_scan(state: AgentState, dataset: Dataset, keys: jax.Array, num_steps: int):
        """``critic_scan`` of S seeds (state, keys with a leading seed axis; one dataset)."""
        n = dataset.observations.shape[0]

        def body(st, k):
            batch = jax.vmap(lambda kk: take(dataset, sample_indices(kk, n, cfg.batch_size)))(k)
            return seeds_critic_step(st, batch)

        state, metrics = jax.lax.scan(body, state, step_keys(keys, num_steps),
                                      unroll=min(cfg.scan_unroll, num_steps))
        return state, jax.tree.map(lambda x: jnp.mean(x, axis=0), metrics)

    def seeds_actor_scan(state: AgentState, dataset: Dataset, counts: jax.Array, keys: jax.Array,
                         num_steps: int):
        """``actor_scan`` of S seeds; counts (S, n): each seed's own labels."""
        n = dataset.observations.shape[0]

        def one_batch(k, cnt):
            k_idx, k_step = jax.random.split(k)
            idx = sample_indices(k_idx, n, cfg.batch_size)
            return ActorBatch(jnp.take(dataset.observations, idx, axis=0),
                              jnp.take(dataset.actions, idx, axis=0), jnp.take(cnt, idx)), k_step

        def body(st, k):
            batch, k_step = jax.vmap(one_batch)(k, counts)
            return seeds_actor_step(st, batch, k_step)

        state, metrics = jax.lax.scan(body, state, step_keys(keys, num_steps),
                                      unroll=min(cfg.scan_unroll, num_steps))
        return state, jax.tree.map(lambda x: jnp.mean(x, axis=0), metrics)

    seeds = SeedSteps(seeds_critic_step, seeds_actor_step, seeds_critic_scan, seeds_actor_scan)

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
                 sample, seeds)


def members(stacked, index):
    """Member(s) of a stacked params pytree: an int drops the axis, a slice keeps it."""
    return jax.tree.map(lambda x: x[index], stacked)


CRITIC_PHASE, ACTOR_PHASE = 0, 1


def dispatch_key(key: jax.Array, phase: int, chunk) -> jax.Array:
    """The key of dispatch ``chunk`` of ``phase``: fold_in(fold_in(key, phase), chunk). The same
    schedule drives ``make_train`` and the chunked driver (``qgdp_jax.runs.training``), so the two
    give the same result for the same key, and a resumed run redraws exactly the keys it would
    have."""
    return jax.random.fold_in(jax.random.fold_in(key, phase), chunk)


def seed_scans(agent: Agent) -> tuple[Callable, Callable]:
    """(critic_scan, actor_scan) over a leading seed axis of the state and keys (and counts),
    the dataset shared: ``agent.seeds``' folded scans when ``seed_batching="fold"`` and more
    than one seed, else ``jax.vmap`` of the one-seed scans (so one seed runs as it always did)."""
    vmapped = (jax.vmap(agent.critic_scan, in_axes=(0, None, 0, None)),
               jax.vmap(agent.actor_scan, in_axes=(0, None, 0, 0, None)))
    if agent.config.seed_batching == "vmap":
        return vmapped

    def by_seeds(i):
        def scan(state, *args):
            fold = state.critic.step.shape[0] > 1
            return ((agent.seeds.critic_scan, agent.seeds.actor_scan)[i] if fold
                    else vmapped[i])(state, *args)
        return scan

    return by_seeds(0), by_seeds(1)


def _run_phase(scan_fn, state, key, phase, total, spd, seed_axis=False):
    """``total`` steps of one phase as chunks of ``spd`` (nested scans); metrics (chunks, ...),
    or (seeds, chunks, ...) with ``seed_axis`` (key then holds one key per seed)."""
    chunk_key = ((lambda c: jax.vmap(lambda k: dispatch_key(k, phase, c))(key)) if seed_axis
                 else (lambda c: dispatch_key(key, phase, c)))
    full, rest = divmod(total, spd)
    metrics = []
    if full:
        state, m = jax.lax.scan(lambda st, c: scan_fn(st, chunk_key(c), spd), state,
                                jnp.arange(full))
        metrics.append(m)
    if rest:
        state, m = scan_fn(state, chunk_key(full), rest)
        metrics.append(jax.tree.map(lambda x: x[None], m))
    if not metrics:
        return state, {}
    m = jax.tree.map(lambda *xs: jnp.concatenate(xs), *metrics)
    return state, (jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), m) if seed_axis else m)


def make_train(cfg: QGDPConfig, obs_dim: int, action_dim: int):
    """purejaxrl-style: returns ``train(key, dataset) -> (AgentState, metrics)``, the whole of
    Algorithm 1 as one jittable function (critic phase, labels, actor phase as nested scans).

    Seeds train together with ``jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, dataset)``,
    or with ``make_seeds_train`` (the seed axis folded into the networks' member axis when
    ``cfg.seed_batching="fold"``).
    The key initialises the agent and, through ``dispatch_key``, draws every dispatch's batches.
    Metrics: {"critic": per-dispatch means (C, ...), "actor": (A, ...)}, where C and A are the
    number of ``steps_per_dispatch`` chunks (the last chunk may be shorter).
    """
    agent = make_agent(cfg, obs_dim, action_dim)
    spd = cfg.steps_per_dispatch

    def train(key: jax.Array, dataset: Dataset):
        state = agent.init(key)
        state, m_critic = _run_phase(lambda st, k, n: agent.critic_scan(st, dataset, k, n), state,
                                     key, CRITIC_PHASE, cfg.critic_steps, spd)
        counts = agent.label_counts(state, dataset)
        state, m_actor = _run_phase(lambda st, k, n: agent.actor_scan(st, dataset, counts, k, n),
                                    state, key, ACTOR_PHASE, cfg.actor_steps, spd)
        return state, {"critic": m_critic, "actor": m_actor}

    return agent, train


def make_seeds_train(cfg: QGDPConfig, obs_dim: int, action_dim: int):
    """``make_train`` for S seeds in one program: ``train(keys (S,), dataset) -> (AgentState,
    metrics)`` with a leading seed axis on every leaf, the result of
    ``jax.vmap(make_train(...)[1], in_axes=(0, None))`` (bit for bit with
    ``seed_batching="vmap"``, to float rounding with ``"fold"``)."""
    agent, one = make_train(cfg, obs_dim, action_dim)
    if cfg.seed_batching == "vmap":
        return agent, jax.vmap(one, in_axes=(0, None))
    critic_scan, actor_scan = seed_scans(agent)
    spd = cfg.steps_per_dispatch

    def train(keys: jax.Array, dataset: Dataset):
        state = jax.vmap(agent.init)(keys)
        state, m_critic = _run_phase(lambda st, k, n: critic_scan(st, dataset, k, n), state,
                                     keys, CRITIC_PHASE, cfg.critic_steps, spd, seed_axis=True)
        counts = jax.vmap(agent.label_counts, in_axes=(0, None))(state, dataset)
        state, m_actor = _run_phase(lambda st, k, n: actor_scan(st, dataset, counts, k, n),
                                    state, keys, ACTOR_PHASE, cfg.actor_steps, spd,
                                    seed_axis=True)
        return state, {"critic": m_critic, "actor": m_actor}

    return agent, train
