"""Loaders for real offline-RL data: D4RL hdf5 files and Minari datasets ->
``qgdp_jax.data.Dataset``.

Both return ``(Dataset, episode_ends)``: ``episode_ends`` (n,) bool marks the last transition of
every episode (true terminal or time-limit cut), as ``data.normalize_rewards(...,
"locomotion", episode_ends)`` needs for IQL's reward scale. Time-limit cuts (D4RL ``timeouts``,
Minari ``truncations``) are never turned into terminals.

D4RL hdf5 schema (d4rl ``get_dataset``): ``observations (N,S)``, ``actions (N,A)``,
``rewards (N,)``, ``terminals (N,)``, ``timeouts (N,)``, optionally ``next_observations (N,S)``.
Without ``next_observations`` they are rebuilt as ``observations[i+1]`` and the last transition
of each episode (no successor in the file) is dropped, as d4rl's ``qlearning_dataset`` does.
"""

from __future__ import annotations

import os

import numpy as np

from qgdp_jax.data import DataError, Dataset, make_dataset

D4RL_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/{name}.hdf5"


class DatasetNotFoundError(FileNotFoundError):
    """A dataset file/directory is missing; the message says where it is expected and how to
    get it."""


def d4rl_filename(task: str) -> str:
    """D4RL's own file name: ``hopper-medium-replay-v2`` -> ``hopper_medium_replay-v2.hdf5``."""
    import re
    base = task[:-5] if task.endswith(".hdf5") else task
    m = re.match(r"^(.*?)(-v\d+)?$", base)
    stem, ver = m.group(1), m.group(2) or "-v2"
    return stem.replace("-", "_") + ver + ".hdf5"


def d4rl_default_path(task: str) -> str:
    """Where ``load_d4rl(task)`` looks: ``$D4RL_DATASET_DIR`` (default ~/.d4rl/datasets)/FILE."""
    root = os.environ.get("D4RL_DATASET_DIR", os.path.expanduser("~/.d4rl/datasets"))
    return os.path.join(root, d4rl_filename(task))


def _d4rl_missing(path: str) -> DatasetNotFoundError:
    fname = os.path.basename(path)
    url = D4RL_URL.format(name=fname[:-5] if fname.endswith(".hdf5") else fname)
    return DatasetNotFoundError(
        f"D4RL dataset not found at {path}. On a machine with internet: `wget {url}`, then copy "
        f"{fname} to {os.path.dirname(path) or '.'} (or point D4RL_DATASET_DIR at its folder)")


def read_d4rl_hdf5(path: str) -> dict:
    """Raw arrays of a D4RL hdf5 file (the standard keys only, as numpy)."""
    import h5py
    if not os.path.exists(path):
        raise _d4rl_missing(path)
    out = {}
    try:
        with h5py.File(path, "r") as f:
            for k in ("observations", "actions", "rewards", "terminals", "timeouts",
                      "next_observations"):
                if k in f:
                    out[k] = np.asarray(f[k][()])
    except (OSError, KeyError, TypeError) as e:  # h5py's messages do not name the file
        raise DataError(f"{path}: cannot be read as an HDF5 file ({str(e).splitlines()[0]}); "
                        "expected a D4RL .hdf5 dataset") from None
    missing = [k for k in ("observations", "actions", "rewards", "terminals") if k not in out]
    if missing:
        raise DataError(f"{path}: not a D4RL dataset (missing {missing})")
    return out


def write_d4rl_hdf5(path: str, arrays: dict, attrs: dict | None = None) -> None:
    """Write arrays with the D4RL schema (float32 observations/actions/rewards, bool flags)."""
    import h5py
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            v = np.asarray(v)
            if k in ("terminals", "timeouts"):
                v = v.astype(bool)
            elif v.dtype.kind == "f":
                v = v.astype(np.float32)
            f.create_dataset(k, data=v, track_times=False)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v


def d4rl_transitions(raw: dict) -> tuple[dict, np.ndarray]:
    """D4RL arrays -> (transition arrays for ``make_dataset``, episode_ends)."""
    obs = np.asarray(raw["observations"], np.float32)
    n = obs.shape[0]
    term = np.asarray(raw["terminals"], bool).reshape(n)
    tout = (np.asarray(raw["timeouts"], bool).reshape(n) if "timeouts" in raw
            else np.zeros(n, bool))
    rew = np.asarray(raw["rewards"], np.float32).reshape(n)
    act = np.asarray(raw["actions"], np.float32)
    if "next_observations" in raw:
        nobs = np.asarray(raw["next_observations"], np.float32)
        ends = term | tout
        keep = np.ones(n, bool)
    else:
        # successor = next row, except at episode boundaries (no successor stored): drop those
        # that were cut by a timeout (or end the file); a true terminal keeps obs as a dummy
        # successor (it is never bootstrapped).
        nobs = np.concatenate([obs[1:], obs[-1:]], 0)
        keep = ~tout
        keep[-1] = bool(term[-1])
        nobs = np.where(term[:, None], obs, nobs)
        ends = term.copy()
        # the transition before a dropped timeout row ends its episode
        prev = np.flatnonzero(~keep) - 1
        ends[prev[prev >= 0]] = True
    arrays = dict(observations=obs[keep], actions=act[keep], rewards=rew[keep],
                  next_observations=nobs[keep], terminals=term[keep].astype(np.float32))
    ends = ends[keep]
    if ends.size:
        ends[-1] = True
    return arrays, ends


def load_d4rl(path_or_task: str, *, obs_dim: int | None = None,
              action_dim: int | None = None) -> tuple[Dataset, np.ndarray]:
    """Load a D4RL hdf5 file (a path, or a task name looked up by ``d4rl_default_path``)."""
    path = path_or_task
    if not (os.path.sep in path or path.endswith(".hdf5")):
        path = d4rl_default_path(path_or_task)
    if not os.path.exists(path):
        raise _d4rl_missing(path)
    raw = read_d4rl_hdf5(path)
    try:
        arrays, ends = d4rl_transitions(raw)
        return make_dataset(**arrays, obs_dim=obs_dim, action_dim=action_dim), ends
    except (ValueError, TypeError) as e:  # shapes or dtypes off D4RL's schema; DataError too
        raise DataError(f"{path}: {str(e).splitlines()[0]}") from None


# ----------------------------------------------------------------------------- Minari

def minari_transitions(dataset) -> tuple[dict, np.ndarray]:
    """A ``minari.MinariDataset`` (Box observations/actions) -> (transition arrays,
    episode_ends)."""
    obs, act, rew, nobs, term, ends = [], [], [], [], [], []
    for ep in dataset.iterate_episodes():
        o = np.asarray(ep.observations, np.float32)
        t = len(ep.actions)
        obs.append(o[:t])
        nobs.append(o[1:t + 1])
        act.append(np.asarray(ep.actions, np.float32).reshape(t, -1))
        rew.append(np.asarray(ep.rewards, np.float32).reshape(t))
        te = np.asarray(ep.terminations, bool).reshape(t)
        tr = np.asarray(ep.truncations, bool).reshape(t)
        term.append(te.astype(np.float32))
        e = te | tr
        e[-1] = True
        ends.append(e)
    if not obs:
        raise DataError("the Minari dataset has no episodes")
    arrays = dict(observations=np.concatenate(obs), actions=np.concatenate(act),
                  rewards=np.concatenate(rew), next_observations=np.concatenate(nobs),
                  terminals=np.concatenate(term))
    return arrays, np.concatenate(ends)


def minari_root() -> str:
    return os.environ.get("MINARI_DATASETS_PATH", os.path.expanduser("~/.minari/datasets"))


def load_minari(dataset_id: str, *, obs_dim: int | None = None,
                action_dim: int | None = None) -> tuple[Dataset, np.ndarray]:
    """``minari.load_dataset(dataset_id)`` (local only) -> (Dataset, episode_ends)."""
    import minari
    try:
        ds = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError:
        where = os.path.join(minari_root(), *dataset_id.split("/"))
        raise DatasetNotFoundError(
            f"Minari dataset {dataset_id!r} not found at {where}. On a machine with internet: "
            f"`minari download {dataset_id}` (it saves under ~/.minari/datasets, or "
            f"$MINARI_DATASETS_PATH), then copy that folder to {where} "
            f"(or set MINARI_DATASETS_PATH)") from None
    arrays, ends = minari_transitions(ds)
    return make_dataset(**arrays, obs_dim=obs_dim, action_dim=action_dim), ends
