"""MJX locomotion tasks with D4RL episode semantics, task names and normalized scores.

``make_env`` returns a brax ``Env`` (``reset(rng) -> State``, ``step(state, action) -> State``)
on brax's MJX backend, wrapped in ``TimeLimit``: an episode ends after ``episode_length`` steps
(1000, as in D4RL) or on true termination (hopper/walker2d falling; halfcheetah never
terminates). ``state.done`` is 1 at either; ``state.info['truncation']`` is 1 only for a
time-limit cut that is not also a true termination, ``state.info['terminal']`` only for a true
termination. Datasets store ``terminals = info['terminal']`` and ``timeouts = info['truncation']``.
Nothing resets automatically: after ``done`` call ``reset`` again (or select per env with
``jnp.where``).

Brax's MJX models are not Gymnasium's MuJoCo models (different solver settings, contact
parameters, frame skip and in places geometry), so absolute returns here are NOT comparable with
D4RL's. Scores are normalized against random/expert references measured in these same MJX envs
(``assets/reference_scores.json``); ``reference="d4rl"`` uses D4RL's own constants, for use with
real D4RL data only.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from qgdp_jax.envs.registry import (ENVS, EPISODE_LENGTH, KINDS, TASKS, EnvError, check_env,
                                    env_dims, env_references, get_task)

# brax registry names (brax calls halfcheetah "halfcheetah" too).
_BRAX_NAMES = {"hopper": "hopper", "walker2d": "walker2d", "halfcheetah": "halfcheetah",
               "ant": "ant"}


class EnvSpec(NamedTuple):
    obs_dim: int
    action_dim: int


def parse_task(task: str) -> tuple[str, str]:
    """``"walker2d-medium-replay"`` -> ``("walker2d", "medium-replay")``: ``get_task``'s env and
    kind. A trailing D4RL version (``-v2``) is accepted and dropped. Raises ``EnvError``."""
    spec = get_task(task)
    return spec.env, spec.kind


def env_spec(name: str) -> EnvSpec:
    """Observation and action dims of ``name`` without building the env."""
    return EnvSpec(*env_dims(name, "brax"))


class TimeLimit:
    """D4RL episode semantics over a brax env: ``done`` at ``episode_length`` steps or on true
    termination; ``info['truncation']`` marks time-limit cuts, ``info['terminal']`` true ones."""

    def __init__(self, env, episode_length: int = EPISODE_LENGTH):
        if episode_length < 1:
            raise EnvError(f"episode_length must be >= 1, got {episode_length}")
        self.env = env
        self.episode_length = int(episode_length)

    def __getattr__(self, name):  # observation_size, action_size, dt, sys, backend, ...
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return getattr(self.env, "unwrapped", self.env)

    def reset(self, rng):
        import jax.numpy as jnp
        state = self.env.reset(rng)
        for k in ("steps", "truncation", "terminal"):
            state.info[k] = jnp.zeros(rng.shape[:-1])
        return state

    def step(self, state, action):
        import jax.numpy as jnp
        steps = state.info["steps"]
        state = self.env.step(state, action)
        steps = steps + 1
        terminal = state.done
        cut = (steps >= self.episode_length).astype(terminal.dtype)
        state.info["steps"] = steps
        state.info["terminal"] = terminal
        state.info["truncation"] = cut * (1.0 - terminal)
        return state.replace(done=jnp.maximum(terminal, cut))


@functools.lru_cache(maxsize=None)
def _base_env(name: str, backend: str):
    from brax import envs as brax_envs
    return brax_envs.get_environment(_BRAX_NAMES[name], backend=backend)


def make_env(name: str, episode_length: int = EPISODE_LENGTH, backend: str = "mjx") -> TimeLimit:
    """A brax MJX locomotion env with D4RL's episode semantics (see the module docstring)."""
    return TimeLimit(_base_env(check_env(name), backend), episode_length)


# ----------------------------------------------------------------------------- reference scores

def reference_scores(env_name: str, reference: str = "mjx") -> tuple[float, float]:
    """(random, expert) mean episode returns used for normalization (``TaskSpec.reference_scores``;
    references are per env, so any of its tasks holds them).

    ``reference="mjx"``: measured in these MJX envs (committed JSON); ``"mjx_v2"``: measured
    in ``gym_mjx`` for the v2 datasets. ``"d4rl"``: D4RL's
    REF_MIN_SCORE/REF_MAX_SCORE (for real D4RL data)."""
    if reference == "mjx_v2":  # experiments.behaviour writes these after import: read afresh
        for ref, lo, hi in env_references(check_env(env_name)):
            if ref == reference:
                return lo, hi
        raise EnvError(f"no mjx_v2 reference scores for {env_name!r} yet in "
                       f"qgdp_jax/assets/reference_scores.json")
    return get_task(f"{check_env(env_name)}-random").reference_scores(reference)


def normalized_score(env_name: str, returns, reference: str = "mjx"):
    """100 * (R - random) / (expert - random); float for a scalar, ndarray otherwise."""
    if reference == "mjx_v2":
        lo, hi = reference_scores(env_name, reference)
        out = 100.0 * (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)
        return float(out) if out.ndim == 0 else out
    return get_task(f"{check_env(env_name)}-random").normalized_score(returns, reference)
