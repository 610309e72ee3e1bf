"""Environments: the task registry (``registry``: ``TaskSpec``, ``get_task``), brax's MJX
locomotion tasks (``brax_tasks``: ``make_env``), the MJX port of Gymnasium v5 (``gym_mjx``) and
D4RL's AntMaze (``antmaze``: its tasks are registered on import)."""

from qgdp_jax.envs.brax_tasks import (ENVS, EPISODE_LENGTH, KINDS, TASKS, EnvError, EnvSpec,
                                      TimeLimit, env_spec, make_env, normalized_score,
                                      parse_task, reference_scores)
from qgdp_jax.envs.registry import (ALL_TASKS, BACKENDS, REFERENCES, TaskSpec, get_task,
                                    register_task)
from qgdp_jax.envs import antmaze  # noqa: E402  (registers the six AntMaze TaskSpecs)

__all__ = ["ALL_TASKS", "BACKENDS", "REFERENCES", "TaskSpec", "get_task", "register_task",
           "ENVS", "EPISODE_LENGTH", "KINDS", "TASKS", "EnvError", "EnvSpec", "TimeLimit",
           "env_spec", "make_env", "normalized_score", "parse_task", "reference_scores"]
