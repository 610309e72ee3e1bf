"""Device-resident offline datasets: validation, IQL reward conventions, in-scan batch sampling."""

from __future__ import annotations

import numpy as np
import jax
import jax.numpy as jnp
from flax import struct

FIELDS = ("observations", "actions", "rewards", "next_observations", "terminals")


class DataError(ValueError):
    """The dataset is malformed (NaN/inf, mismatched lengths, wrong dims)."""


@struct.dataclass
class Dataset:
    """Transitions as arrays with a shared leading axis of length n.

    observations (n, S) f32, actions (n, A) f32, rewards (n,) f32, next_observations (n, S) f32,
    terminals (n,) f32 in {0, 1}: 1 only on true termination (a time-limit cut is not terminal).
    """

    observations: jax.Array
    actions: jax.Array
    rewards: jax.Array
    next_observations: jax.Array
    terminals: jax.Array

    @property
    def size(self) -> int:
        return int(self.observations.shape[0])

    @property
    def obs_dim(self) -> int:
        return int(self.observations.shape[-1])

    @property
    def action_dim(self) -> int:
        return int(self.actions.shape[-1])


def make_dataset(observations, actions, rewards, next_observations, terminals,
                 *, obs_dim: int | None = None, action_dim: int | None = None) -> Dataset:
    """Validate numpy-like arrays and return a float32 ``Dataset`` on the default device.

    Raises ``DataError`` with a one-line message on NaN/inf, mismatched lengths, wrong ranks
    or dims (when ``obs_dim``/``action_dim`` are given), or terminals outside {0, 1}.
    """
    arrays = dict(observations=observations, actions=actions, rewards=rewards,
                  next_observations=next_observations, terminals=terminals)
    arrays = {k: np.asarray(v, dtype=np.float32) for k, v in arrays.items()}
    validate_arrays(arrays, obs_dim=obs_dim, action_dim=action_dim)
    return Dataset(**{k: jnp.asarray(v) for k, v in arrays.items()})


def validate_arrays(arrays: dict, *, obs_dim: int | None = None,
                    action_dim: int | None = None) -> None:
    missing = [k for k in FIELDS if k not in arrays]
    if missing:
        raise DataError(f"dataset is missing fields {missing}")
    ranks = {"observations": 2, "actions": 2, "rewards": 1, "next_observations": 2, "terminals": 1}
    for k, r in ranks.items():
        if np.ndim(arrays[k]) != r:
            raise DataError(f"{k} must have rank {r}, got shape {np.shape(arrays[k])}")
    n = arrays["observations"].shape[0]
    lengths = {k: np.shape(v)[0] for k, v in arrays.items()}
    if any(v != n for v in lengths.values()):
        raise DataError(f"fields have mismatched lengths {lengths}")
    if n == 0:
        raise DataError("dataset is empty")
    if arrays["observations"].shape[1] != arrays["next_observations"].shape[1]:
        raise DataError(
            f"observations dim {arrays['observations'].shape[1]} != next_observations dim "
            f"{arrays['next_observations'].shape[1]}")
    if obs_dim is not None and arrays["observations"].shape[1] != obs_dim:
        raise DataError(f"observation dim {arrays['observations'].shape[1]} != expected {obs_dim}")
    if action_dim is not None and arrays["actions"].shape[1] != action_dim:
        raise DataError(f"action dim {arrays['actions'].shape[1]} != expected {action_dim}")
    for k in FIELDS:
        bad = ~np.isfinite(arrays[k])
        if bad.any():
            raise DataError(f"{k} contains {int(bad.sum())} NaN/inf values (first at index "
                            f"{int(np.argwhere(bad)[0][0])})")
    t = arrays["terminals"]
    if not np.all((t == 0) | (t == 1)):
        raise DataError("terminals must be 0 or 1")


def episode_returns(rewards: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """Sum rewards per episode. episode_ends (n,) bool marks the last transition of each episode
    (terminal or timeout); a trailing unfinished episode counts as one."""
    rewards = np.asarray(rewards, np.float64)
    ends = np.asarray(episode_ends, bool).copy()
    ends[-1] = True
    ids = np.concatenate([[0], np.cumsum(ends)[:-1]])
    return np.bincount(ids, weights=rewards)


def locomotion_reward_scale(rewards: np.ndarray, episode_ends: np.ndarray) -> float:
    """IQL's locomotion convention: r <- r * 1000 / (max episode return - min episode return)."""
    ret = episode_returns(rewards, episode_ends)
    spread = float(ret.max() - ret.min())
    if spread <= 0:
        raise DataError("all episodes have the same return; the IQL reward scale is undefined")
    return 1000.0 / spread


def normalize_rewards(ds: Dataset, convention: str, episode_ends=None) -> Dataset:
    """Apply IQL's reward convention: ``"locomotion"`` (needs ``episode_ends``), ``"antmaze"``
    (r - 1) or ``"none"``."""
    if convention == "none":
        return ds
    if convention == "antmaze":
        return ds.replace(rewards=ds.rewards - 1.0)
    if convention == "locomotion":
        if episode_ends is None:
            raise DataError("the locomotion reward convention needs episode_ends")
        scale = locomotion_reward_scale(np.asarray(ds.rewards), episode_ends)
        return ds.replace(rewards=ds.rewards * scale)
    raise DataError(f"unknown reward convention {convention!r} (locomotion|antmaze|none)")


def sample_indices(key: jax.Array, n: int, batch_size: int) -> jax.Array:
    """Uniform indices with replacement, (batch_size,) int32; usable inside lax.scan."""
    return jax.random.randint(key, (batch_size,), 0, n)


def take(tree, idx: jax.Array):
    """Gather rows ``idx`` of every leaf (leading axis) of a dataset-like pytree."""
    return jax.tree.map(lambda x: jnp.take(x, idx, axis=0), tree)


def sample_batch(key: jax.Array, ds: Dataset, batch_size: int) -> Dataset:
    """A uniformly sampled batch (with replacement) as a ``Dataset`` of ``batch_size`` rows."""
    return take(ds, sample_indices(key, ds.observations.shape[0], batch_size))
