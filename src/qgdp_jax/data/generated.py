"""D4RL-protocol datasets generated offline in the MJX envs, from committed behaviour artefacts.

Tasks ``{hopper,walker2d,halfcheetah}-{random,medium,medium-replay,medium-expert,expert}``:

* random: 1M transitions, uniform actions in [-1, 1];
* medium / expert: 1M transitions of the stochastic (tanh-Gaussian) SAC policy snapshot
  ``medium_index`` / ``expert_index`` of ``assets/behaviour/ENV_policies.npz``;
* medium-expert: medium followed by expert (2M);
* medium-replay: a regeneration of what SAC training collected up to the medium snapshot:
  ``snap_steps[0]`` uniform-random steps, then snapshot i's policy for
  ``snap_steps[i+1] - snap_steps[i]`` steps (i < medium_index), on the training run's
  ``num_envs`` parallel envs whose episodes continue across segments. Training updated the
  policy every iteration; here it changes once per snapshot interval (``--snapshot-every``:
  6,400 env steps for hopper, 12,800 for walker2d and halfcheetah in the committed runs).

Rollouts are ``jit(lax.scan)`` over ``vmap``-ed envs (1M sets: ``default_num_envs()`` parallel
streams, 1000 x 1000 steps on a GPU, where fewer sequential steps is what makes generation
fast, 100 x 10,000 on CPU), finished envs reset in place; the file records its ``num_envs``.
Transitions are stored env-major so episodes are contiguous; the unfinished episode at the
end of each parallel stream is flagged as a timeout (``stats`` reports complete episodes
separately).

Storage: the D4RL hdf5 schema (observations, actions, rewards, next_observations, terminals,
timeouts; readable by ``d4rl_io.load_d4rl``) at ``$QGDP_DATA_DIR`` (default
``~/.cache/qgdp_jax``)/``TASK-seedS.hdf5``, with ``.sha256`` beside it, written at build time and
checked on every load. (Minari's writer stores one HDF5 group per episode, ~45k groups for
random hopper, so the flat D4RL schema is used instead.) Generation is deterministic for a given
seed, artefact and platform (same seed -> same bytes, tested on CPU); floating-point results may
differ between CPU and GPU, so the sha256 guards the cache, it is not a cross-platform
fingerprint.

Every ``task`` argument takes a name or an ``envs.TaskSpec`` (``envs.get_task``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from importlib import resources

import numpy as np

from qgdp_jax import envs
from qgdp_jax.envs import antmaze
from qgdp_jax.data import antmaze_data
from qgdp_jax.data import recipes
from qgdp_jax.data import DataError, Dataset, episode_returns, make_dataset
from qgdp_jax.util.files import atomic_open, atomic_path
from qgdp_jax.data.recipes import RecipeMismatchError  # noqa: F401  (re-exported for callers)

GENERATOR_VERSION = 1  # v1; v2's is in assets/recipes/v2.json
CHUNK = 50  # env steps per jitted scan call


class DatasetIntegrityError(DataError):
    """A cached dataset's sha256 (or provenance) does not match."""


def data_dir(path: str | None = None) -> str:
    return path or os.environ.get("QGDP_DATA_DIR", os.path.expanduser("~/.cache/qgdp_jax"))


def default_num_envs() -> int:
    """Parallel envs for random/medium/expert: 1000 (x 1000 steps) on an accelerator, where a
    step of 1000 envs costs about one of 1; 100 (x 10,000 steps) on CPU, where large batches
    ran slower per env step (hopper: ~1.9k vs 5-6k steps/s on a 2-core CPU)."""
    import jax
    return 100 if jax.default_backend() == "cpu" else 1000


def task_recipe(task: str, recipe: str | None = None) -> str:
    """The recipe ``task`` is built by (``recipe``, or the default). AntMaze tasks have one
    build, ``antmaze_data``'s (D4RL hdf5 in the cache, like v1), whatever the default; v2 covers
    the locomotion envs only, so asking for it there is a DataError."""
    if antmaze.is_task(task):
        if recipe is not None and recipes.check_recipe(recipe) != "v1":
            raise DataError(f"{task}: AntMaze tasks have no recipe {recipe} (v2 covers hopper, "
                            f"walker2d, halfcheetah and ant); use recipe v1 or leave it out")
        return "v1"
    return recipes.check_recipe(recipe)


def _is_antmaze(task: str, recipe: str | None) -> bool:
    """An AntMaze task (built by ``antmaze_data``); refuses a recipe other than v1 for one."""
    return antmaze.is_task(task) and task_recipe(task, recipe) == "v1"


def eval_target(task: str, recipe: str | None = None) -> tuple[str, str]:
    """(backend, reference) a policy trained on the generated ``task`` of ``recipe`` is scored
    in: the physics its data came from and the random/expert returns measured there. v1:
    brax's MJX envs, ``"mjx"``; v2: the Gymnasium-v5 port, ``"mjx_v2"``; AntMaze: its own
    env, ``"success"``."""
    if antmaze.is_task(task):
        task_recipe(task, recipe)
        return "antmaze", "success"
    envs.parse_task(task)
    return ("gym", "mjx_v2") if recipes.check_recipe(recipe) == "v2" else ("brax", "mjx")


def dataset_path(task: str, seed: int = 0, root: str | None = None,
                 recipe: str | None = None) -> str:
    """v1: ``DIR/ENV-KIND-seedS.hdf5``; v2: the Minari dataset folder
    ``DIR/minari/mjx/ENV/KIND-v2`` (seed 0) or ``.../KIND-seedS-v2``; AntMaze:
    ``antmaze_data.dataset_path``."""
    if _is_antmaze(task, recipe):
        return antmaze_data.dataset_path(task, seed, root)
    env, kind = envs.parse_task(task)
    if recipes.check_recipe(recipe) == "v2":
        from qgdp_jax.data.minari_io import dataset_dir
        return dataset_dir(minari_id(task, seed), minari_root(root))
    return os.path.join(data_dir(root), f"{env}-{kind}-seed{seed}.hdf5")


def is_built(task: str, seed: int = 0, root: str | None = None,
             recipe: str | None = None) -> bool:
    """Whether the locomotion ``task`` of ``recipe`` is in the cache (its data and the record
    a finished build writes last); not checked against its digest here (``load_arrays`` is)."""
    path = dataset_path(task, seed, root, recipe)
    if task_recipe(task, recipe) == "v2":
        return os.path.exists(os.path.join(path, _V2_SIDECAR))
    return os.path.exists(path) and os.path.exists(path + ".sha256")


def minari_root(root: str | None = None) -> str:
    """The Minari root of the cache: ``MINARI_DATASETS_PATH=$(this) minari.load_dataset(...)``."""
    return os.path.join(data_dir(root), "minari")


def minari_id(task: str, seed: int = 0) -> str:
    """``hopper-medium-replay`` -> ``mjx/hopper/medium-replay-v2`` (seed 0), or
    ``mjx/hopper/medium-replay-seed1-v2``."""
    env, kind = envs.parse_task(task)
    return f"mjx/{env}/{kind}{'' if seed == 0 else f'-seed{seed}'}-v2"


def obs_action_dims(env_name: str, recipe: str | None = None) -> tuple[int, int]:
    """(obs_dim, action_dim) of ``env_name`` in the recipe's physics (v2 ant: 105 obs)."""
    if recipes.check_recipe(recipe) == "v2":
        e = recipes.load_recipe("v2")["envs"][env_name]
        return int(e["obs_dim"]), int(e["action_dim"])
    spec = envs.env_spec(env_name)
    return spec.obs_dim, spec.action_dim


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------------- artefacts

def artefact_path(env_name: str, assets: str | None = None, recipe: str | None = None) -> str:
    if assets is not None:
        return os.path.join(assets, f"{env_name}_policies.npz")
    sub = "behaviour_v2" if recipes.check_recipe(recipe) == "v2" else "behaviour"
    return str(resources.files("qgdp_jax").joinpath(f"assets/{sub}/{env_name}_policies.npz"))


def load_behaviour(env_name: str, assets: str | None = None, recipe: str | None = None) -> dict:
    """The committed SAC snapshots of ``env_name``: params per snapshot plus metadata."""
    path = artefact_path(env_name, assets, recipe)
    if not os.path.exists(path):
        phys = " --physics gym" if recipes.check_recipe(recipe) == "v2" else ""
        raise DataError(f"no behaviour artefact for {env_name!r} at {path} "
                        f"(train one with `python -m experiments.behaviour {env_name}{phys}`)")
    z = np.load(path)
    meta = {k: z[k] for k in z.files if not k.startswith("actor/")}
    actor = {k[len("actor/"):]: z[k] for k in z.files if k.startswith("actor/")}
    return dict(path=path, sha256=sha256_file(path), actor=actor,
                snap_steps=meta["snap_steps"], snap_eval=meta["snap_eval"],
                medium_index=int(meta["medium_index"]), expert_index=int(meta["expert_index"]),
                num_envs=int(meta["num_envs"]), hidden=tuple(int(h) for h in meta["hidden"]))


def snapshot_params(beh: dict, i: int):
    from qgdp_jax.data import behaviour_sac as sac
    return sac.params_from_numpy({k: v[i] for k, v in beh["actor"].items()})


# ----------------------------------------------------------------------------- rollouts

def make_physics_env(env_name: str, episode_length: int, physics: str = "brax"):
    """``physics="brax"``: ``envs.make_env`` (v1); ``"gym"``: ``gym_mjx.make_gym_env`` (v2)."""
    if physics == "gym":
        from qgdp_jax.envs import gym_mjx
        return gym_mjx.make_gym_env(env_name, episode_length)
    if physics != "brax":
        raise DataError(f"unknown physics {physics!r} (brax|gym)")
    return envs.make_env(env_name, episode_length)


@functools.lru_cache(maxsize=None)
def _rollout_fn(env_name: str, episode_length: int, num_envs: int, hidden: tuple,
                physics: str = "brax"):
    """jit(chunk): (params, use_policy, state, key, length=CHUNK) -> (state, transitions
    (length, N, ...)); ``length`` is static (one compile per distinct length)."""
    import jax
    import jax.numpy as jnp
    from qgdp_jax.data import behaviour_sac as sac

    env = make_physics_env(env_name, episode_length, physics)
    action_dim = obs_action_dims(env_name, "v2" if physics == "gym" else "v1")[1]
    actor = sac.Actor(action_dim, hidden)
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)

    def step(carry, k):
        params, use_policy, s = carry
        ka, kr = jax.random.split(k)
        a_pol = sac.policy_apply(actor, params, s.obs, ka)
        a_uni = jax.random.uniform(ka, a_pol.shape, minval=-1.0, maxval=1.0)
        a = jnp.where(use_policy, a_pol, a_uni)
        s2 = v_step(s, a)
        tr = dict(observations=s.obs, actions=a, rewards=s2.reward, next_observations=s2.obs,
                  terminals=s2.info["terminal"], timeouts=s2.info["truncation"])
        done = s2.done > 0
        fresh = v_reset(jax.random.split(kr, num_envs))
        s3 = sac.where_rows(done, fresh, s2)   # finished envs reset in place
        return (params, use_policy, s3), tr

    @functools.partial(jax.jit, static_argnames="length")
    def chunk(params, use_policy, state, key, length=CHUNK):
        (_, _, state), tr = jax.lax.scan(step, (params, use_policy, state),
                                         jax.random.split(key, length))
        return state, tr

    @jax.jit
    def reset(key):
        return v_reset(jax.random.split(key, num_envs))

    return reset, chunk


def _progress(verbose: bool, line, every: int = 10 * CHUNK):
    """progress(done, total) for rollout_segments: prints ``line(done, total)`` each time
    ``done`` passes a multiple of ``every`` steps per stream, and at the end."""
    last = 0

    def progress(done, total):
        nonlocal last
        if verbose and (done // every > last or done == total):
            last = done // every
            print(line(done, total), flush=True)

    return progress


def _write_partial(folder: str, tag: str, state, key, done: int, start: int, parts) -> None:
    """The rollout's transitions since ``start`` as a file of their own, then the state they
    end in (env states, key, steps done): each save writes only its new steps, and a state
    file never names steps whose file is not complete."""
    import jax
    os.makedirs(folder, exist_ok=True)
    if parts:
        with atomic_path(os.path.join(folder, f"part_{done:09d}.npz")) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, start=start, **{k: np.concatenate([p[k] for p in parts], 0)
                                            for k in parts[0]})
    leaves = {f"leaf{i}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
    with atomic_path(os.path.join(folder, "state.npz")) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, tag=tag, done=done, key=np.asarray(key), **leaves)


def _read_partial(folder: str, tag: str, like):
    """(state, key, steps done, transitions so far) of a rollout saved by ``_write_partial``
    with the same ``tag``, else None (a partial of another build is removed)."""
    import shutil

    import jax
    import jax.numpy as jnp
    path = os.path.join(folder, "state.npz")
    if not os.path.exists(path):
        return None
    z = np.load(path)
    if str(z["tag"]) != tag:
        shutil.rmtree(folder)
        return None
    done, treedef = int(z["done"]), jax.tree.structure(like)
    state = jax.tree.unflatten(treedef, [jnp.asarray(z[f"leaf{i}"])
                                         for i in range(treedef.num_leaves)])
    files = sorted(f for f in os.listdir(folder) if f.startswith("part_"))
    parts, end = [], 0
    for f in files:
        if int(f[5:14]) > done:   # written after the last state: not part of it
            os.remove(os.path.join(folder, f))
            continue
        with np.load(os.path.join(folder, f)) as p:
            if int(p["start"]) != end:
                raise DataError(f"{folder}: partial rollout files do not join at step {end}; "
                                f"remove the folder to build from the start")
            parts.append({k: p[k] for k in p.files if k != "start"})
        end = int(f[5:14])
    if end != done:
        raise DataError(f"{folder}: partial rollout ends at step {end}, its state at {done}")
    return state, jnp.asarray(z["key"]), done, parts


def rollout_segments(env_name: str, segments, num_envs: int, key, hidden=(256, 256),
                     episode_length: int = envs.EPISODE_LENGTH, progress=None,
                     physics: str = "brax", complete_only: bool = False,
                     partial: str | None = None, tag: str = "",
                     save_every_s: float = 300.0, on_resume=None) -> dict:
    """Roll ``num_envs`` parallel envs through ``segments`` = [(params or None, steps_per_env)],
    episodes continuing across segments; returns env-major flat arrays with the last
    transition of every stream flagged as a timeout (unless terminal). ``complete_only``:
    instead drop each stream's unfinished last episode (v2 medium-replay: complete episodes
    only, so every stream ends on a termination or a 1000-step time limit).

    ``partial``: a folder where the rollout saves itself every ``save_every_s`` seconds and
    when interrupted (KeyboardInterrupt, e.g. a runner's SIGINT), and from which a call with
    the same ``tag`` (what identifies the build) goes on; the env states and key are saved
    exactly, so a resumed rollout returns the same bytes as an uncut one. ``on_resume(done,
    total)`` is called (steps per stream) when it goes on from a save."""
    import jax
    import jax.numpy as jnp
    from qgdp_jax.data import behaviour_sac as sac

    reset, chunk = _rollout_fn(env_name, episode_length, num_envs, tuple(hidden), physics)
    obs_dim, action_dim = obs_action_dims(env_name, "v2" if physics == "gym" else "v1")
    dummy = jax.tree.map(jnp.zeros_like, sac.Actor(action_dim, tuple(hidden)).init(
        jax.random.PRNGKey(0), jnp.zeros((1, obs_dim))))
    key, k0 = jax.random.split(key)
    state = reset(k0)
    parts = []
    total = sum(t for _, t in segments)
    done_steps = 0
    saved = _read_partial(partial, tag, state) if partial else None
    if saved is not None:
        state, key, done_steps, parts = saved
        if on_resume:
            on_resume(done_steps, total)
    stored, saved_to, last_save, pos = len(parts), done_steps, time.time(), 0
    n_parts = len(parts)   # parts of the committed state (below)

    def save():   # the parts since the last save, then the state they end in
        nonlocal stored, saved_to, last_save
        _write_partial(partial, tag, state, key, done_steps, saved_to, parts[stored:])
        stored, saved_to, last_save = len(parts), done_steps, time.time()
    try:
        for params, steps in segments:
            use = jnp.asarray(params is not None)
            p = dummy if params is None else params
            # CHUNK-step scans, then one shorter scan for a remainder (v2 medium-replay: a
            # snapshot interval of 13,312 env steps over 128 streams is 104 steps per stream)
            for length in [CHUNK] * (steps // CHUNK) + ([steps % CHUNK] if steps % CHUNK else []):
                pos += length
                if pos <= done_steps:   # rolled before the resume: its key split is spent
                    continue
                next_key, k = jax.random.split(key)
                next_state, tr = chunk(p, use, state, k, length)
                parts.append(jax.device_get(tr))
                n = len(parts)
                # committed together (no call between the stores, so an interrupt sees the
                # state, key and steps of one and the same chunk)
                state, key, done_steps, n_parts = next_state, next_key, pos, n
                if progress:
                    progress(done_steps, total)
                if partial and time.time() - last_save > save_every_s:
                    save()
    except KeyboardInterrupt:
        del parts[n_parts:]
        if partial:
            save()
        raise
    out = {}
    for name in parts[0]:
        x = np.concatenate([p[name] for p in parts], 0)  # (T, N, ...)
        x = np.swapaxes(x, 0, 1)  # env-major
        out[name] = x.reshape((-1,) + x.shape[2:])
    t = total
    out["terminals"] = out["terminals"] > 0
    out["timeouts"] = out["timeouts"] > 0
    if complete_only:
        ends = (out["terminals"] | out["timeouts"]).reshape(num_envs, t)
        stop = np.where(ends.any(1), t - np.argmax(ends[:, ::-1], 1), 0)  # rows kept per stream
        keep = (np.arange(t)[None, :] < stop[:, None]).reshape(-1)
        out = {k: v[keep] for k, v in out.items()}
        out["stream_rows"] = stop.astype(np.int64)  # not a D4RL key: the caller pops it
        return out
    last = np.arange(num_envs) * t + t - 1
    out["timeouts"][last] = ~out["terminals"][last]
    return out


# ----------------------------------------------------------------------------- build / load

def _plan(env_name: str, kind: str, beh: dict | None, transitions: int, num_envs: int,
          replay_envs: int | None = None):
    """[(snapshot index or None, steps_per_env)] and the number of parallel envs.

    medium-replay runs on the training run's ``num_envs`` streams, or on ``replay_envs``
    (v2's recipe): each snapshot interval's env steps are then spread over fewer, longer
    streams, so that episodes complete even where training ran many envs at once."""
    if kind == "random":
        return [(None, transitions // num_envs)], num_envs
    if kind in ("medium", "expert"):
        idx = beh["medium_index"] if kind == "medium" else beh["expert_index"]
        return [(idx, transitions // num_envs)], num_envs
    if kind == "medium-replay":
        n = int(beh["num_envs"]) if replay_envs is None else int(replay_envs)
        steps, med = beh["snap_steps"], beh["medium_index"]
        segs = [(None, int(steps[0]) // n)]
        segs += [(i, int(steps[i + 1] - steps[i]) // n) for i in range(med)]
        return [s for s in segs if s[1] > 0], n
    raise DataError(f"no generation plan for kind {kind!r}")


def build(task: str, seed: int = 0, root: str | None = None, *, force: bool = False,
          transitions: int = 1_000_000, num_envs: int | None = None,
          episode_length: int = envs.EPISODE_LENGTH, assets: str | None = None,
          verbose: bool = False, recipe: str | None = None,
          accept_mismatch: bool = False) -> str:
    """Generate ``task`` into the cache (unless present) and return its path (v2: the Minari
    dataset folder; a build that does not reproduce the recipe's committed sha256 raises
    ``RecipeMismatchError`` and writes nothing, unless ``accept_mismatch``)."""
    import jax

    if _is_antmaze(task, recipe):
        # AntMaze: its own protocol (antmaze_data)
        return antmaze_data.build(task, seed, root, force=force, transitions=transitions,
                                  num_envs=num_envs, assets=assets, verbose=verbose)
    if recipes.check_recipe(recipe) == "v2":
        return _build_v2(task, seed, root, force=force, transitions=transitions,
                         num_envs=num_envs, episode_length=episode_length, assets=assets,
                         verbose=verbose, accept_mismatch=accept_mismatch)
    env_name, kind = envs.parse_task(task)
    path = dataset_path(task, seed, root, "v1")
    if os.path.exists(path) and os.path.exists(path + ".sha256") and not force:
        return path
    if kind == "medium-expert":
        t0 = time.time()  # its parts' builds, where this call makes them, count as its own
        parts = [load_arrays(f"{env_name}-{k}", seed, root, recipe="v1",
                             transitions=transitions, num_envs=num_envs,
                             episode_length=episode_length, assets=assets, verbose=verbose)
                 for k in ("medium", "expert")]
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        beh = load_behaviour(env_name, assets, "v1")
        _write(path, arrays, dict(task=str(task), seed=seed, artefact_sha256=beh["sha256"],
                                  episode_length=episode_length,
                                  generator_version=GENERATOR_VERSION,
                                  seconds=round(time.time() - t0, 2),
                                  device=str(jax.devices()[0])))
        return path
    num_envs = default_num_envs() if num_envs is None else num_envs
    if transitions % num_envs:
        raise DataError(f"transitions {transitions} must be a multiple of num_envs {num_envs}")
    beh = None if kind == "random" else load_behaviour(env_name, assets, "v1")
    plan, n = _plan(env_name, kind, beh, transitions, num_envs)
    hidden = beh["hidden"] if beh else (256, 256)
    segments = [(None if i is None else snapshot_params(beh, i), t) for i, t in plan]
    key = jax.random.fold_in(jax.random.PRNGKey(seed), envs.TASKS.index(f"{env_name}-{kind}"))
    t0 = time.time()

    progress = _progress(verbose, lambda done, total: f"{task}: {done * n}/{total * n} "
                         f"transitions, {time.time() - t0:.0f}s")
    arrays = rollout_segments(env_name, segments, n, key, hidden, episode_length, progress)
    _write(path, arrays, dict(task=str(task), seed=seed, num_envs=n,
                              artefact_sha256=beh["sha256"] if beh else "",
                              episode_length=episode_length, generator_version=GENERATOR_VERSION,
                              seconds=round(time.time() - t0, 2), device=str(jax.devices()[0])))
    return path


# kept out of the hdf5 (in its .build.json) so its bytes, and sha256, are reproducible
_VOLATILE = ("seconds", "device", "resumed_groups")


def _write(path: str, arrays: dict, attrs: dict) -> None:
    from qgdp_jax.data.d4rl_io import write_d4rl_hdf5
    # the sidecars follow the file: a failed write leaves the earlier file and its sidecars
    with atomic_path(path) as tmp:
        write_d4rl_hdf5(tmp, arrays, attrs={k: v for k, v in attrs.items() if k not in _VOLATILE})
        digest = sha256_file(tmp)
    with atomic_open(path + ".sha256") as f:
        f.write(f"{digest}  {os.path.basename(path)}\n")
    with atomic_open(path + ".build.json") as f:
        json.dump({k: attrs[k] for k in _VOLATILE if k in attrs}, f)


def verify(path: str) -> str:
    """Check ``path`` against its ``.sha256``; returns the digest or raises
    DatasetIntegrityError."""
    side = path + ".sha256"
    if not os.path.exists(side):
        raise DatasetIntegrityError(f"{path} has no {os.path.basename(side)}; rebuild it with "
                                    f"`python -m experiments.datasets build TASK --force`")
    want = open(side).read().split()[0]
    got = sha256_file(path)
    if got != want:
        raise DatasetIntegrityError(f"sha256 mismatch for {path} (expected {want[:16]}..., got "
                                    f"{got[:16]}...); delete it or rebuild with --force")
    return got


def load_arrays(task: str, seed: int = 0, root: str | None = None, *, build_missing: bool = True,
                verbose: bool = False, recipe: str | None = None, **build_kw) -> dict:
    """Raw D4RL-schema arrays of a generated task (built on first use), sha256-checked."""
    from qgdp_jax.data.d4rl_io import DatasetNotFoundError, read_d4rl_hdf5
    if _is_antmaze(task, recipe):
        return antmaze_data.load_arrays(task, seed, root, build_missing=build_missing,
                                        verbose=verbose, **{k: v for k, v in build_kw.items()
                                                            if k != "episode_length"})
    if recipes.check_recipe(recipe) == "v2":
        return _load_arrays_v2(task, seed, root, build_missing=build_missing, verbose=verbose,
                               **build_kw)
    path = dataset_path(task, seed, root, "v1")
    if not os.path.exists(path):
        if not build_missing:
            raise DatasetNotFoundError(f"{task} (seed {seed}) not built at {path}; run "
                                       f"`python -m experiments.datasets build {task}`")
        build(task, seed, root, verbose=verbose, recipe="v1", **build_kw)
    verify(path)
    import h5py
    env_name, kind = envs.parse_task(task)
    with h5py.File(path, "r") as f:
        stored = str(f.attrs.get("artefact_sha256", ""))
        rows = int(f["rewards"].shape[0])
        ep_len = int(f.attrs.get("episode_length", -1))
    beh = None if kind == "random" else load_behaviour(env_name, build_kw.get("assets"), "v1")
    if beh is not None and stored != beh["sha256"]:
        raise DatasetIntegrityError(f"{path} was generated from another behaviour artefact "
                                    f"than {beh['path']} (an older release?); rebuild it with "
                                    f"`python -m experiments.datasets build {task} --force`")
    n = build_kw.get("transitions", 1_000_000)
    want = {"random": n, "medium": n, "expert": n, "medium-expert": 2 * n,
            "medium-replay": int(beh["snap_steps"][beh["medium_index"]]) if beh else None}[kind]
    if rows != want or ep_len != build_kw.get("episode_length", envs.EPISODE_LENGTH):
        raise DatasetIntegrityError(f"{path} holds {rows} transitions (episode_length {ep_len}), "
                                    f"not the {want} requested; rebuild with --force or use "
                                    f"another --data-dir")
    return read_d4rl_hdf5(path)


def load(task: str, seed: int = 0, root: str | None = None, **kw) -> tuple[Dataset, np.ndarray]:
    """``(Dataset, episode_ends)`` of a generated task, built and cached on first use."""
    return from_arrays(task, load_arrays(task, seed, root, **kw), kw.get("recipe"))


def from_arrays(task: str, raw: dict, recipe: str | None = None) -> tuple[Dataset, np.ndarray]:
    """``(Dataset, episode_ends)`` of raw D4RL-schema arrays of ``task`` (``load_arrays``)."""
    from qgdp_jax.data.d4rl_io import d4rl_transitions
    if antmaze.is_task(task):
        return antmaze_data.from_arrays(task, raw)
    arrays, ends = d4rl_transitions(raw)
    env_name, _ = envs.parse_task(task)
    obs_dim, action_dim = obs_action_dims(env_name, recipe)
    return make_dataset(**arrays, obs_dim=obs_dim, action_dim=action_dim), ends


def stats(task: str, raw: dict, episode_length: int = envs.EPISODE_LENGTH,
          recipe: str | None = None) -> dict:
    """transitions, episodes, return statistics and normalized behaviour score of raw arrays.

    ``episodes``/``*_return`` count every episode, including the unfinished one that ends each
    parallel stream; ``complete_*`` only episodes that terminated or ran the full
    ``episode_length``; the normalized score uses the complete ones. AntMaze tasks:
    ``antmaze_data.stats``."""
    if antmaze.is_task(task):
        return antmaze_data.stats(task, raw)
    env_name, _ = envs.parse_task(task)
    term = np.asarray(raw["terminals"], bool)
    ends = term | np.asarray(raw["timeouts"], bool)
    ret = episode_returns(raw["rewards"], ends)
    last = np.flatnonzero(np.r_[ends[:-1], True])
    lengths = np.diff(np.r_[-1, last])
    complete = term[last] | (lengths >= episode_length)
    cret = ret[complete] if complete.any() else ret
    out = dict(task=str(task), transitions=int(len(raw["rewards"])), episodes=int(len(ret)),
               terminals=int(term.sum()),
               mean_return=float(ret.mean()), std_return=float(ret.std()),
               min_return=float(ret.min()), max_return=float(ret.max()),
               mean_length=float(lengths.mean()),
               complete_episodes=int(complete.sum()), complete_mean_return=float(cret.mean()),
               complete_std_return=float(cret.std()))
    out["normalized_score"] = normalized_return(task, float(cret.mean()), recipe)
    out["recipe"] = recipes.check_recipe(recipe)
    return out


def normalized_return(task: str, mean_return: float, recipe: str | None = None) -> float | None:
    """A locomotion task's mean return, normalized with the references its recipe's data is
    scored with (``eval_target``) as committed now; None where there are none yet."""
    env_name, _ = envs.parse_task(task)
    try:
        return float(envs.normalized_score(env_name, mean_return, eval_target(task, recipe)[1]))
    except envs.EnvError:
        return None


def provenance(task: str, seed: int = 0, root: str | None = None,
               recipe: str | None = None) -> dict:
    """Which file a generated task is: its sha256 (from the sidecar that ``load_arrays`` has
    checked; not re-hashed), its recipe (the hdf5 attributes: task, seed, stream layout,
    artefact sha256, generator version) and the device and seconds of its build. A CPU build and
    a GPU build of one task differ (1M sets: 100 vs 1000 streams, another recipe; medium-replay:
    the same recipe, but float rounding in the physics), so results name the file they used."""
    if task_recipe(task, recipe) == "v2":
        return _provenance_v2(task, seed, root)
    import h5py
    path = dataset_path(task, seed, root, "v1")
    with open(path + ".sha256") as f:
        out = {"sha256": f.read().split()[0]}
    with h5py.File(path, "r") as f:  # what it was generated from: equal recipes, same sampling
        out["recipe"] = {k: (v.item() if hasattr(v, "item") else str(v))
                         for k, v in sorted(f.attrs.items())}
    if os.path.exists(path + ".build.json"):
        with open(path + ".build.json") as f:
            b = json.load(f)
        out.update(built_on=b.get("device"), build_seconds=b.get("seconds"))
    return out


def info(task: str, seed: int = 0, root: str | None = None, **kw) -> dict:
    recipe = task_recipe(task, kw.get("recipe"))
    out = stats(task, load_arrays(task, seed, root, **kw),
                kw.get("episode_length", envs.EPISODE_LENGTH), recipe)
    prov = provenance(task, seed, root, recipe)  # load_arrays has checked the sha256
    out.update(seed=seed, path=dataset_path(task, seed, root, recipe), sha256=prov["sha256"])
    if "built_on" in prov:
        out.update(build_seconds=prov["build_seconds"], device=prov["built_on"])
    if recipe == "v2":
        env_name, kind = envs.parse_task(task)
        out.update(minari_id=minari_id(task, seed), minari_root=minari_root(root),
                   platform=prov["platform"], layout=prov["layout"],
                   recipe_check=prov["recipe_check"],
                   recipe_check_at_build=prov["recipe_check_at_build"],
                   host_cpu=prov.get("host_cpu"),
                   resumed_from_env_steps=prov["resumed_from_env_steps"])
        if kind == "medium-replay":
            want = recipes.load_recipe("v2")["envs"][env_name]["medium_replay_min"]
            out.update(d4rl_size_min=want, meets_d4rl_size=out["transitions"] >= want)
    return out


def info_json(task: str, **kw) -> str:
    return json.dumps(info(task, **kw), indent=1)


# ----------------------------------------------------------------------------- v2 (Gymnasium-v5)

_V2_SIDECAR = "qgdp_recipe.json"  # beside data/ in the Minari folder: recipe, digests, build


def _v2_layout(n: int, recipe_build: bool = True) -> str:
    """The stream layout a digest is committed under; ``-custom`` for a build that is not the
    recipe's own (``_is_recipe_build``), whose digest the recipe never commits."""
    return f"{n}envs" if recipe_build else f"{n}envs-custom"


def _is_recipe_build(table: dict, env_name: str, kind: str, transitions: int,
                     episode_length: int, beh: dict | None) -> bool:
    """Is a v2 build the one the recipe's digests are of: the recipe's episode length and size
    (medium-replay's size is its medium point's, whatever ``transitions``), rolled from the
    package's own artefact? A reduced build, or one from other artefacts, is not compared
    with them (it would be refused as a mismatch under the same stream layout)."""
    if episode_length != table["episode_length"]:
        return False
    if kind != "medium-replay" and transitions != table["transitions"]:
        return False
    if beh is None:   # random: no artefact
        return True
    own = artefact_path(env_name, None, "v2")
    return os.path.exists(own) and beh["sha256"] == sha256_file(own)


def _build_v2(task, seed, root, *, force, transitions, num_envs, episode_length, assets,
              verbose, accept_mismatch) -> str:
    """v2: gym_mjx physics, medium-replay of complete episodes, Minari on disk, content
    sha256 checked against the committed recipe before anything is written."""
    import jax

    from qgdp_jax.data import minari_io
    table = recipes.load_recipe("v2")
    env_name, kind = envs.parse_task(task)
    folder = dataset_path(task, seed, root, "v2")
    if os.path.exists(os.path.join(folder, _V2_SIDECAR)) and not force:
        return folder
    t0 = time.time()
    resumed_from = [0]   # env steps that a save of an earlier, cut build had rolled
    if kind == "medium-expert":
        parts = [_load_arrays_v2(f"{env_name}-{k}", seed, root, transitions=transitions,
                                 num_envs=num_envs, episode_length=episode_length,
                                 assets=assets, verbose=verbose,
                                 accept_mismatch=accept_mismatch) for k in ("medium", "expert")]
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        beh = load_behaviour(env_name, assets, "v2")
        n = json.load(open(os.path.join(dataset_path(f"{env_name}-medium", seed, root, "v2"),
                                        _V2_SIDECAR)))["recipe"]["num_envs"]
    else:
        n = default_num_envs() if num_envs is None else num_envs
        if transitions % n:
            raise DataError(f"transitions {transitions} must be a multiple of num_envs {n}")
        beh = None if kind == "random" else load_behaviour(env_name, assets, "v2")
        plan, n = _plan(env_name, kind, beh, transitions, n,
                        table["envs"][env_name].get("medium_replay_num_envs"))
        hidden = beh["hidden"] if beh else (256, 256)
        segments = [(None if i is None else snapshot_params(beh, i), t) for i, t in plan]
        key = jax.random.fold_in(jax.random.PRNGKey(seed), envs.TASKS.index(f"{env_name}-{kind}"))

        progress = _progress(verbose, lambda done, total: f"{task} (v2): {done * n}/"
                             f"{total * n} env steps, {time.time() - t0:.0f}s")
        # an interrupted build goes on from its last save (same task, plan, artefact, sizes
        # and platform: anything else starts afresh)
        tag = hashlib.sha256(json.dumps(dict(
            task=task, seed=seed, num_envs=n, episode_length=episode_length,
            plan=[[None if i is None else int(i), int(t)] for i, t in plan],
            artefact=beh["sha256"] if beh else "", generator=table["generator_version"],
            platform=recipes.platform_key())).encode()).hexdigest()

        def on_resume(done, total):
            resumed_from[0] = done * n
            if verbose:
                print(f"{task} (v2): going on from a save at {done * n}/{total * n} env steps",
                      flush=True)
        arrays = rollout_segments(env_name, segments, n, key, hidden, episode_length, progress,
                                  physics="gym", complete_only=kind == "medium-replay",
                                  partial=partial_path(task, seed, root), tag=tag,
                                  on_resume=on_resume)
    stream_rows = arrays.pop("stream_rows", None)
    digest = recipes.content_sha256(arrays)
    platform = recipes.platform_key()
    own = _is_recipe_build(table, env_name, kind, transitions, episode_length, beh)
    layout = _v2_layout(n, own)
    check = (recipes.check_committed(table, task, seed, platform, layout, digest,
                                     accept_mismatch) if own else "unrecorded")
    if check != "match" and verbose:
        print(f"{task} (v2): {check}: sha256 {digest} is not the committed one for "
              f"{platform}/{layout}", flush=True)
    try:
        lo, hi = envs.reference_scores(env_name, "mjx_v2")
        ref = dict(random=lo, expert=hi)
    except envs.EnvError:
        ref = {}
    minari_io.write_minari(
        minari_id(task, seed), arrays, minari_root(root), env_id=table["envs"][env_name]["gym_id"],
        max_episode_steps=episode_length, ref_min_score=ref.get("random"),
        ref_max_score=ref.get("expert"), algorithm_name="qgdp_jax SAC behaviour (issue 70 v2)",
        # the module's name when v2 was recorded (now qgdp_jax.envs.gym_mjx): the text is part
        # of the dataset's metadata, so it stays as the recipe's sha256 has it
        description=f"{task} generated in Gymnasium-v5 physics (qgdp_jax.gym_mjx), recipe v2, "
                    f"seed {seed}", requirements=["qgdp_jax"])
    side = dict(recipe=dict(task=task, seed=seed, recipe="v2", num_envs=n,
                            generator_version=table["generator_version"],
                            physics=table["physics"], episode_length=episode_length,
                            artefact_sha256=beh["sha256"] if beh else "",
                            transitions_requested=transitions),
                content_sha256=digest, platform=platform, layout=layout,
                recipe_check=check, transitions=int(len(arrays["rewards"])),
                stream_rows=None if stream_rows is None else [int(x) for x in stream_rows],
                built_on=str(jax.devices()[0]), host_cpu=recipes.host_cpu(),
                seconds=round(time.time() - t0, 2), resumed_from_env_steps=resumed_from[0])
    with atomic_open(os.path.join(folder, _V2_SIDECAR)) as f:
        json.dump(side, f, indent=1)
    partial = partial_path(task, seed, root)
    if os.path.isdir(partial):
        import shutil
        shutil.rmtree(partial)
    return folder


def partial_path(task: str, seed: int = 0, root: str | None = None,
                 suffix: str = "-v2") -> str:
    """Where an interrupted build keeps its rollout so far: ``$QGDP_DATA_DIR/partial/``,
    outside the datasets (``suffix`` "-v2" for the locomotion recipe, "" for AntMaze)."""
    return os.path.join(data_dir(root), "partial", f"{task}-seed{seed}{suffix}")


def _sidecar_v2(task, seed, root) -> dict:
    from qgdp_jax.data.d4rl_io import DatasetNotFoundError
    folder = dataset_path(task, seed, root, "v2")
    if not os.path.exists(os.path.join(folder, _V2_SIDECAR)):
        raise DatasetNotFoundError(f"{task} (recipe v2, seed {seed}) not built at {folder}; run "
                                   f"`python -m experiments.datasets build {task} --recipe v2`")
    with open(os.path.join(folder, _V2_SIDECAR)) as f:
        return json.load(f)


def _load_arrays_v2(task, seed, root, *, build_missing=True, verbose=False,
                    accept_mismatch=False, **build_kw) -> dict:
    from qgdp_jax.data import minari_io
    from qgdp_jax.data.d4rl_io import DatasetNotFoundError
    folder = dataset_path(task, seed, root, "v2")
    if not is_built(task, seed, root, "v2"):
        if not build_missing:
            raise DatasetNotFoundError(f"{task} (recipe v2, seed {seed}) not built at {folder}; "
                                       f"run `python -m experiments.datasets build {task} "
                                       f"--recipe v2`")
        _build_v2(task, seed, root, force=True, verbose=verbose, accept_mismatch=accept_mismatch,
                  **{k: build_kw.get(k, d) for k, d in (
                      ("transitions", 1_000_000), ("num_envs", None),
                      ("episode_length", envs.EPISODE_LENGTH), ("assets", None))})
    side = _sidecar_v2(task, seed, root)
    raw = minari_io.read_minari_arrays(folder)
    got = recipes.content_sha256(raw)
    if got != side["content_sha256"]:
        raise DatasetIntegrityError(f"sha256 mismatch for {folder} (expected "
                                    f"{side['content_sha256'][:16]}..., got {got[:16]}...); "
                                    f"rebuild with `python -m experiments.datasets build {task} "
                                    f"--recipe v2 --force`")
    env_name, kind = envs.parse_task(task)
    rec = side["recipe"]
    if kind != "random":
        beh = load_behaviour(env_name, build_kw.get("assets"), "v2")
        if rec["artefact_sha256"] != beh["sha256"]:
            raise DatasetIntegrityError(f"{folder} was generated from another behaviour "
                                        f"artefact than {beh['path']}; rebuild it with "
                                        f"`python -m experiments.datasets build {task} "
                                        f"--recipe v2 --force`")
    n = build_kw.get("transitions", 1_000_000)
    want = {"random": n, "medium": n, "expert": n, "medium-expert": 2 * n}.get(kind)
    ep_len = build_kw.get("episode_length", envs.EPISODE_LENGTH)
    if (want is not None and len(raw["rewards"]) != want) or rec["episode_length"] != ep_len:
        raise DatasetIntegrityError(f"{folder} holds {len(raw['rewards'])} transitions "
                                    f"(episode_length {rec['episode_length']}), not the {want} "
                                    f"requested; rebuild with --force or use another --data-dir")
    return raw


def recipe_check_now(task: str, seed: int = 0, root: str | None = None) -> str:
    """A built v2 set's content sha256 against the recipe as committed now: 'match',
    'mismatch' or 'unrecorded' (no digest for its platform and layout, or not the recipe's
    build: another size or behaviour artefact). The sidecar's ``recipe_check`` is the check
    made at build time, before any digest recorded since."""
    return _recipe_check(_sidecar_v2(task, seed, root), task, seed)


def _recipe_check(side: dict, task: str, seed: int) -> str:
    """``recipe_check_now`` of the set whose sidecar is ``side``."""
    rec, table = side["recipe"], recipes.load_recipe("v2")
    env_name, kind = envs.parse_task(task)
    beh = None if kind == "random" else {"sha256": rec["artefact_sha256"]}
    if not _is_recipe_build(table, env_name, kind, rec["transitions_requested"],
                            rec["episode_length"], beh):
        return "unrecorded"
    want = recipes.committed_sha256(table, task, seed, side["platform"], side["layout"])
    return ("unrecorded" if want is None
            else "match" if want == side["content_sha256"] else "mismatch")


def _provenance_v2(task, seed, root) -> dict:
    side = _sidecar_v2(task, seed, root)
    return {"sha256": side["content_sha256"], "recipe": dict(side["recipe"]),
            "built_on": side.get("built_on"), "build_seconds": side.get("seconds"),
            "platform": side.get("platform"), "layout": side.get("layout"),
            # the set against the recipe as committed now (what a run trained on it records),
            # and the build's own check
            "recipe_check": _recipe_check(side, task, seed),
            "recipe_check_at_build": side.get("recipe_check"), "host_cpu": side.get("host_cpu"),
            "resumed_from_env_steps": side.get("resumed_from_env_steps")}


def export_d4rl(task: str, out_path: str, seed: int = 0, root: str | None = None,
                recipe: str | None = None, **kw) -> str:
    """Write a generated task (either recipe) as a D4RL-schema hdf5 at ``out_path`` (readable
    by ``d4rl_io.load_d4rl`` and D4RL-style loaders); returns its sha256."""
    from qgdp_jax.data.d4rl_io import write_d4rl_hdf5
    raw = load_arrays(task, seed, root, recipe=recipe, build_missing=False, **kw)
    prov = provenance(task, seed, root, recipe)
    attrs = {k: v for k, v in prov["recipe"].items() if isinstance(v, (int, float, str))}
    with atomic_path(out_path) as tmp:
        write_d4rl_hdf5(tmp, raw, attrs=attrs)
        digest = sha256_file(tmp)
    return digest


def export_minari(task: str, seed: int = 0, root: str | None = None, **kw) -> str:
    """A v1 (brax-physics) task as a Minari dataset ``mjx-v1/ENV/KIND-v1`` under the cache's
    Minari root (spaces only: no Gymnasium env reproduces brax's models)."""
    from qgdp_jax.data import minari_io
    env_name, kind = envs.parse_task(task)
    raw = load_arrays(task, seed, root, recipe="v1", build_missing=False, **kw)
    sid = f"mjx-v1/{env_name}/{kind}{'' if seed == 0 else f'-seed{seed}'}-v1"
    return minari_io.write_minari(sid, raw, minari_root(root),
                                  description=f"{task} (recipe v1, brax MJX physics), seed {seed}")


def replay_vs_curve(task: str, seed: int = 0, root: str | None = None,
                    curve_path: str | None = None, assets: str | None = None) -> list[dict]:
    """How close a v2 medium-replay regeneration is to the training run it stands in for:
    per snapshot interval i (policy snapshot i between ``snap_steps[i]`` and ``[i+1]``, and
    the uniform warm-up before ``snap_steps[0]``), the mean return of the regenerated episodes
    that end in it against the training curve's mean return of the episodes that finished in
    it (``curve[i+1]['train_return']``). Episode end steps are per-stream step x num_envs,
    the streams running in lockstep as in training."""
    env_name, kind = envs.parse_task(task)
    if kind != "medium-replay":
        raise DataError(f"replay_vs_curve needs a medium-replay task, not {task!r}")
    side = _sidecar_v2(task, seed, root)
    raw = load_arrays(task, seed, root, recipe="v2", build_missing=False, assets=assets,
                      episode_length=side["recipe"]["episode_length"])
    beh = load_behaviour(env_name, assets, "v2")
    cpath = curve_path or artefact_path(env_name, assets, "v2").replace("_policies.npz",
                                                                         "_curve.json")
    if not os.path.exists(cpath):
        raise DataError(f"replay_vs_curve: no training curve at {cpath}")
    with open(cpath) as f:
        curve = json.load(f)["curve"]
    n = side["recipe"]["num_envs"]
    rows, start = side["stream_rows"], 0
    end_steps, rets = [], []
    for r in rows:   # each stream: a prefix of complete episodes
        sl = slice(start, start + r)
        term, tout = raw["terminals"][sl], raw["timeouts"][sl]
        ends = np.flatnonzero(term | tout)
        ret = episode_returns(raw["rewards"][sl], term | tout)
        end_steps += list((ends + 1) * n)
        rets += list(ret)
        start += r
    end_steps, rets = np.asarray(end_steps), np.asarray(rets)
    edges = [0] + [int(x) for x in beh["snap_steps"][: beh["medium_index"] + 1]]
    out = []
    for i in range(len(edges) - 1):
        m = (end_steps > edges[i]) & (end_steps <= edges[i + 1])
        c = curve[i] if i < len(curve) else {}
        out.append(dict(from_env_step=edges[i], to_env_step=edges[i + 1],
                        policy="uniform" if i == 0 else f"snapshot {i - 1}",
                        replay_episodes=int(m.sum()),
                        replay_return=float(rets[m].mean()) if m.any() else None,
                        train_episodes=c.get("train_episodes"),
                        train_return=c.get("train_return")))
    return out


def replay_totals(rows: list[dict], from_env_step: int = 0) -> dict:
    """``replay_vs_curve`` rows from ``from_env_step`` on, pooled: the episodes of each side
    and their mean return (each interval's mean weighted by its episode count; intervals
    without episodes count for none)."""
    out = {"from_env_step": int(from_env_step)}
    for side in ("replay", "train"):
        n = ret = 0.0
        for r in rows:
            k, m = r.get(f"{side}_episodes") or 0, r.get(f"{side}_return")
            if r["from_env_step"] >= from_env_step and k and m is not None and np.isfinite(m):
                n, ret = n + k, ret + k * m
        out[f"{side}_episodes"] = int(n)
        out[f"{side}_return"] = ret / n if n else None
    return out
