"""Generated datasets as Minari datasets (one HDF5 group per episode), and back.

``write_minari(dataset_id, arrays, root, ...)`` turns D4RL-schema arrays (env-major, episodes
contiguous, ``next_observations[i] == observations[i+1]`` inside an episode, an episode ends
where ``terminals | timeouts``) into ``minari.data_collector.EpisodeBuffer``\\ s and writes them
with Minari's own ``minari.create_dataset_from_buffers``, so ``minari.load_dataset(dataset_id)``
reads the result with ``MINARI_DATASETS_PATH=root``. Each episode stores ``T + 1``
observations (the last is the final ``next_observations``), ``T`` actions, rewards,
terminations (``terminals``) and truncations (``timeouts``); D4RL's ``timeouts`` convention
(a cut that is not a termination) maps to Minari's ``truncations``.

The dataset folder is written under a staging root next to ``root`` and renamed into place,
so a failed write leaves no half dataset behind. ``read_minari_arrays`` reads a dataset
folder back into D4RL-schema arrays (through h5py, episode by episode in id order; the same
bytes ``minari.load_dataset(...).iterate_episodes()`` yields, checked in the tests).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import tempfile

import numpy as np

from qgdp_jax.data import DataError

_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def episode_slices(terminals, timeouts) -> list[tuple[int, int]]:
    """[(start, stop)] of the episodes of flat arrays (the last one ends the arrays)."""
    ends = np.asarray(terminals, bool) | np.asarray(timeouts, bool)
    last = np.flatnonzero(ends)
    if len(ends) and (not len(last) or last[-1] != len(ends) - 1):
        last = np.r_[last, len(ends) - 1]
    starts = np.r_[0, last[:-1] + 1]
    return [(int(a), int(b) + 1) for a, b in zip(starts, last)]


def episode_buffers(arrays: dict):
    """EpisodeBuffers (Minari's writer input) of D4RL-schema arrays, one per episode."""
    from minari.data_collector import EpisodeBuffer
    obs = np.asarray(arrays["observations"], np.float32)
    nobs = np.asarray(arrays["next_observations"], np.float32)
    act = np.asarray(arrays["actions"], np.float32)
    rew = np.asarray(arrays["rewards"], np.float32)
    term = np.asarray(arrays["terminals"], bool)
    tout = np.asarray(arrays["timeouts"], bool)
    for i, (a, b) in enumerate(episode_slices(term, tout)):
        if not np.array_equal(obs[a + 1:b], nobs[a:b - 1]):
            raise DataError(f"episode {i} (rows {a}..{b - 1}) is not contiguous: "
                            f"next_observations[t] != observations[t+1]")
        yield EpisodeBuffer(id=i, observations=np.concatenate([obs[a:b], nobs[b - 1:b]]),
                            actions=act[a:b], rewards=rew[a:b], terminations=term[a:b],
                            truncations=tout[a:b] | (~term[a:b] & (np.arange(a, b) == b - 1)),
                            infos={})


@contextlib.contextmanager
def _minari_root(root: str):
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = root
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def dataset_dir(dataset_id: str, root: str) -> str:
    return os.path.join(root, *dataset_id.split("/"))


def write_minari(dataset_id: str, arrays: dict, root: str, *, env_id: str | None = None,
                 max_episode_steps: int = 1000, description: str = "",
                 ref_min_score: float | None = None, ref_max_score: float | None = None,
                 algorithm_name: str = "qgdp_jax", code_permalink: str | None = None,
                 requirements: list | None = None) -> str:
    """Write ``arrays`` as the Minari dataset ``dataset_id`` under ``root``; returns its folder.

    ``env_id`` (a Gymnasium id such as ``"Hopper-v5"``) is recorded as the dataset's env spec,
    so ``dataset.recover_environment()`` gives the simulator it stands in for; without it only
    the spaces are recorded (brax-physics v1 sets, which no Gymnasium env reproduces).
    An existing folder of that id is replaced only once the new one is complete."""
    import warnings

    import gymnasium as gym
    import minari

    obs_dim = int(np.shape(arrays["observations"])[1])
    act_dim = int(np.shape(arrays["actions"])[1])
    final = dataset_dir(dataset_id, root)
    os.makedirs(root, exist_ok=True)
    stage = tempfile.mkdtemp(prefix=".staging-", dir=root)
    kw = dict(algorithm_name=algorithm_name, description=description or dataset_id,
              code_permalink=code_permalink, requirements=requirements,
              observation_space=gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
              action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32))
    # The env spec and reference scores are added to the metadata afterwards: passing the
    # spec to create_dataset_from_buffers would gym.make the env, which imports Gymnasium's
    # renderer (glfw, imageio), absent on headless GPU machines.
    extra = {}
    if env_id is not None:
        spec = dataclasses.replace(gym.spec(env_id), max_episode_steps=max_episode_steps)
        extra.update(env_spec=spec.to_json(), eval_env_spec=spec.to_json())
        if ref_min_score is not None and ref_max_score is not None:
            extra.update(ref_min_score=float(ref_min_score), ref_max_score=float(ref_max_score))
    try:
        with _minari_root(stage), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)   # env_spec/eval_env None notices
            ds = minari.create_dataset_from_buffers(dataset_id, list(episode_buffers(arrays)),
                                                    **kw)
            if extra:
                ds.storage.update_metadata(extra)
        if os.path.exists(final):
            old = final + ".old"
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
            os.makedirs(os.path.dirname(final), exist_ok=True)
            os.replace(dataset_dir(dataset_id, stage), final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.makedirs(os.path.dirname(final), exist_ok=True)
            os.replace(dataset_dir(dataset_id, stage), final)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return final


def data_file(folder: str) -> str:
    return os.path.join(folder, "data", "main_data.hdf5")


def read_minari_arrays(folder: str) -> dict:
    """D4RL-schema arrays of a Minari dataset folder with Box observations/actions."""
    import h5py
    path = data_file(folder)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no Minari dataset at {folder} (missing data/main_data.hdf5)")
    parts = {k: [] for k in _KEYS}
    with h5py.File(path, "r") as f:
        n = len(f.keys())
        for i in range(n):
            g = f[f"episode_{i}"]
            o = np.asarray(g["observations"][()], np.float32)
            t = int(g["rewards"].shape[0])
            parts["observations"].append(o[:t])
            parts["next_observations"].append(o[1:t + 1])
            parts["actions"].append(np.asarray(g["actions"][()], np.float32).reshape(t, -1))
            parts["rewards"].append(np.asarray(g["rewards"][()], np.float32).reshape(t))
            parts["terminals"].append(np.asarray(g["terminations"][()], bool).reshape(t))
            parts["timeouts"].append(np.asarray(g["truncations"][()], bool).reshape(t))
    if not parts["rewards"]:
        raise DataError(f"the Minari dataset at {folder} has no episodes")
    return {k: np.concatenate(v) for k, v in parts.items()}
