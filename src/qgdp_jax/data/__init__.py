"""Offline data: the ``Dataset`` pytree (``dataset``), D4RL/Minari file I/O (``d4rl_io``), the
generated MJX-D4RL datasets (``generated``) and their behaviour SAC (``behaviour_sac``)."""

from qgdp_jax.data.dataset import (FIELDS, DataError, Dataset, episode_returns,
                                   locomotion_reward_scale, make_dataset, normalize_rewards,
                                   sample_batch, sample_indices, take, validate_arrays)

__all__ = ["FIELDS", "DataError", "Dataset", "episode_returns", "locomotion_reward_scale",
           "make_dataset", "normalize_rewards", "sample_batch", "sample_indices", "take",
           "validate_arrays"]
