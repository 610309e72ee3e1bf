"""Compact pure-JAX SAC (Haarnoja et al. 2018) over vmapped brax MJX envs, for behaviour policies.

Everything between host syncs is one jitted ``lax.scan``: each iteration steps ``num_envs`` envs
once with the stochastic policy, writes the transitions into a device-resident ring buffer and
runs ``updates_per_iter`` SAC updates (twin Q, Polyak targets, learned temperature with target
entropy -|A|). Bootstrapping stops only on true terminals (``info['terminal']``), never on
time-limit cuts. Finished envs are reset in place (a fresh ``reset`` with its own key).

The actor is a tanh-squashed Gaussian MLP; ``policy_apply(params, obs, key)`` samples actions
(the behaviour policy used for datasets), ``key=None`` gives the deterministic mean action.
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class Actor(nn.Module):
    action_dim: int
    hidden: tuple = (256, 256)

    @nn.compact
    def __call__(self, obs):
        x = obs
        for h in self.hidden:
            x = nn.relu(nn.Dense(h)(x))
        out = nn.Dense(2 * self.action_dim)(x)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class Critic(nn.Module):
    hidden: tuple = (256, 256)

    @nn.compact
    def __call__(self, obs, act):
        def q(x):
            for h in self.hidden:
                x = nn.relu(nn.Dense(h)(x))
            return nn.Dense(1)(x)[..., 0]
        x = jnp.concatenate([obs, act], -1)
        return jnp.stack([q(x), q(x)], 0)  # two independent heads (compact names them apart)


def sample_tanh_gaussian(mean, log_std, key):
    """Reparameterized tanh-Gaussian sample and its log-probability."""
    std = jnp.exp(log_std)
    u = mean + std * jax.random.normal(key, mean.shape)
    a = jnp.tanh(u)
    logp = (-0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
    logp = logp - (2 * (jnp.log(2.0) - u - jax.nn.softplus(-2 * u))).sum(-1)
    return a, logp


def policy_apply(actor: Actor, params, obs, key=None):
    """Behaviour action: a tanh-Gaussian sample, or tanh(mean) when ``key`` is None."""
    mean, log_std = actor.apply(params, obs)
    if key is None:
        return jnp.tanh(mean)
    return sample_tanh_gaussian(mean, log_std, key)[0]


class SACConfig(NamedTuple):
    num_envs: int = 128
    updates_per_iter: int = 64
    batch_size: int = 512
    buffer_size: int = 1_000_000
    warmup_steps: int = 10_000  # env steps of uniform-random actions before learning
    discount: float = 0.99
    tau: float = 0.005
    lr: float = 3e-4
    reward_scale: float = 1.0
    hidden: tuple = (256, 256)
    # in-loop evaluation (``EvalState``): ``eval_groups`` groups of ``eval_envs`` envs, each
    # rolling a frozen float16-rounded copy of the actor for ``eval_length`` steps inside the
    # training envs' batched physics call; 0 groups: none (the caller evaluates apart)
    eval_groups: int = 0
    eval_envs: int = 16
    eval_length: int = 1000


class Buffer(NamedTuple):
    obs: jax.Array
    act: jax.Array
    rew: jax.Array
    nobs: jax.Array
    term: jax.Array
    ptr: jax.Array
    size: jax.Array


class TrainState(NamedTuple):
    actor: Any
    critic: Any
    target: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    env_state: Any
    ep_return: jax.Array
    buffer: Buffer
    key: jax.Array
    env_steps: jax.Array
    learn_from: jax.Array  # no updates before this env step (warm-up; refill after a resume)
    eval: Any = None       # EvalState when cfg.eval_groups > 0


class EvalState(NamedTuple):
    """In-loop evaluation: ``K = eval_groups`` groups of ``E = eval_envs`` envs. Group k rolls
    ``params[k]`` (the actor frozen, float16-rounded, at env step ``from_step[k]``) for
    ``eval_length`` steps, then reports its returns and restarts with the current actor. The
    groups start ``eval_length / K`` steps apart, so one evaluation ends every
    ``eval_length / K`` iterations. The eval envs ride in the training envs' batched physics
    step, whose cost barely grows with the batch (docs/results/datasets_v2.md), so evaluating is
    almost free; a separate 1000-step rollout costs as much as ~1000 training iterations."""
    env_state: Any    # (K * E, ...)
    params: Any       # actor params stacked on a leading K axis
    ret: jax.Array    # (K, E) returns so far
    alive: jax.Array  # (K, E) 1 until the episode ends
    t: jax.Array      # (K,) steps into the group's episode
    valid: jax.Array  # (K,) False for a group's first, partial episode (after init or resume)
    from_step: jax.Array  # (K,) env step at which params[k] was frozen


def where_rows(mask, on, off):
    """Per leading-axis row: ``on``'s rows where ``mask`` (shape = the leading axes) is true,
    else ``off``'s; pytrees of arrays whose leading axes are ``mask``'s (``on`` may broadcast)."""
    return jax.tree.map(lambda a, b: jnp.where(
        mask.reshape(mask.shape + (1,) * (b.ndim - mask.ndim)), a, b), on, off)


def split_rows(tree, n: int):
    """(the first ``n`` rows, the rest) of every leaf."""
    return jax.tree.map(lambda x: x[:n], tree), jax.tree.map(lambda x: x[n:], tree)


def make_sac(env, obs_dim: int, action_dim: int, cfg: SACConfig = SACConfig()):
    """Returns ``(init(key) -> TrainState, train_chunk(state, n_iters) -> (state, metrics),
    actor)``.

    ``train_chunk`` is jitted with ``n_iters`` static; metrics hold per-chunk sums/counts of
    finished training episodes' returns and the last losses, and with ``cfg.eval_groups``
    every iteration's ``eval_end`` (n_iters, K), ``eval_returns`` (n_iters, K, E) and
    ``eval_from`` (n_iters, K); ``finished_evals`` reads them."""
    actor = Actor(action_dim, cfg.hidden)
    critic = Critic(cfg.hidden)
    a_tx = optax.adam(cfg.lr)
    c_tx = optax.adam(cfg.lr)
    t_tx = optax.adam(cfg.lr)
    target_entropy = -float(action_dim)
    n = cfg.num_envs
    k_groups, e_envs = cfg.eval_groups, cfg.eval_envs
    n_eval = k_groups * e_envs
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)

    def init_eval(actor_params, key):
        stride = cfg.eval_length // max(k_groups, 1)
        return EvalState(
            env_state=v_reset(jax.random.split(key, n_eval)),
            params=jax.tree.map(lambda x: jnp.broadcast_to(x, (k_groups,) + x.shape),
                                round_params(actor_params)),
            ret=jnp.zeros((k_groups, e_envs)), alive=jnp.ones((k_groups, e_envs)),
            t=jnp.arange(k_groups, dtype=jnp.int32) * stride,
            valid=jnp.zeros(k_groups, bool), from_step=jnp.zeros(k_groups, jnp.int32))

    def step_eval(ev: EvalState, obs, actor_params, env_steps, key):
        """The eval groups' actions for ``obs`` (their envs' observations), and after the
        batched physics step ``finish(s2, fresh)`` -> (new EvalState, metrics), ``fresh``
        reset states for the groups that restart."""
        o = obs.reshape((k_groups, e_envs) + obs.shape[1:])
        act = jax.vmap(lambda p, x, k: policy_apply(actor, p, x, k))(
            ev.params, o, jax.random.split(key, k_groups)).reshape((n_eval, -1))

        def finish(s2, fresh):
            ret = ev.ret + ev.alive * s2.reward.reshape(k_groups, e_envs)
            alive = ev.alive * (1.0 - s2.done.reshape(k_groups, e_envs))
            t = ev.t + 1
            end = t >= cfg.eval_length
            metrics = dict(eval_end=end & ev.valid, eval_returns=ret, eval_from=ev.from_step)
            s3 = where_rows(jnp.repeat(end, e_envs), fresh, s2)
            now = jax.tree.map(lambda x: x[None], round_params(actor_params))
            params = where_rows(end, now, ev.params)
            ev2 = EvalState(s3, params, jnp.where(end[:, None], 0.0, ret),
                            jnp.where(end[:, None], 1.0, alive), jnp.where(end, 0, t),
                            ev.valid | end, jnp.where(end, env_steps, ev.from_step))
            return ev2, metrics

        return act, finish

    def init(key):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        o = jnp.zeros((1, obs_dim))
        ap = actor.init(k1, o)
        cp = critic.init(k2, o, jnp.zeros((1, action_dim)))
        log_alpha = jnp.zeros(())
        env_state = v_reset(jax.random.split(k3, n))
        c = cfg.buffer_size
        buf = Buffer(jnp.zeros((c, obs_dim)), jnp.zeros((c, action_dim)), jnp.zeros(c),
                     jnp.zeros((c, obs_dim)), jnp.zeros(c), jnp.zeros((), jnp.int32),
                     jnp.zeros((), jnp.int32))
        ts = TrainState(ap, cp, cp, log_alpha, a_tx.init(ap), c_tx.init(cp),
                        t_tx.init(log_alpha), env_state, jnp.zeros(n), buf, k4,
                        jnp.zeros((), jnp.int32), jnp.asarray(cfg.warmup_steps, jnp.int32),
                        init_eval(ap, jax.random.fold_in(k3, 1)) if n_eval else None)
        return jax.tree.map(jnp.copy, ts)  # distinct buffers: train_chunk donates its input

    def update(ts: TrainState, key):
        kb, kn, kp = jax.random.split(key, 3)
        b = ts.buffer
        idx = jax.random.randint(kb, (cfg.batch_size,), 0, jnp.maximum(b.size, 1))
        o, a, r, o2, d = b.obs[idx], b.act[idx], b.rew[idx], b.nobs[idx], b.term[idx]
        alpha = jnp.exp(ts.log_alpha)
        m2, ls2 = actor.apply(ts.actor, o2)
        a2, logp2 = sample_tanh_gaussian(m2, ls2, kn)
        q2 = critic.apply(ts.target, o2, a2).min(0) - alpha * logp2
        y = jax.lax.stop_gradient(cfg.reward_scale * r + cfg.discount * (1.0 - d) * q2)

        def c_loss(cp):
            q = critic.apply(cp, o, a)
            return ((q - y[None]) ** 2).mean(1).sum(), q.mean()

        (cl, qm), cg = jax.value_and_grad(c_loss, has_aux=True)(ts.critic)
        cu, c_opt = c_tx.update(cg, ts.critic_opt)
        cp = optax.apply_updates(ts.critic, cu)

        def a_loss(ap):
            m, ls = actor.apply(ap, o)
            an, logp = sample_tanh_gaussian(m, ls, kp)
            q = critic.apply(cp, o, an).min(0)
            return (alpha * logp - q).mean(), logp.mean()

        (al, logp), ag = jax.value_and_grad(a_loss, has_aux=True)(ts.actor)
        au, a_opt = a_tx.update(ag, ts.actor_opt)
        ap = optax.apply_updates(ts.actor, au)

        tl, tg = jax.value_and_grad(
            lambda la: -(la * jax.lax.stop_gradient(logp + target_entropy)))(ts.log_alpha)
        tu, t_opt = t_tx.update(tg, ts.alpha_opt)
        la = optax.apply_updates(ts.log_alpha, tu)
        tgt = jax.tree.map(lambda t, s: (1 - cfg.tau) * t + cfg.tau * s, ts.target, cp)
        ts = ts._replace(actor=ap, critic=cp, target=tgt, log_alpha=la, actor_opt=a_opt,
                         critic_opt=c_opt, alpha_opt=t_opt)
        return ts, dict(critic_loss=cl, actor_loss=al, q=qm, alpha=alpha, entropy=-logp)

    def iteration(ts: TrainState, _):
        key, ka, kr, ku = jax.random.split(ts.key, 4)
        s = ts.env_state
        learned = policy_apply(actor, ts.actor, s.obs, ka)
        uniform = jax.random.uniform(ka, learned.shape, minval=-1.0, maxval=1.0)
        act = jnp.where(ts.env_steps < cfg.warmup_steps, uniform, learned)
        if n_eval:  # one batched physics call for training and eval envs
            key, ke = jax.random.split(key)
            ev = ts.eval
            act_e, finish_eval = step_eval(ev, ev.env_state.obs, ts.actor, ts.env_steps, ke)
            both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), s, ev.env_state)
            s2_both = v_step(both, jnp.concatenate([act, act_e]))
            s2, s2_eval = split_rows(s2_both, n)
            # one reset call for both
            fresh, fresh_eval = split_rows(v_reset(jax.random.split(kr, n + n_eval)), n)
            ev, eval_metrics = finish_eval(s2_eval, fresh_eval)
        else:
            s2 = v_step(s, act)
            fresh = v_reset(jax.random.split(kr, n))
        term = s2.info["terminal"]
        b = ts.buffer
        pos = (b.ptr + jnp.arange(n)) % cfg.buffer_size
        b = Buffer(b.obs.at[pos].set(s.obs), b.act.at[pos].set(act), b.rew.at[pos].set(s2.reward),
                   b.nobs.at[pos].set(s2.obs), b.term.at[pos].set(term),
                   (b.ptr + n) % cfg.buffer_size, jnp.minimum(b.size + n, cfg.buffer_size))
        ep_ret = ts.ep_return + s2.reward
        done = s2.done > 0
        fin_sum = jnp.where(done, ep_ret, 0.0).sum()
        fin_cnt = done.sum()
        s3 = where_rows(done, fresh, s2)
        ts = ts._replace(env_state=s3, ep_return=jnp.where(done, 0.0, ep_ret), buffer=b, key=key,
                         env_steps=ts.env_steps + n, eval=ev if n_eval else None)

        def learn(ts):
            ts, m = jax.lax.scan(update, ts, jax.random.split(ku, cfg.updates_per_iter))
            return ts, jax.tree.map(lambda x: x[-1], m)

        def skip(ts):
            z = jnp.zeros(())
            return ts, dict(critic_loss=z, actor_loss=z, q=z, alpha=jnp.exp(ts.log_alpha),
                            entropy=z)

        ts, m = jax.lax.cond(ts.env_steps >= jnp.maximum(cfg.warmup_steps, ts.learn_from),
                             learn, skip, ts)
        m.update(ret_sum=fin_sum, ret_cnt=fin_cnt)
        if n_eval:
            m.update(eval_metrics)
        return ts, m

    def train_chunk(ts, n_iters):
        ts, m = jax.lax.scan(iteration, ts, None, length=n_iters)
        out = jax.tree.map(lambda x: x[-1], m)
        out["ret_sum"], out["ret_cnt"] = m["ret_sum"].sum(), m["ret_cnt"].sum()
        for k in ("eval_end", "eval_returns", "eval_from"):  # every iteration's, (n_iters, K, ...)
            if k in m:
                out[k] = m[k]
        return ts, out

    return init, jax.jit(train_chunk, static_argnums=1, donate_argnums=0), actor


def finished_evals(metrics: dict) -> list[tuple[int, np.ndarray]]:
    """The in-loop evaluations that ended in a chunk (``train_chunk``'s metrics, on the host):
    ``[(env step the actor was frozen at, (E,) returns)]`` in the order they ended."""
    if "eval_end" not in metrics:
        return []
    end = np.asarray(metrics["eval_end"])
    rets, frm = np.asarray(metrics["eval_returns"]), np.asarray(metrics["eval_from"])
    return [(int(frm[i, k]), rets[i, k]) for i, k in zip(*np.nonzero(end))]


def make_evaluator(env, actor: Actor, num_episodes: int, episode_length: int,
                   deterministic: bool = False):
    """``evaluate(params, key, uniform=False) -> (num_episodes,)`` returns of the first episode
    in each of ``num_episodes`` parallel envs (stochastic behaviour policy unless
    ``deterministic``; with ``uniform`` true, a traced flag, actions uniform in [-1, 1]
    instead: the random reference, run in the same compiled rollout as the policies)."""
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)

    def evaluate(params, key, uniform=False):
        k0, k1 = jax.random.split(key)
        s = v_reset(jax.random.split(k0, num_episodes))

        def body(carry, k):
            s, ret, alive = carry
            kp, ku = jax.random.split(k)
            a = policy_apply(actor, params, s.obs, None if deterministic else kp)
            a = jnp.where(uniform, jax.random.uniform(ku, a.shape, a.dtype, -1.0, 1.0), a)
            s = v_step(s, a)
            ret = ret + alive * s.reward
            alive = alive * (1.0 - s.done)
            return (s, ret, alive), None

        init = (s, jnp.zeros(num_episodes), jnp.ones(num_episodes))
        (s, ret, _), _ = jax.lax.scan(body, init, jax.random.split(k1, episode_length))
        return ret

    return jax.jit(evaluate)


def params_to_numpy(params, dtype=np.float16) -> dict:
    """Flatten actor params to ``{'Dense_0/kernel': array, ...}`` in ``dtype`` (for .npz)."""
    flat = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        name = "/".join(str(getattr(p, "key", p)) for p in path)
        flat[name] = np.asarray(leaf, dtype)
    return flat


def params_from_numpy(flat: dict, like=None):
    """Inverse of ``params_to_numpy`` (float32); builds the nested flax dict."""
    tree: dict = {}
    for name, v in flat.items():
        d = tree
        *parents, last = name.split("/")
        for p in parents:
            d = d.setdefault(p, {})
        d[last] = jnp.asarray(np.asarray(v, np.float32))
    return tree


def round_params(params, dtype=jnp.float16):
    """Round params through ``dtype`` (the committed artefacts store float16)."""
    return jax.tree.map(lambda x: x.astype(dtype).astype(jnp.float32), params)


def make_snapshot_evaluator(env, actor: Actor, num_episodes: int, episode_length: int,
                            group: int = 16):
    """``evaluate_snapshots(flat_snaps, key, uniform=None) -> (S, num_episodes)`` returns of
    ``S`` stacked float16 snapshots (``params_to_numpy`` dicts stacked on axis 0), ``group``
    snapshots x ``num_episodes`` envs per compiled call (one compile; the last group is
    padded); ``uniform`` (S,) bool marks rows rolled with uniform random actions instead.

    Evaluating after training, in batches, replaces one 1000-step rollout per snapshot inside
    the training loop (which cost as much wall time as the SAC updates at fine snapshot grids)."""
    single = make_evaluator(env, actor, num_episodes, episode_length)
    batched = jax.jit(jax.vmap(single))

    def evaluate_snapshots(flat_snaps: dict, key, uniform=None, done=None,
                           on_group=None) -> np.ndarray:
        # done: {start: returns} of groups measured before (each group's keys depend on its
        # start only, so a cut evaluation goes on to the same numbers); on_group(start,
        # returns) is called after each group measured now
        s = len(next(iter(flat_snaps.values())))
        uniform = np.zeros(s, bool) if uniform is None else np.asarray(uniform, bool)
        out = []
        for start in range(0, s, group):
            if done is not None and start in done:
                out.append(np.asarray(done[start], np.float32))
                continue
            idx = np.minimum(np.arange(start, start + group), s - 1)
            p = params_from_numpy({k: v[idx] for k, v in flat_snaps.items()})
            keys = jax.random.split(jax.random.fold_in(key, start), group)
            out.append(np.asarray(batched(p, keys, uniform[idx]))[: s - start])
            if on_group is not None:
                on_group(start, out[-1])
        return np.concatenate(out, 0)

    return evaluate_snapshots


def scoring_rows(num_snapshots: int, num_episodes: int, ref_episodes: int) -> int:
    """Rows of ``score_with_references``' rollout: the snapshots, then the expert's and
    uniform actions' reference rows (``ceil(ref_episodes / num_episodes)`` each)."""
    return num_snapshots + 2 * -(-ref_episodes // num_episodes)


def scoring_group(rows: int, num_episodes: int, max_envs: int) -> int:
    """Rows per compiled rollout: the fewest rollouts of at most ``max_envs`` envs, of equal
    size (e.g. 102 rows of 16 episodes, 1,632 envs, at most 1,024 a rollout: two of 51 rows,
    816 envs, rather than 64 + 38 padded to 64, 1,024 envs each)."""
    per = max(1, max_envs // num_episodes)
    return -(-rows // -(-rows // per))


def score_with_references(env, actor: Actor, flat_snaps: dict, key, num_episodes: int,
                          ref_episodes: int, episode_length: int, max_envs: int = 2048,
                          done=None, on_group=None):
    """Snapshot scores and the reference returns from one batched rollout: the S snapshots,
    then ceil(ref_episodes / num_episodes) rows of the last snapshot (the expert) and as many
    of uniform random actions, all rolled together, up to ``max_envs`` envs per compiled call
    (a batched physics step costs about the same for 128 or 2000 envs, so three rollouts
    become one). ``done`` / ``on_group``: ``make_snapshot_evaluator``'s, to go on from the
    groups of an evaluation that was cut.

    Returns ``(snapshot_returns (S, num_episodes), expert (ref_episodes,), random
    (ref_episodes,))``."""
    s = len(next(iter(flat_snaps.values())))
    n_ref = -(-ref_episodes // num_episodes)
    rows = {k: np.concatenate([v, np.repeat(v[-1:], 2 * n_ref, 0)]) for k, v in flat_snaps.items()}
    uniform = np.r_[np.zeros(s + n_ref, bool), np.ones(n_ref, bool)]
    group = scoring_group(len(uniform), num_episodes, max_envs)
    ev = make_snapshot_evaluator(env, actor, num_episodes, episode_length, group)(
        rows, key, uniform, done=done, on_group=on_group)
    return (ev[:s], ev[s:s + n_ref].ravel()[:ref_episodes],
            ev[s + n_ref:].ravel()[:ref_episodes])


# ----------------------------------------------------------------------------- resumable runs

_LIGHT = ("actor", "critic", "target", "log_alpha", "actor_opt", "critic_opt", "alpha_opt",
          "key", "env_steps")


def save_train_state(directory: str, ts: TrainState, step: int, *, with_buffer: bool,
                     max_to_keep: int = 2) -> str:
    """Orbax checkpoint of a SAC ``TrainState`` at ``step`` under ``directory``.

    ``with_buffer``: everything (replay buffer and env states too, ~110 MB for hopper's 1M
    buffer; a warm machine's resume is exact). Without: the networks, optimizer states, key
    and step counter only (a few MB, small enough to come back from a GPU call and be carried
    into a fresh machine); ``restore_train_state`` then starts an empty buffer and fresh envs."""
    import orbax.checkpoint as ocp
    tree = ts._asdict() if with_buffer else {k: getattr(ts, k) for k in _LIGHT}
    tree = _drop_empty(tree)
    opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
    with ocp.CheckpointManager(os.path.abspath(directory), options=opts) as mngr:
        mngr.save(int(step), args=ocp.args.StandardSave(tree))
        mngr.wait_until_finished()
    return os.path.join(os.path.abspath(directory), str(int(step)))


def _drop_empty(tree):
    """``tree`` with every zero-size array replaced by None: orbax refuses to save them (MJX's
    state holds some, e.g. ``pipeline_state.act`` of an env without actuator activations)."""
    return jax.tree.map(lambda x: None if np.size(x) == 0 else x, tree)


def _put_back_empty(like, tree):
    """Inverse of ``_drop_empty``: the zero-size arrays of ``like`` where ``tree`` has None."""
    return jax.tree.map(lambda ref, x: ref if x is None else x, like, tree,
                        is_leaf=lambda x: x is None)


def latest_checkpoint(directory: str):
    import orbax.checkpoint as ocp
    if not os.path.isdir(directory):
        return None
    with ocp.CheckpointManager(os.path.abspath(directory)) as mngr:
        return mngr.latest_step()


def restore_train_state(directory: str, like: TrainState, *, with_buffer: bool,
                        refill_steps: int = 0, step: int | None = None) -> TrainState:
    """Inverse of ``save_train_state`` into the structure of ``like`` (a fresh ``init``).
    A light checkpoint keeps ``like``'s empty buffer and fresh envs and sets ``learn_from``
    ``refill_steps`` ahead, so the policy refills the buffer before updates resume."""
    import orbax.checkpoint as ocp

    from qgdp_jax.util.devices import local_abstract
    abstract = like._asdict() if with_buffer else {k: getattr(like, k) for k in _LIGHT}
    like_tree = abstract
    abstract = local_abstract(_drop_empty(abstract))
    with ocp.CheckpointManager(os.path.abspath(directory)) as mngr:
        step = mngr.latest_step() if step is None else step
        tree = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
    tree = _put_back_empty(like_tree, tree)
    if with_buffer:
        return TrainState(**tree)
    ts = like._replace(**tree)
    return ts._replace(learn_from=(ts.env_steps + refill_steps).astype(jnp.int32))


def plateau(steps, returns, frac: float = 0.2, tol: float = 0.05, window: int = 3) -> dict:
    """Has the return plateaued? The last ``frac`` of training (env steps) added less than
    ``tol`` of the current return: ``R(S) - R((1 - frac) S) < tol |R(S)|``, where ``R(S)`` is
    the mean of the last ``window`` evaluations and ``R((1 - frac) S)`` the mean of the
    ``window`` evaluations at or before step ``(1 - frac) S``. Needs ``window`` evaluations
    before that point; returns the numbers it compared."""
    steps = np.asarray(steps, np.float64)
    returns = np.asarray(returns, np.float64)
    out = dict(reached=False, frac=frac, tol=tol, window=window)
    if len(steps) < 2 * window:
        return out
    cut = (1.0 - frac) * steps[-1]
    before = np.flatnonzero(steps <= cut)
    if len(before) < window:
        return out
    now = float(returns[-window:].mean())
    then = float(returns[before[-window:]].mean())
    gain = now - then
    out.update(now=now, then=then, gain=gain, at_step=float(steps[-1]), from_step=float(cut),
               reached=bool(gain < tol * abs(now)))
    return out
