"""Environments: brax's MJX locomotion tasks (``brax_tasks``) and the MJX port of Gymnasium v5
(``gym_mjx``). ``from qgdp_jax.envs import make_env, parse_task, ...`` reads ``brax_tasks``."""

from qgdp_jax.envs.brax_tasks import (ENVS, EPISODE_LENGTH, KINDS, TASKS, EnvError, EnvSpec,
                                      TimeLimit, env_spec, make_env, normalized_score,
                                      parse_task, reference_scores)

__all__ = ["ENVS", "EPISODE_LENGTH", "KINDS", "TASKS", "EnvError", "EnvSpec", "TimeLimit",
           "env_spec", "make_env", "normalized_score", "parse_task", "reference_scores"]
