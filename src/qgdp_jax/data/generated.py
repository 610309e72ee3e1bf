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
from qgdp_jax.data import DataError, Dataset, episode_returns, make_dataset
from qgdp_jax.util.files import atomic_open, atomic_path

GENERATOR_VERSION = 1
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


def dataset_path(task: str, seed: int = 0, root: str | None = None) -> str:
    spec = envs.get_task(task)
    return os.path.join(data_dir(root), f"{spec.name}-seed{seed}.hdf5")


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------------- artefacts

def artefact_path(env_name: str, assets: str | None = None) -> str:
    if assets is not None:
        return os.path.join(assets, f"{env_name}_policies.npz")
    return str(resources.files("qgdp_jax").joinpath(f"assets/behaviour/{env_name}_policies.npz"))


def load_behaviour(env_name: str, assets: str | None = None) -> dict:
    """The committed SAC snapshots of ``env_name``: params per snapshot plus metadata."""
    path = artefact_path(env_name, assets)
    if not os.path.exists(path):
        raise DataError(f"no behaviour artefact for {env_name!r} at {path} "
                        f"(train one with `python -m experiments.behaviour {env_name}`)")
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

@functools.lru_cache(maxsize=None)
def _rollout_fn(env_name: str, episode_length: int, num_envs: int, hidden: tuple):
    """jit(chunk): (params, use_policy, state, key) -> (state, transitions (CHUNK, N, ...))."""
    import jax
    import jax.numpy as jnp
    from qgdp_jax.data import behaviour_sac as sac

    env = envs.make_env(env_name, episode_length)
    spec = envs.env_spec(env_name)
    actor = sac.Actor(spec.action_dim, hidden)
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
        s3 = jax.tree.map(lambda f, x: jnp.where(done.reshape(done.shape + (1,) * (x.ndim - 1)),
                                                 f, x), fresh, s2)
        return (params, use_policy, s3), tr

    @jax.jit
    def chunk(params, use_policy, state, key):
        (_, _, state), tr = jax.lax.scan(step, (params, use_policy, state),
                                         jax.random.split(key, CHUNK))
        return state, tr

    @jax.jit
    def reset(key):
        return v_reset(jax.random.split(key, num_envs))

    return reset, chunk


def rollout_segments(env_name: str, segments, num_envs: int, key, hidden=(256, 256),
                     episode_length: int = envs.EPISODE_LENGTH, progress=None) -> dict:
    """Roll ``num_envs`` parallel envs through ``segments`` = [(params or None, steps_per_env)],
    episodes continuing across segments; returns env-major flat arrays with the last
    transition of every stream flagged as a timeout (unless terminal)."""
    import jax
    import jax.numpy as jnp
    from qgdp_jax.data import behaviour_sac as sac

    reset, chunk = _rollout_fn(env_name, episode_length, num_envs, tuple(hidden))
    spec = envs.env_spec(env_name)
    dummy = jax.tree.map(jnp.zeros_like, sac.Actor(spec.action_dim, tuple(hidden)).init(
        jax.random.PRNGKey(0), jnp.zeros((1, spec.obs_dim))))
    key, k0 = jax.random.split(key)
    state = reset(k0)
    parts = []
    total = sum(t for _, t in segments)
    done_steps = 0
    for params, steps in segments:
        if steps % CHUNK:
            raise DataError(f"segment length {steps} is not a multiple of {CHUNK}")
        use = jnp.asarray(params is not None)
        p = dummy if params is None else params
        for _ in range(steps // CHUNK):
            key, k = jax.random.split(key)
            state, tr = chunk(p, use, state, k)
            parts.append(jax.device_get(tr))
            done_steps += CHUNK
            if progress:
                progress(done_steps, total)
    out = {}
    for name in parts[0]:
        x = np.concatenate([p[name] for p in parts], 0)  # (T, N, ...)
        x = np.swapaxes(x, 0, 1)  # env-major
        out[name] = x.reshape((-1,) + x.shape[2:])
    t = total
    last = np.arange(num_envs) * t + t - 1
    out["timeouts"][last] = np.where(out["terminals"][last] > 0, 0.0, 1.0)
    out["terminals"] = out["terminals"] > 0
    out["timeouts"] = out["timeouts"] > 0
    return out


# ----------------------------------------------------------------------------- build / load

def _plan(env_name: str, kind: str, beh: dict | None, transitions: int, num_envs: int):
    """[(snapshot index or None, steps_per_env)] and the number of parallel envs."""
    if kind == "random":
        return [(None, transitions // num_envs)], num_envs
    if kind in ("medium", "expert"):
        idx = beh["medium_index"] if kind == "medium" else beh["expert_index"]
        return [(idx, transitions // num_envs)], num_envs
    if kind == "medium-replay":
        n, steps, med = beh["num_envs"], beh["snap_steps"], beh["medium_index"]
        segs = [(None, int(steps[0]) // n)]
        segs += [(i, int(steps[i + 1] - steps[i]) // n) for i in range(med)]
        return [s for s in segs if s[1] > 0], n
    raise DataError(f"no generation plan for kind {kind!r}")


def build(task: str, seed: int = 0, root: str | None = None, *, force: bool = False,
          transitions: int = 1_000_000, num_envs: int | None = None,
          episode_length: int = envs.EPISODE_LENGTH, assets: str | None = None,
          verbose: bool = False) -> str:
    """Generate ``task`` into the cache (unless present) and return its path."""
    import jax

    spec = envs.get_task(task)
    env_name, kind = spec.env, spec.kind
    path = dataset_path(spec, seed, root)
    if os.path.exists(path) and os.path.exists(path + ".sha256") and not force:
        return path
    if kind == "medium-expert":
        t0 = time.time()  # its parts' builds, where this call makes them, count as its own
        parts = [load_arrays(f"{env_name}-{k}", seed, root, transitions=transitions,
                             num_envs=num_envs, episode_length=episode_length, assets=assets,
                             verbose=verbose) for k in ("medium", "expert")]
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        beh = load_behaviour(env_name, assets)
        _write(path, arrays, dict(task=str(task), seed=seed, artefact_sha256=beh["sha256"],
                                  episode_length=episode_length,
                                  generator_version=GENERATOR_VERSION,
                                  seconds=round(time.time() - t0, 2),
                                  device=str(jax.devices()[0])))
        return path
    num_envs = default_num_envs() if num_envs is None else num_envs
    if transitions % num_envs:
        raise DataError(f"transitions {transitions} must be a multiple of num_envs {num_envs}")
    beh = None if kind == "random" else load_behaviour(env_name, assets)
    plan, n = _plan(env_name, kind, beh, transitions, num_envs)
    hidden = beh["hidden"] if beh else (256, 256)
    segments = [(None if i is None else snapshot_params(beh, i), t) for i, t in plan]
    key = jax.random.fold_in(jax.random.PRNGKey(seed), envs.TASKS.index(spec.name))
    t0 = time.time()

    def progress(done, total):
        if verbose and (done % (10 * CHUNK) == 0 or done == total):
            print(f"{task}: {done * n}/{total * n} transitions, {time.time() - t0:.0f}s",
                  flush=True)

    arrays = rollout_segments(env_name, segments, n, key, hidden, episode_length, progress)
    _write(path, arrays, dict(task=str(task), seed=seed, num_envs=n,
                              artefact_sha256=beh["sha256"] if beh else "",
                              episode_length=episode_length, generator_version=GENERATOR_VERSION,
                              seconds=round(time.time() - t0, 2), device=str(jax.devices()[0])))
    return path


_VOLATILE = ("seconds", "device")  # kept out of the hdf5 so its bytes (and sha256) are reproducible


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
    """Check ``path`` against its ``.sha256``; returns the digest or raises DatasetIntegrityError."""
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
                verbose: bool = False, **build_kw) -> dict:
    """Raw D4RL-schema arrays of a generated task (built on first use), sha256-checked."""
    from qgdp_jax.data.d4rl_io import DatasetNotFoundError, read_d4rl_hdf5
    spec = envs.get_task(task)
    path = dataset_path(spec, seed, root)
    if not os.path.exists(path):
        if not build_missing:
            raise DatasetNotFoundError(f"{task} (seed {seed}) not built at {path}; run "
                                       f"`python -m experiments.datasets build {task}`")
        build(task, seed, root, verbose=verbose, **build_kw)
    verify(path)
    import h5py
    env_name, kind = spec.env, spec.kind
    with h5py.File(path, "r") as f:
        stored = str(f.attrs.get("artefact_sha256", ""))
        rows = int(f["rewards"].shape[0])
        ep_len = int(f.attrs.get("episode_length", -1))
    beh = None if kind == "random" else load_behaviour(env_name, build_kw.get("assets"))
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
    return from_arrays(task, load_arrays(task, seed, root, **kw))


def from_arrays(task: str, raw: dict) -> tuple[Dataset, np.ndarray]:
    """``(Dataset, episode_ends)`` of raw D4RL-schema arrays of ``task`` (``load_arrays``)."""
    from qgdp_jax.data.d4rl_io import d4rl_transitions
    arrays, ends = d4rl_transitions(raw)
    spec = envs.get_task(task)
    return make_dataset(**arrays, obs_dim=spec.obs_dim, action_dim=spec.action_dim), ends


def stats(task: str, raw: dict, episode_length: int = envs.EPISODE_LENGTH) -> dict:
    """transitions, episodes, return statistics and normalized behaviour score of raw arrays.

    ``episodes``/``*_return`` count every episode, including the unfinished one that ends each
    parallel stream; ``complete_*`` only episodes that terminated or ran the full
    ``episode_length``; the normalized score uses the complete ones."""
    spec = envs.get_task(task)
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
    try:
        out["normalized_score"] = float(spec.normalized_score(cret.mean()))
    except envs.EnvError:
        out["normalized_score"] = None
    return out


def provenance(task: str, seed: int = 0, root: str | None = None) -> dict:
    """Which file a generated task is: its sha256 (from the sidecar that ``load_arrays`` has
    checked; not re-hashed), its recipe (the hdf5 attributes: task, seed, stream layout,
    artefact sha256, generator version) and the device and seconds of its build. A CPU build and
    a GPU build of one task differ (1M sets: 100 vs 1000 streams, another recipe; medium-replay:
    the same recipe, but float rounding in the physics), so results name the file they used."""
    import h5py
    path = dataset_path(task, seed, root)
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
    out = stats(task, load_arrays(task, seed, root, **kw),
                kw.get("episode_length", envs.EPISODE_LENGTH))
    prov = provenance(task, seed, root)  # load_arrays has checked the sha256: not hashed again
    out.update(seed=seed, path=dataset_path(task, seed, root), sha256=prov["sha256"])
    if "built_on" in prov:
        out.update(build_seconds=prov["build_seconds"], device=prov["built_on"])
    return out


def info_json(task: str, **kw) -> str:
    return json.dumps(info(task, **kw), indent=1)
