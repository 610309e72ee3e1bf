"""AntMaze datasets by D4RL's protocol, generated in MJX from the committed goal-reaching ant.

D4RL's ``scripts/generation/generate_ant_maze_datasets.py`` and ``relabel_antmaze_rewards.py``:

* episodes of ``EPISODE_STEPS`` = 1001 steps (its ``ts >= max_episode_steps`` cut at 1000
  counts from 0), never ended early (its collection env has no goal termination);
* start: the origin with D4RL's reset noise, or for ``multi_start`` tasks (all but umaze) a
  uniform non-goal free cell (``antmaze.sample_start``); goal: a G cell, or for ``multi_goal``
  (diverse) tasks any free cell, with D4RL's goal noise (``antmaze.sample_goal``), one per
  episode;
* action: the BFS waypoint controller (``antmaze.make_controller``, a tanh-Gaussian sample of
  the expert as D4RL's exploration policy) plus N(0, 0.2^2), clipped to [-1, 1];
* relabelling: reward = terminal = 1 where the next observation's (x, y) is within 0.5 of the
  task's evaluation goal, one noisy draw of it per dataset (attributes ``eval_goal_x``,
  ``eval_goal_y``), as D4RL
  relabelled against its v0 env's goal.

``transitions`` (1M) rows: ``ceil(transitions / 1001)`` episodes, the last one cut short (D4RL:
999 full episodes and a 1-step one), stored episode after episode; ``timeouts`` marks each
episode's last row. Episode e's randomness comes from ``fold_in(key, e)`` alone, so the rows do
not depend on how many episodes run in parallel (``num_envs``: 1000 on an accelerator, all
episodes at once; 50 on CPU), only on the platform's floating point. Files: the D4RL hdf5 schema
(plus ``infos/goal``: the episode's navigation goal) at ``$QGDP_DATA_DIR/TASK-seedS.hdf5`` with
``.sha256`` and ``.build.json`` sidecars, read by ``qgdp_jax.data.generated`` like the locomotion
sets.
"""

from __future__ import annotations

import functools
import json
import math
import os
import shutil
import time

import numpy as np

from qgdp_jax.envs import antmaze
from qgdp_jax.data import DataError, Dataset, make_dataset
from qgdp_jax.util.files import atomic_open, atomic_path

GENERATOR_VERSION = 1
EPISODE_STEPS = 1001
ACTION_NOISE = 0.2


def dataset_path(task: str, seed: int = 0, root: str | None = None) -> str:
    from qgdp_jax.data.generated import data_dir
    return os.path.join(data_dir(root), f"{antmaze.get_task(task).name}-seed{seed}.hdf5")


def default_num_envs() -> int:
    import jax
    return 50 if jax.default_backend() == "cpu" else 1000


def _chunk_len(episode_steps: int, cap: int = 100) -> int:
    """Largest divisor of ``episode_steps`` up to ``cap`` (1001 -> 91): one compiled chunk."""
    return max(d for d in range(1, min(cap, episode_steps) + 1) if episode_steps % d == 0)


@functools.lru_cache(maxsize=None)
def _collect_fn(task: str, num_envs: int, chunk: int, hidden: tuple,
                max_geom_pairs: int | None, action_noise: float):
    """(init(episode_keys), run(params, state, keys, t0)) over ``num_envs`` episodes."""
    import jax
    import jax.numpy as jnp

    t = antmaze.get_task(task)
    env = antmaze.AntMazeEnv(t.name, terminate_at_goal=False, max_geom_pairs=max_geom_pairs)
    cells = np.array(antmaze.free_cells(t.maze) if t.multi_goal else antmaze.goal_cells(t.maze))
    act = antmaze.make_controller(t.maze, hidden, deterministic=False)

    def episode_start(key):
        ks, kg, kr = jax.random.split(jax.random.fold_in(key, 0), 3)
        xy = antmaze.sample_start(t.maze, ks) if t.multi_start else None
        goal = antmaze.sample_goal(t.maze, cells, kg)
        return env.reset_to(kr, xy, goal)

    @jax.jit
    def init(keys):
        return jax.vmap(episode_start)(keys)

    def one(params, s, key, step):
        ka, kn = jax.random.split(jax.random.fold_in(jax.random.fold_in(key, 1), step))
        a = act(params, s.obs, s.info["goal"], ka)
        a = jnp.clip(a + action_noise * jax.random.normal(kn, a.shape), -1.0, 1.0)
        s2 = env.step(s, a)
        return s2, dict(observations=s.obs, actions=a, next_observations=s2.obs,
                        goals=s.info["goal"])

    v_one = jax.vmap(one, in_axes=(None, 0, 0, None))

    @jax.jit
    def run(params, state, keys, t0):
        def body(s, i):
            return v_one(params, s, keys, t0 + i)
        return jax.lax.scan(body, state, jnp.arange(chunk))

    return init, run


def _saved_groups(partial: str | None, tag: str) -> str | None:
    """``partial`` ready for this build's groups: a folder of another build (other ``tag``)
    is emptied first."""
    if partial is None:
        return None
    tag_file = os.path.join(partial, "tag.txt")
    if os.path.isdir(partial):
        old = None
        if os.path.exists(tag_file):
            with open(tag_file) as f:
                old = f.read()
        if old != tag:
            shutil.rmtree(partial)
    if not os.path.isdir(partial):
        os.makedirs(partial)
        with atomic_open(tag_file) as f:
            f.write(tag)
    return partial


def collect(task: str, params, hidden, key, transitions: int, num_envs: int,
            episode_steps: int = EPISODE_STEPS, max_geom_pairs: int | None =
            antmaze.DEFAULT_MAX_GEOM_PAIRS, action_noise: float = ACTION_NOISE,
            progress=None, partial: str | None = None, tag: str = "",
            on_resume=None) -> dict:
    """Episode-major raw arrays (``transitions`` rows) of the collection protocol, unrelabelled:
    observations, actions, next_observations, goals (the episode's navigation goal).

    ``partial``: a folder where each finished group of ``num_envs`` episodes is saved, and
    from which a later call with the same ``tag`` (what identifies the build) takes the groups
    already there instead of rolling them again (a group depends only on its episodes' keys,
    so the rows are the same as an uncut build's); ``on_resume(groups)`` is called with how
    many it found, when it found any."""
    import jax
    if transitions < 1 or num_envs < 1 or episode_steps < 1:
        raise DataError("transitions, num_envs and episode_steps must be >= 1")
    episodes = math.ceil(transitions / episode_steps)
    chunk = _chunk_len(episode_steps)
    init, run = _collect_fn(antmaze.get_task(task).name, num_envs, chunk, tuple(hidden),
                            max_geom_pairs, float(action_noise))
    partial = _saved_groups(partial, tag)
    if partial is not None and on_resume:
        found = sum(f.startswith("group_") for f in os.listdir(partial))
        if found:
            on_resume(found)
    parts = []
    for g in range(math.ceil(episodes / num_envs)):
        ids = g * num_envs + np.arange(num_envs)   # the last group is padded, then dropped
        keep = min(num_envs, episodes - g * num_envs)
        saved = None if partial is None else os.path.join(partial, f"group_{g:05d}.npz")
        if saved is not None and os.path.exists(saved):
            with np.load(saved) as z:
                parts.append({k: z[k] for k in z.files})
            if progress:
                progress((g * num_envs + keep) * episode_steps)
            continue
        keys = jax.vmap(lambda e: jax.random.fold_in(key, e))(ids)
        s = init(keys)
        trs = []
        for t0 in range(0, episode_steps, chunk):
            s, tr = run(params, s, keys, t0)
            trs.append(jax.device_get(tr))
            if progress:
                progress(g * num_envs * episode_steps + (t0 + chunk) * keep)
        group = {}
        for k in trs[0]:
            x = np.concatenate([p[k] for p in trs], 0)[:, :keep]   # (T, keep, ...)
            group[k] = np.swapaxes(x, 0, 1).reshape((-1,) + x.shape[2:])   # episode-major
        if saved is not None:
            with atomic_path(saved) as tmp:
                with open(tmp, "wb") as f:
                    np.savez(f, **group)
        parts.append(group)
    out = {k: np.concatenate([p[k] for p in parts], 0)[:transitions] for k in parts[0]}
    return out


def relabel(raw: dict, goal, episode_steps: int = EPISODE_STEPS) -> dict:
    """Add D4RL's relabelled rewards/terminals (next (x, y) within 0.5 of ``goal``) and the
    timeouts (each episode's last row, and the file's last row, also where terminal: D4RL's
    AntMaze terminals mark the goal region, they do not end its episodes) to episode-major raw
    arrays."""
    n = len(raw["observations"])
    near = np.linalg.norm(np.asarray(raw["next_observations"])[:, :2] - np.asarray(goal)[None],
                          axis=1) <= antmaze.GOAL_RADIUS
    timeouts = (np.arange(n) % episode_steps) == episode_steps - 1
    timeouts[-1] = True
    out = dict(raw)
    out.update(rewards=near.astype(np.float32), terminals=near, timeouts=timeouts)
    return out


def _task_key(task: str, seed: int):
    import jax
    return jax.random.fold_in(jax.random.PRNGKey(seed),
                              1 + antmaze.TASK_NAMES.index(antmaze.get_task(task).name))


def relabel_goal(task: str, seed: int):
    """The dataset's evaluation goal: one draw of D4RL's noisy goal from the seed (a key apart
    from the episodes' ones)."""
    import jax
    key = jax.random.fold_in(_task_key(task, seed), 1)
    return np.asarray(jax.device_get(antmaze.eval_goal(task, key)), np.float64)


def build(task: str, seed: int = 0, root: str | None = None, *, force: bool = False,
          transitions: int = 1_000_000, num_envs: int | None = None,
          episode_steps: int = EPISODE_STEPS, assets: str | None = None,
          max_geom_pairs: int | None = antmaze.DEFAULT_MAX_GEOM_PAIRS,
          verbose: bool = False, **_ignored) -> str:
    """Generate ``task`` into the cache (unless present) and return its path."""
    import jax
    from qgdp_jax.data.generated import _write
    t = antmaze.get_task(task)
    path = dataset_path(t.name, seed, root)
    if os.path.exists(path) and os.path.exists(path + ".sha256") and not force:
        return path
    num_envs = default_num_envs() if num_envs is None else int(num_envs)
    expert = antmaze.load_expert(assets)
    key = jax.random.fold_in(_task_key(t.name, seed), 0)   # episode e: fold_in(key, e)
    t0 = time.time()

    def progress(done):
        if verbose:
            print(f"{t.name}: {min(done, transitions)}/{transitions} transitions, "
                  f"{time.time() - t0:.0f}s", flush=True)

    # an interrupted build goes on from its finished groups (same task, sizes, artefact,
    # generator and platform: anything else starts afresh)
    from qgdp_jax.data import recipes
    tag = json.dumps(dict(task=t.name, seed=seed, transitions=transitions, num_envs=num_envs,
                          episode_steps=episode_steps, max_geom_pairs=max_geom_pairs,
                          action_noise=ACTION_NOISE, artefact=expert["sha256"],
                          generator=GENERATOR_VERSION, platform=recipes.platform_key()),
                     sort_keys=True)
    from qgdp_jax.data.generated import partial_path
    partial = partial_path(t.name, seed, root, suffix="")
    resumed = [0]

    def on_resume(groups):
        resumed[0] = groups
        if verbose:
            print(f"{t.name}: going on from {groups} saved groups of {num_envs} episodes",
                  flush=True)
    raw = collect(t.name, expert["params"], expert["hidden"], key, transitions, num_envs,
                  episode_steps, max_geom_pairs, ACTION_NOISE, progress, partial, tag,
                  on_resume)
    goal = relabel_goal(t.name, seed)
    arrays = relabel(raw, goal, episode_steps)
    arrays["infos/goal"] = arrays.pop("goals")
    _write(path, arrays, dict(task=t.name, seed=seed, artefact_sha256=expert["sha256"],
                              episode_steps=episode_steps, transitions=transitions,
                              eval_goal_x=float(goal[0]), eval_goal_y=float(goal[1]),
                              action_noise=ACTION_NOISE,
                              max_geom_pairs=-1 if max_geom_pairs is None else max_geom_pairs,
                              generator_version=GENERATOR_VERSION,
                              seconds=round(time.time() - t0, 2), resumed_groups=resumed[0],
                              device=str(jax.devices()[0])))
    shutil.rmtree(partial, ignore_errors=True)
    return path


def load_arrays(task: str, seed: int = 0, root: str | None = None, *, build_missing: bool = True,
                verbose: bool = False, transitions: int = 1_000_000,
                episode_steps: int = EPISODE_STEPS, assets: str | None = None, **build_kw) -> dict:
    """Raw D4RL-schema arrays of a generated AntMaze task (built on first use), sha256-checked,
    with ``infos/goal``."""
    import h5py
    from qgdp_jax.data.d4rl_io import DatasetNotFoundError, read_d4rl_hdf5
    from qgdp_jax.data.generated import DatasetIntegrityError, verify
    t = antmaze.get_task(task)
    path = dataset_path(t.name, seed, root)
    if not os.path.exists(path):
        if not build_missing:
            raise DatasetNotFoundError(f"{t.name} (seed {seed}) not built at {path}; run "
                                       f"`python -m experiments.datasets build {t.name}`")
        build(t.name, seed, root, verbose=verbose, transitions=transitions,
              episode_steps=episode_steps, assets=assets,
              **{k: v for k, v in build_kw.items() if k in ("num_envs", "max_geom_pairs")})
    verify(path)
    with h5py.File(path, "r") as f:
        stored = str(f.attrs.get("artefact_sha256", ""))
        rows = int(f["rewards"].shape[0])
        steps = int(f.attrs.get("episode_steps", -1))
        goals = np.asarray(f["infos/goal"][()])
    expert = antmaze.load_expert(assets)
    if stored != expert["sha256"]:
        raise DatasetIntegrityError(f"{path} was generated from another expert than "
                                    f"{expert['path']}; rebuild it with `python -m "
                                    f"experiments.datasets build {t.name} --force`")
    if rows != transitions or steps != episode_steps:
        raise DatasetIntegrityError(f"{path} holds {rows} transitions ({steps}-step episodes), "
                                    f"not the {transitions} ({episode_steps}) requested; rebuild "
                                    f"with --force or use another --data-dir")
    raw = read_d4rl_hdf5(path)
    raw["infos/goal"] = goals
    return raw


def from_arrays(task: str, raw: dict) -> tuple[Dataset, np.ndarray]:
    from qgdp_jax.data.d4rl_io import d4rl_transitions
    arrays, ends = d4rl_transitions({k: v for k, v in raw.items() if not k.startswith("infos/")})
    return make_dataset(**arrays, obs_dim=antmaze.OBS_DIM, action_dim=antmaze.ACTION_DIM), ends


def behaviour_success(returns) -> float:
    """100 x the share of episodes that reach the evaluation goal (a positive return: the
    sparse reward is 1 at the goal and 0 elsewhere), on the scale of AntMaze's score."""
    return float(100.0 * np.mean(np.asarray(returns) > 0))


def stats(task: str, raw: dict, *_args) -> dict:
    """Transitions, episodes (timeout-delimited), rows at the goal, and how many episodes ever
    reach the evaluation goal (``goal_episodes``; x 100 / episodes = ``behaviour_success``)."""
    rew = np.asarray(raw["rewards"], np.float64)
    term = np.asarray(raw["terminals"], bool)
    tout = np.asarray(raw["timeouts"], bool)
    ends = np.unique(np.r_[np.flatnonzero(tout), len(rew) - 1])
    starts = np.r_[0, ends[:-1] + 1]
    lengths = ends - starts + 1
    ret = np.add.reduceat(rew, starts)
    hit = ret > 0
    return dict(task=antmaze.get_task(task).name, transitions=int(len(rew)),
                episodes=int(len(lengths)), terminals=int(term.sum()),
                mean_return=float(ret.mean()), std_return=float(ret.std()),
                min_return=float(ret.min()), max_return=float(ret.max()),
                mean_length=float(lengths.mean()), max_length=int(lengths.max()),
                complete_episodes=int((lengths >= lengths.max()).sum()),
                goal_episodes=int(hit.sum()),
                behaviour_success=behaviour_success(ret), normalized_score=None)
