"""Grid evaluation: a whole (q, lambda) grid x episodes scored in ONE compiled MJX rollout.

    evaluator = make_grid_evaluator(agent, env, num_steps=1000)
    qs, lams = grid_pairs(PAPER_Q, PAPER_GUIDANCE)               # (P,), (P,), q-major
    keys = episode_keys(jax.random.key(0), len(qs), 10)         # (P, E), same seeds for every pair
    result = evaluator(eps_params, qs, lams, keys)              # Rollout(returns, lengths), (P, E)

The P*E (pair, episode) rollouts are flattened into one batch axis of envs, padded to a multiple
of ``len(jax.devices())`` and split over a 1-D device mesh with ``shard_map`` (every device rolls
its own envs; no communication). One ``lax.scan`` over ``num_steps`` steps: each step draws one
action per env from the guided reverse chain at that env's own (q, lambda) (the diffusion
sampler runs inside the scan), steps the env, and accumulates ``reward * alive``. Nothing resets:
an env that is done keeps being stepped but its rewards are masked (``alive = alive & ~done``),
so the batch shape never changes. Only returns and lengths are carried: memory is the env states
of one step, whatever ``num_steps`` is.

Randomness per env comes from its own key alone (``reset_key, action_key = split(key)``, the
action key of step t is ``fold_in(action_key, t)``), so an env's result does not depend on the
batch it runs in, on padding or on the number of devices.
"""

from __future__ import annotations

import collections
import functools
import math
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from qgdp_jax.envs.registry import BACKENDS, env_dims
from qgdp_jax.util import devices as dev

# The paper's full grid (§6.1's implementation paragraph: 10 q x 7 lambda) and Table 3's
# small grid (§6.3).
PAPER_Q = (0.5, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3, 1.5, 2.0)
PAPER_GUIDANCE = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
SMALL_Q = (0.5, 0.7, 0.9, 1.0, 1.1, 1.3, 1.5)
SMALL_GUIDANCE = (0.3, 1.0)


class EvaluationError(ValueError):
    """Bad grid, bad keys or a checkpoint that does not fit the task (one-line message)."""


class Rollout(NamedTuple):
    """returns: undiscounted episode returns; lengths: steps until done (<= num_steps)."""

    returns: Any
    lengths: Any


# ----------------------------------------------------------------------------- grids and keys

def _as_1d(name: str, values) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise EvaluationError(f"{name} grid must be numbers, got {values!r}") from None
    if a.size == 0:
        raise EvaluationError(f"{name} grid is empty")
    bad = a[~np.isfinite(a)]
    if bad.size:
        raise EvaluationError(f"{name} grid has non-finite values: {bad.tolist()}")
    if np.unique(a).size != a.size:
        raise EvaluationError(f"{name} grid has duplicate values: {a.tolist()}")
    return a


def validate_grid(qs, lams) -> tuple[np.ndarray, np.ndarray]:
    """Check the grid axes (q values, guidance values). Returns them as float64 arrays.

    Raises ``EvaluationError`` (one line) for an empty axis, NaN/inf, duplicates, negative q or
    negative guidance lambda."""
    q = _as_1d("q", qs)
    lam = _as_1d("guidance", lams)
    if np.any(q < 0):
        raise EvaluationError(f"q values must be >= 0, got {q[q < 0].tolist()}")
    if np.any(lam < 0):
        raise EvaluationError(f"guidance (lambda) values must be >= 0, got {lam[lam < 0].tolist()}")
    return q, lam


def grid_pairs(qs, lams) -> tuple[np.ndarray, np.ndarray]:
    """All (q, lambda) pairs, q-major: pair p = i_q * len(lams) + i_lam. Validates the grid.
    float64 (exact grid values for reports); the evaluator casts to float32."""
    q, lam = validate_grid(qs, lams)
    qq, ll = np.meshgrid(q, lam, indexing="ij")
    return qq.reshape(-1), ll.reshape(-1)


def parse_floats(text: str, name: str) -> list[float]:
    """``"0.5,0.7, 1"`` -> [0.5, 0.7, 1.0] with a one-line EvaluationError otherwise."""
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if not parts:
        raise EvaluationError(f"{name} grid is empty")
    try:
        return [float(p) for p in parts]
    except ValueError:
        raise EvaluationError(f"{name} grid must be comma-separated numbers, "
                              f"got {text!r}") from None


def episode_keys(key: jax.Array, num_pairs: int, num_episodes: int) -> jax.Array:
    """(num_pairs, num_episodes) keys; episode e gets the same key for every pair (common random
    numbers: all pairs start from the same initial states), different keys across episodes."""
    if num_pairs < 1 or num_episodes < 1:
        raise EvaluationError(f"need >= 1 pair and episode, got {num_pairs}, {num_episodes}")
    key = _typed_keys(key)
    ep = jax.random.split(key, num_episodes)
    return jnp.broadcast_to(ep[None], (num_pairs, num_episodes))


def selection_keys(seed: int, num_pairs: int, num_select: int, num_report: int = 0) -> jax.Array:
    """(num_pairs, num_select + num_report) keys: the first ``num_select`` columns are the
    selection episodes (``split(fold_in(key(seed), 0), num_select)``), the rest fresh report
    episodes (``split(fold_in(key(seed), 1), num_report)``); shared by all pairs."""
    if num_pairs < 1 or num_select < 1 or num_report < 0:
        raise EvaluationError(f"need >= 1 pair and selection episode and >= 0 report episodes, "
                              f"got {num_pairs}, {num_select}, {num_report}")
    base = jax.random.key(seed)
    ep = jax.random.split(jax.random.fold_in(base, 0), num_select)
    if num_report:
        ep = jnp.concatenate([ep, jax.random.split(jax.random.fold_in(base, 1), num_report)])
    return jnp.broadcast_to(ep[None], (num_pairs, num_select + num_report))


def _typed_keys(keys) -> jax.Array:
    keys = jnp.asarray(keys) if not isinstance(keys, jax.Array) else keys
    if jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key):
        return keys
    if keys.dtype == jnp.uint32 and keys.ndim >= 1 and keys.shape[-1] == 2:
        return jax.random.wrap_key_data(keys)
    raise EvaluationError(f"keys must be jax PRNG keys, got dtype {keys.dtype} shape {keys.shape}")


def env_keys(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(reset_key, action_key) of one env; step t's action key is fold_in(action_key, t)."""
    k_reset, k_act = jax.random.split(key)
    return k_reset, k_act


# ----------------------------------------------------------------------------- rollout

def make_rollout(env, num_steps: int, act: Callable) -> Callable:
    """Pure ``rollout(params, q (B,), lam (B,), keys (B,)) -> Rollout((B,), (B,))``.

    ``act(params, obs (S,), q, lam, key) -> action (A,)`` is the per-env policy. Done envs keep
    being stepped; their rewards are masked."""
    if not (isinstance(num_steps, int) and num_steps >= 1):
        raise EvaluationError(f"num_steps must be an integer >= 1, got {num_steps!r}")

    def one(params, q, lam, key):
        k_reset, k_act = env_keys(key)
        return _run_episodes(
            env.step, env.reset(k_reset), (), num_steps,
            lambda state, t: act(params, state.obs, q, lam, jax.random.fold_in(k_act, t)))

    return jax.vmap(one, in_axes=(None, 0, 0, 0))


def _run_episodes(step, state, shape, num_steps: int, action_at) -> Rollout:
    """``num_steps`` steps of ``step(state, action_at(state, t))`` from ``state`` (envs of batch
    ``shape``) in one ``lax.scan``: each env's return and length until its first done; a done
    env keeps being stepped with its rewards masked, so the batch never changes shape."""
    def body(carry, t):
        state, ret, length, alive = carry
        state = step(state, action_at(state, t))
        ret = ret + jnp.where(alive, state.reward, 0.0)
        length = length + alive.astype(jnp.int32)
        alive = alive & (state.done == 0)
        return (state, ret, length, alive), None

    init = (state, jnp.zeros(shape, jnp.float32), jnp.zeros(shape, jnp.int32),
            jnp.ones(shape, bool))
    (_, ret, length, _), _ = jax.lax.scan(body, init, jnp.arange(num_steps))
    return Rollout(ret, length)


def policy_action(agent) -> Callable:
    """The qGDP policy as a per-env ``act``: one guided reverse chain for a single state."""
    def act(eps_params, obs, q, lam, key):
        return agent.sample(eps_params, obs[None].astype(jnp.float32), q, lam, key)[0]
    return act


def random_action(action_dim: int, max_action: float = 1.0) -> Callable:
    """Uniform random actions (the env-only physics floor; params are ignored)."""
    def act(params, obs, q, lam, key):
        del params, obs, q, lam
        return jax.random.uniform(key, (action_dim,), minval=-max_action, maxval=max_action)
    return act


def _flat_envs(qs, lams, keys, mesh):
    """The (pair, episode) envs of one grid as flat (q, lambda, key) arrays, padded to a
    multiple of the mesh's devices and split over it; and (pairs, episodes). Checks them."""
    keys = _typed_keys(keys)
    qs = jnp.asarray(qs, jnp.float32).reshape(-1)
    lams = jnp.asarray(lams, jnp.float32).reshape(-1)
    if keys.ndim != 2:
        raise EvaluationError(f"keys must have shape (pairs, episodes), got {keys.shape}")
    n_pairs, n_eps = keys.shape
    if qs.shape[0] != n_pairs or lams.shape[0] != n_pairs:
        raise EvaluationError(f"qs {qs.shape}, lams {lams.shape} and keys {keys.shape} "
                              "disagree on the number of pairs")
    if not (bool(jnp.all(jnp.isfinite(qs))) and bool(jnp.all(jnp.isfinite(lams)))):
        raise EvaluationError("q and guidance values must be finite")
    if bool(jnp.any(lams < 0)):
        raise EvaluationError("guidance (lambda) values must be >= 0")
    flat = (jnp.repeat(qs, n_eps), jnp.repeat(lams, n_eps), keys.reshape(n_pairs * n_eps))
    flat = dev.pad_leading(flat, dev.padded_size(n_pairs * n_eps, int(mesh.devices.size)))
    return (*dev.shard_leading(flat, mesh), (n_pairs, n_eps))


class GridEvaluator:
    """``evaluator(params, qs (P,), lams (P,), keys (P, E)) -> Rollout((P, E) numpy arrays)``;
    with ``stacked_params``, params carry a leading seed axis S and the result is (S, P, E).

    The jitted, sharded flat rollout is ``self.rollout``; ``prepare`` builds its (padded, placed)
    arguments and ``compile`` AOT-compiles it for them, so compile and run time can be measured
    apart:  ``args = ev.prepare(...); exe = ev.compile(args); out = ev.finish(exe(*args), args)``.
    Stacked seeds share one rollout (S x P x E envs, the same keys for every seed): the MJX step
    is latency-bound, so S seeds in one batch cost far less than S rollouts one after another.
    """

    def __init__(self, env, num_steps: int, act: Callable, mesh=None,
                 stacked_params: bool = False):
        self.env = env
        self.num_steps = int(num_steps)
        self.mesh = dev.batch_mesh() if mesh is None else mesh
        self.num_devices = int(self.mesh.devices.size)
        self.stacked_params = bool(stacked_params)
        flat = make_rollout(env, num_steps, act)
        spec = P(dev.AXIS)
        out_spec = P(None, dev.AXIS) if stacked_params else spec
        if stacked_params:  # (S, B): each seed's policy on every env of the batch
            flat = jax.vmap(flat, in_axes=(0, None, None, None))
        self.flat = flat
        self.rollout = jax.jit(jax.shard_map(
            flat, mesh=self.mesh, in_specs=(P(), spec, spec, spec),
            out_specs=Rollout(out_spec, out_spec), check_vma=False))

    def prepare(self, params, qs, lams, keys):
        q_flat, l_flat, k_flat, shape = _flat_envs(qs, lams, keys, self.mesh)
        params = dev.replicate(params, self.mesh) if params is not None else params
        return _Args(params, q_flat, l_flat, k_flat, shape)

    def compile(self, args: "_Args"):
        return self.rollout.lower(*args[:4]).compile()

    def finish(self, out: Rollout, args: "_Args") -> Rollout:
        return _unpad(out, args.shape, self.stacked_params)

    def __call__(self, params, qs, lams, keys) -> Rollout:
        args = self.prepare(params, qs, lams, keys)
        return self.finish(self.rollout(*args[:4]), args)


def _unpad(out: Rollout, shape: tuple[int, int], stacked: bool) -> Rollout:
    """A flat, padded rollout of (pairs, episodes) = ``shape`` envs as numpy arrays of that
    shape (with the leading seed axis where ``stacked``), the padding envs dropped."""
    n_pairs, n_eps = shape
    b = n_pairs * n_eps
    to = (-1, n_pairs, n_eps) if stacked else (n_pairs, n_eps)
    return Rollout(*(np.asarray(x)[..., :b].reshape(to) for x in (out.returns, out.lengths)))


class _Args(NamedTuple):
    params: Any
    qs: jax.Array
    lams: jax.Array
    keys: jax.Array
    shape: tuple[int, int]


_EVALUATORS: collections.OrderedDict = collections.OrderedDict()
_MAX_EVALUATORS = 4


def make_grid_evaluator(agent, env, num_steps: int = 1000, mesh=None,
                        stacked_params: bool = False) -> GridEvaluator:
    """Evaluator of ``agent``'s guided policy in ``env`` (a brax-API env, no auto-reset);
    ``stacked_params``: several seeds' params (leading axis) in one rollout.

    The same (agent, env, settings) get the same evaluator, so a second grid evaluation in a
    process (another seed run of a suite) reuses its compiled rollout: jit and AOT compiles
    are cached on the function object. Agents and envs are keyed by identity (``make_agent``
    and ``make_eval_env`` are cached, so equal inputs give the same objects); an entry holds
    its agent and env, so their ids cannot be reused while it is cached.
    """
    return _cached((id(agent), id(env), num_steps, mesh, bool(stacked_params)), (agent, env),
                   lambda: GridEvaluator(env, num_steps, policy_action(agent), mesh,
                                         stacked_params))


def make_joint_evaluator(agents: Sequence, env, num_steps: int = 1000,
                         mesh=None) -> "JointEvaluator":
    """``JointEvaluator`` of the agents' policies (each ``agent.sample``, as
    ``policy_action``) side by side in ``env``; cached as ``make_grid_evaluator`` is."""
    agents = tuple(agents)
    return _cached(("joint", tuple(map(id, agents)), id(env), num_steps, mesh), (agents, env),
                   lambda: JointEvaluator(env, num_steps, [policy_action(a) for a in agents],
                                          mesh))


def _cached(key, holds, build):
    """The evaluator cached under ``key``, else ``build()`` cached; the entry holds ``holds``
    (the objects whose ids are in the key) so those ids cannot be reused while it is cached."""
    hit = _EVALUATORS.get(key)
    if hit is not None:
        _EVALUATORS.move_to_end(key)
        return hit[1]
    evaluator = build()
    _EVALUATORS[key] = (holds, evaluator)
    while len(_EVALUATORS) > _MAX_EVALUATORS:
        _EVALUATORS.popitem(last=False)
    return evaluator


def make_joint_rollout(env, num_steps: int, acts: Sequence[Callable]) -> Callable:
    """Pure ``rollout(params, qs, lams, keys) -> tuple of Rollout((S_m, B_m), (S_m, B_m))``: the
    policies ``acts[m]`` side by side in ONE batch of envs. Segment m runs each of the S_m
    seeds of ``params[m]`` (a tree with a leading seed axis) on every env of ``qs[m], lams[m],
    keys[m]`` (each (B_m,)). All segments' envs step together, one batched physics call per
    step (the step is latency-bound: a bigger batch costs little more), and each segment's
    actions come from its own policy. An env's result depends on its key, q, lambda and params
    alone, as in ``make_rollout``, so it is what a rollout of that policy alone gives."""
    if not (isinstance(num_steps, int) and num_steps >= 1):
        raise EvaluationError(f"num_steps must be an integer >= 1, got {num_steps!r}")
    acts = tuple(acts)
    # seeds x envs of one segment: each seed's policy on every env, as GridEvaluator stacks them
    seg_acts = [jax.vmap(jax.vmap(a, in_axes=(None, 0, 0, 0, 0)), in_axes=(0, 0, 0, 0, 0))
                for a in acts]

    def rollout(params, qs, lams, keys):
        seeds = [jax.tree.leaves(p)[0].shape[0] for p in params]
        shapes = [(s, k.shape[0]) for s, k in zip(seeds, keys)]

        def flat(xs):  # per segment (B_m,) -> seed-major (S_m * B_m,), all segments joined
            return jnp.concatenate([jnp.broadcast_to(x[None], sh).reshape(-1)
                                    for x, sh in zip(xs, shapes)])

        def split(x):  # (sum S_m * B_m, ...) -> per segment (S_m, B_m, ...)
            ends = np.cumsum([a * b for a, b in shapes])
            return [x[e - a * b:e].reshape((a, b) + x.shape[1:])
                    for e, (a, b) in zip(ends, shapes)]

        q, lam = flat(qs), flat(lams)
        k_reset, k_act = jax.vmap(env_keys)(flat(keys))

        def action_at(state, t):  # each segment's policy on its own envs, joined again
            step_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(k_act, t)
            parts = zip(params, split(state.obs), split(q), split(lam), split(step_keys))
            return jnp.concatenate([_merge_seeds(a(p, o, qq, ll, kk))
                                    for a, (p, o, qq, ll, kk) in zip(seg_acts, parts)])

        ret, length = _run_episodes(jax.vmap(env.step), jax.vmap(env.reset)(k_reset),
                                    q.shape, num_steps, action_at)
        return tuple(Rollout(r, l) for r, l in zip(split(ret), split(length)))

    return rollout


def _merge_seeds(x):  # (S, B, ...) -> (S * B, ...)
    return x.reshape((-1,) + x.shape[2:])


class JointEvaluator:
    """Several policies' grids in one compiled rollout (``make_joint_rollout``):
    ``evaluator(params, qs, lams, keys)`` with per-policy sequences (params[m] seed-stacked,
    qs[m] (P_m,), lams[m] (P_m,), keys[m] (P_m, E_m)) -> per-policy Rollout((S_m, P_m, E_m)).
    ``prepare``, ``compile`` and ``finish`` as ``GridEvaluator``'s; every policy's envs are
    padded and split over the mesh on their own, so each device rolls a share of each."""

    def __init__(self, env, num_steps: int, acts: Sequence[Callable], mesh=None):
        self.env = env
        self.num_steps = int(num_steps)
        self.mesh = dev.batch_mesh() if mesh is None else mesh
        self.num_devices = int(self.mesh.devices.size)
        self.num_policies = len(acts)
        spec, out = (P(dev.AXIS),) * len(acts), P(None, dev.AXIS)
        self.rollout = jax.jit(jax.shard_map(
            make_joint_rollout(env, num_steps, acts), mesh=self.mesh,
            in_specs=(P(), spec, spec, spec), out_specs=(Rollout(out, out),) * len(acts),
            check_vma=False))

    def prepare(self, params, qs, lams, keys):
        if not (len(params) == len(qs) == len(lams) == len(keys) == self.num_policies):
            raise EvaluationError(f"need params, qs, lams and keys for each of the "
                                  f"{self.num_policies} policies")
        segs = [_flat_envs(q, l, k, self.mesh) for q, l, k in zip(qs, lams, keys)]
        return _Args(dev.replicate(tuple(params), self.mesh), *(tuple(s[i] for s in segs)
                                                               for i in range(3)),
                     tuple(s[3] for s in segs))

    def compile(self, args: "_Args"):
        return self.rollout.lower(*args[:4]).compile()

    def finish(self, out, args: "_Args") -> list[Rollout]:
        return [_unpad(o, shape, stacked=True) for o, shape in zip(out, args.shape)]

    def __call__(self, params, qs, lams, keys) -> list[Rollout]:
        args = self.prepare(params, qs, lams, keys)
        return self.finish(self.rollout(*args[:4]), args)


def compile_and_run(evaluator, args) -> tuple[Any, float, float]:
    """(raw output, compile seconds, rollout seconds) of one ``GridEvaluator`` or
    ``JointEvaluator`` rollout of ``args`` (``prepare``'s), compiled ahead of time so the two
    times are measured apart; ``evaluator.finish(out, args)`` gives the results."""
    import time
    t0 = time.perf_counter()
    exe = evaluator.compile(args)
    t1 = time.perf_counter()
    out = jax.block_until_ready(exe(*args[:4]))
    return out, t1 - t0, time.perf_counter() - t1


def make_env_rollout(env, action_dim: int, num_steps: int = 1000, mesh=None,
                     max_action: float = 1.0) -> GridEvaluator:
    """The same batched rollout with random actions and no sampling (physics floor)."""
    return GridEvaluator(env, num_steps, random_action(action_dim, max_action), mesh)


# ----------------------------------------------------------------------------- envs

@functools.lru_cache(maxsize=4)
def make_eval_env(env_name: str, num_steps: int, backend: str = "brax"):
    """The env a policy is scored in: brax's MJX env (``"brax"``, for datasets generated there),
    the MJX port of Gymnasium v5 (``"gym"``, for policies trained on D4RL/Minari data) or an
    AntMaze task (``"antmaze"``, ``env_name`` the task: D4RL's evaluation env, goal redrawn
    every episode, cut at ``num_steps``). Cached (envs are immutable), so evaluators built on
    it can be reused in a process."""
    if backend == "gym":
        from qgdp_jax.envs import gym_mjx
        return gym_mjx.make_gym_env(env_name, episode_length=num_steps)
    if backend == "antmaze":
        from qgdp_jax.envs import antmaze
        return antmaze.make_antmaze_env(env_name, episode_length=num_steps)
    if backend != "brax":
        raise EvaluationError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    from qgdp_jax import envs
    return envs.make_env(env_name, episode_length=num_steps)


def eval_env_dims(env_name: str, backend: str = "brax") -> tuple[int, int]:
    """(obs_dim, action_dim) of ``make_eval_env(env_name, ., backend)``, from the registry."""
    if backend not in BACKENDS:
        raise EvaluationError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    if backend == "antmaze":
        from qgdp_jax.envs import get_task
        spec = get_task(env_name, "antmaze")
        return spec.obs_dim, spec.action_dim
    return env_dims(env_name, backend)


# ----------------------------------------------------------------------------- checkpoints

def check_dims(meta: dict, env_name: str, spec) -> None:
    """Raise EvaluationError if the checkpoint's obs/action dims differ from the env's."""
    got = (int(meta["obs_dim"]), int(meta["action_dim"]))
    want = (int(spec[0]), int(spec[1]))
    if got != want:
        raise EvaluationError(
            f"checkpoint dims (obs {got[0]}, action {got[1]}) do not match env {env_name!r} "
            f"(obs {want[0]}, action {want[1]})")


def seed_params(eps_params, num_seeds: int | None) -> list:
    """Per-seed actor params: [params] without a seed axis, else one tree per seed."""
    if not num_seeds:
        return [eps_params]
    return [jax.tree.map(lambda x, i=i: x[i], eps_params) for i in range(int(num_seeds))]


def stack_seed_params(per_seed: list):
    """The inverse of ``seed_params``: one tree with a leading seed axis, what a
    ``GridEvaluator(..., stacked_params=True)`` takes."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *per_seed)


# ----------------------------------------------------------------------------- selection

def pair_stats(scores) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair mean and std (population, ddof=0) over the last (episode) axis."""
    s = np.asarray(scores, np.float64)
    return s.mean(axis=-1), s.std(axis=-1)


def oracle_pair(scores) -> int:
    """Index of the pair with the best mean score (first on ties): what the paper reports,
    chosen and scored on the same episodes."""
    s = np.asarray(scores, np.float64)
    if s.ndim != 2 or s.size == 0:
        raise EvaluationError(f"scores must be (pairs, episodes), got shape {s.shape}")
    return int(np.argmax(s.mean(axis=1)))


def held_out_pair(scores_select, scores_report) -> dict:
    """Choose the pair on ``scores_select`` (P, E1), score it on fresh episodes ``scores_report``
    (P, E2). Returns {index, select_mean, report_mean, report_std}."""
    sel = np.asarray(scores_select, np.float64)
    rep = np.asarray(scores_report, np.float64)
    if sel.ndim != 2 or rep.ndim != 2 or sel.shape[0] != rep.shape[0]:
        raise EvaluationError(f"selection {sel.shape} and report {rep.shape} scores must be "
                              "(pairs, episodes) over the same pairs")
    i = oracle_pair(sel)
    return {"index": i, "select_mean": float(sel[i].mean()), "report_mean": float(rep[i].mean()),
            "report_std": float(rep[i].std())}


def subset_mask(qs, lams, sub_q: Sequence[float], sub_lam: Sequence[float]) -> np.ndarray:
    """(P,) bool: pairs whose q is in ``sub_q`` and lambda in ``sub_lam`` (float tolerance)."""
    qs, lams = np.asarray(qs, np.float64), np.asarray(lams, np.float64)
    in_q = np.isclose(qs[:, None], np.asarray(sub_q)[None], rtol=1e-5, atol=1e-6).any(1)
    in_l = np.isclose(lams[:, None], np.asarray(sub_lam)[None], rtol=1e-5, atol=1e-6).any(1)
    return in_q & in_l


def selection_report(qs, lams, scores_select, scores_report=None, mask=None) -> dict | None:
    """Oracle vs held-out selection over the pairs in ``mask`` (all by default).

    oracle: best mean on the selection episodes, scored on them (the paper's protocol).
    held_out: chosen on the selection episodes, scored on the fresh report episodes.
    oracle_on_report: best mean on the report episodes, scored on them (for comparison)."""
    qs, lams = np.asarray(qs), np.asarray(lams)
    sel = np.asarray(scores_select, np.float64)
    idx = np.arange(sel.shape[0]) if mask is None else np.flatnonzero(mask)
    if idx.size == 0:
        return None

    def pair(i, s):
        return {"q": float(qs[i]), "guidance": float(lams[i]), "mean": float(s[i].mean()),
                "std": float(s[i].std()), "episodes": int(s.shape[1])}

    o = idx[oracle_pair(sel[idx])]
    out = {"num_pairs": int(idx.size), "oracle": pair(o, sel)}
    if scores_report is not None:
        rep = np.asarray(scores_report, np.float64)
        h = held_out_pair(sel[idx], rep[idx])
        hi = idx[h["index"]]
        out["held_out"] = {**pair(hi, rep), "select_mean": h["select_mean"]}
        out["oracle_on_report"] = pair(idx[oracle_pair(rep[idx])], rep)
    return out


def finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None
