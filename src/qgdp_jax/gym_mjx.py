"""Gymnasium v5 MuJoCo locomotion tasks, ported to MJX (pure JAX, jit/vmap-able).

``make_gym_env(name)`` for ``name`` in hopper, walker2d, halfcheetah, ant builds the env from the
XML file Gymnasium ships (``gymnasium/envs/mujoco/assets``), with Gymnasium v5's defaults:
frame skip (4, 4, 5, 5), the XML's own integrator/timestep/solver, reward terms and weights,
healthy ranges and termination, observation layout (current x, or x/y for ant, excluded;
hopper/walker2d clip qvel to [-10, 10]; ant appends ``cfrc_ext[1:]`` clipped to [-1, 1]),
reset noise (uniform qpos, uniform qvel for hopper/walker2d, normal qvel for
halfcheetah/ant), and the forward velocity from the position before/after the frame-skip
steps over ``dt = timestep * frame_skip`` (ant: torso ``xpos`` like Gymnasium, which is the
kinematics of the last substep's start, exactly as MuJoCo leaves it after ``mj_step``). Actions
are written to ``ctrl`` unclipped; MuJoCo/MJX clamp them to ``ctrlrange`` (all four XMLs are
``ctrllimited``), and the control cost uses the unclipped action, as in Gymnasium.
After the substeps ``mjx.rne_postconstraint`` fills ``cfrc_ext`` like Gymnasium's
``mj_rnePostConstraint``.

API (same as ``qgdp_jax.envs.make_env``): ``reset(rng) -> State`` and
``step(state, action) -> State`` (``brax.envs.base.State``), pure. ``state.done`` is 1 on true
termination (unhealthy) or at ``episode_length`` steps; ``info['truncation']`` is 1 for a
time-limit cut that is not also a true termination (brax/D4RL ``timeouts`` convention),
``info['terminal']`` for a true termination, ``info['steps']`` counts steps. Nothing resets
automatically. Use this backend for policies trained on Minari/D4RL (Gymnasium/MuJoCo) data;
``qgdp_jax.envs`` (brax's own MJX models) for brax-generated datasets.

Parity with ``gymnasium.make("<Env>-v5")`` is tested in ``tests/test_gym_mjx.py``; the
measured tolerances and deviations are in ``docs/gym_mjx.md``.
"""

from __future__ import annotations

import functools
import os
from typing import Any

import numpy as np

GYM_ENVS = ("hopper", "walker2d", "halfcheetah", "ant")
EPISODE_LENGTH = 1000

# Gymnasium v5 defaults (gymnasium/envs/mujoco/*_v5.py, gymnasium 1.x).
_DEFAULTS: dict[str, dict[str, Any]] = {
    "hopper": dict(
        xml_file="hopper.xml", frame_skip=4, forward_reward_weight=1.0, ctrl_cost_weight=1e-3,
        healthy_reward=1.0, terminate_when_unhealthy=True,
        healthy_state_range=(-100.0, 100.0), healthy_z_range=(0.7, float("inf")),
        healthy_angle_range=(-0.2, 0.2), reset_noise_scale=5e-3, qvel_noise="uniform",
        exclude=1, clip_qvel=10.0),
    "walker2d": dict(
        xml_file="walker2d_v5.xml", frame_skip=4, forward_reward_weight=1.0,
        ctrl_cost_weight=1e-3, healthy_reward=1.0, terminate_when_unhealthy=True,
        healthy_z_range=(0.8, 2.0), healthy_angle_range=(-1.0, 1.0), reset_noise_scale=5e-3,
        qvel_noise="uniform", exclude=1, clip_qvel=10.0),
    "halfcheetah": dict(
        xml_file="half_cheetah.xml", frame_skip=5, forward_reward_weight=1.0,
        ctrl_cost_weight=0.1, reset_noise_scale=0.1, qvel_noise="normal", exclude=1,
        clip_qvel=None),
    "ant": dict(
        xml_file="ant.xml", frame_skip=5, forward_reward_weight=1.0, ctrl_cost_weight=0.5,
        contact_cost_weight=5e-4, healthy_reward=1.0, main_body=1,
        terminate_when_unhealthy=True, healthy_z_range=(0.2, 1.0),
        contact_force_range=(-1.0, 1.0), reset_noise_scale=0.1, qvel_noise="normal",
        exclude=2, clip_qvel=None, include_cfrc_ext_in_observation=True),
}

_GYM_IDS = {"hopper": "Hopper-v5", "walker2d": "Walker2d-v5",
            "halfcheetah": "HalfCheetah-v5", "ant": "Ant-v5"}


class GymMJXError(ValueError):
    """Unknown environment name or bad argument (one-line message)."""


def gym_id(name: str) -> str:
    """Gymnasium id of ``name`` (``"hopper"`` -> ``"Hopper-v5"``)."""
    return _GYM_IDS[_check(name)]


def _check(name: str) -> str:
    if name not in GYM_ENVS:
        raise GymMJXError(f"unknown environment {name!r}; known: {', '.join(GYM_ENVS)}")
    return name


def xml_path(name: str) -> str:
    """Path of the XML file that gymnasium ships for ``name`` (v5)."""
    import gymnasium
    return os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets",
                        _DEFAULTS[_check(name)]["xml_file"])


@functools.lru_cache(maxsize=None)
def _mj_model(name: str):
    import mujoco
    return mujoco.MjModel.from_xml_path(xml_path(name))


class GymMJXEnv:
    """One Gymnasium v5 locomotion task in MJX; see the module docstring."""

    def __init__(self, name: str, episode_length: int = EPISODE_LENGTH, **overrides):
        from mujoco import mjx

        self.name = _check(name)
        if episode_length < 1:
            raise GymMJXError(f"episode_length must be >= 1, got {episode_length}")
        unknown = set(overrides) - set(_DEFAULTS[name])
        if unknown:
            raise GymMJXError(f"unknown option(s) for {name}: {', '.join(sorted(unknown))}")
        self.params = {**_DEFAULTS[name], **overrides}
        self.episode_length = int(episode_length)
        self.mj_model = _mj_model(name)
        # impl="jax": rne_postconstraint (cfrc_ext) needs the JAX implementation; the dtype
        # follows jax_enable_x64 at construction time.
        self.sys = mjx.put_model(self.mj_model, impl="jax")
        self.frame_skip = int(self.params["frame_skip"])
        self.dt = float(self.mj_model.opt.timestep) * self.frame_skip
        self.init_qpos = np.array(self.mj_model.qpos0, dtype=np.float64)
        self.init_qvel = np.zeros(self.mj_model.nv, dtype=np.float64)
        m = self.mj_model
        self._nq, self._nv, self._nu = int(m.nq), int(m.nv), int(m.nu)
        obs = self._nq + self._nv - int(self.params["exclude"])
        if self.params.get("include_cfrc_ext_in_observation"):
            obs += (int(m.nbody) - 1) * 6
        self.observation_size = obs
        self.action_size = self._nu
        self.action_low = np.array(m.actuator_ctrlrange[:, 0], dtype=np.float32)
        self.action_high = np.array(m.actuator_ctrlrange[:, 1], dtype=np.float32)

    @property
    def unwrapped(self):
        return self

    @property
    def backend(self) -> str:
        return "mjx-gymnasium"

    # ------------------------------------------------------------------ pieces of the model
    def _pipeline_init(self, qpos, qvel):
        import jax.numpy as jnp
        from mujoco import mjx
        d = mjx.make_data(self.sys)
        dtype = d.qpos.dtype
        d = d.replace(qpos=jnp.asarray(qpos, dtype), qvel=jnp.asarray(qvel, dtype))
        return mjx.forward(self.sys, d)   # Gymnasium's set_state: mj_forward, no rnePost

    def _healthy(self, d):
        import jax.numpy as jnp
        p = self.params
        qpos, qvel = d.qpos, d.qvel
        if self.name == "hopper":
            z, angle = qpos[1], qpos[2]
            state = jnp.concatenate([qpos[2:], qvel])
            lo, hi = p["healthy_state_range"]
            ok = jnp.all((lo < state) & (state < hi))
            ok &= (p["healthy_z_range"][0] < z) & (z < p["healthy_z_range"][1])
            ok &= (p["healthy_angle_range"][0] < angle) & (angle < p["healthy_angle_range"][1])
        elif self.name == "walker2d":
            z, angle = qpos[1], qpos[2]
            ok = (p["healthy_z_range"][0] < z) & (z < p["healthy_z_range"][1])
            ok &= (p["healthy_angle_range"][0] < angle) & (angle < p["healthy_angle_range"][1])
        elif self.name == "ant":
            state = jnp.concatenate([qpos, qvel])
            z = qpos[2]
            ok = jnp.all(jnp.isfinite(state))
            ok &= (p["healthy_z_range"][0] <= z) & (z <= p["healthy_z_range"][1])
        else:
            ok = jnp.array(True)
        return ok

    def _contact_forces(self, d):
        import jax.numpy as jnp
        lo, hi = self.params["contact_force_range"]
        return jnp.clip(d._impl.cfrc_ext, lo, hi)

    def _obs(self, d):
        import jax.numpy as jnp
        p = self.params
        pos = d.qpos[p["exclude"]:]
        vel = d.qvel
        if p["clip_qvel"] is not None:
            vel = jnp.clip(vel, -p["clip_qvel"], p["clip_qvel"])
        parts = [pos, vel]
        if p.get("include_cfrc_ext_in_observation"):
            parts.append(self._contact_forces(d)[1:].reshape(-1))
        return jnp.concatenate(parts)

    def _xy(self, d):
        if self.name == "ant":
            return d.xpos[self.params["main_body"], :2]
        return d.qpos[:1]

    def _zero_metrics(self, dtype):
        import jax.numpy as jnp
        keys = ["reward_forward", "reward_ctrl", "x_position", "x_velocity"]
        if self.name != "halfcheetah":
            keys.append("reward_survive")
        if self.name == "ant":
            keys += ["reward_contact", "y_position", "y_velocity"]
        return {k: jnp.zeros((), dtype) for k in keys}

    # ------------------------------------------------------------------------------ API
    def _state(self, d, dtype):
        import jax.numpy as jnp
        from brax.envs.base import State
        zero = jnp.zeros((), dtype)
        metrics = self._zero_metrics(dtype)
        metrics["x_position"] = d.qpos[0]
        if self.name == "ant":
            metrics["y_position"] = d.qpos[1]
        info = {"steps": zero, "truncation": zero, "terminal": zero}
        return State(pipeline_state=d, obs=self._obs(d), reward=zero, done=zero,
                     metrics=metrics, info=info)

    def reset(self, rng):
        """Gymnasium's ``reset_model``: init_qpos + U(-s, s); init_qvel + U(-s, s) (hopper,
        walker2d) or s * N(0, 1) (halfcheetah, ant). Same distribution, not the same draws."""
        import jax
        import jax.numpy as jnp
        s = self.params["reset_noise_scale"]
        k1, k2 = jax.random.split(rng)
        dtype = jnp.result_type(float)
        qpos = jnp.asarray(self.init_qpos, dtype) + jax.random.uniform(
            k1, (self._nq,), dtype, -s, s)
        if self.params["qvel_noise"] == "uniform":
            qvel = jnp.asarray(self.init_qvel, dtype) + jax.random.uniform(
                k2, (self._nv,), dtype, -s, s)
        else:
            qvel = jnp.asarray(self.init_qvel, dtype) + s * jax.random.normal(
                k2, (self._nv,), dtype)
        d = self._pipeline_init(qpos, qvel)
        return self._state(d, dtype)

    def step(self, state, action):
        import jax
        import jax.numpy as jnp
        from mujoco import mjx
        p = self.params
        d0 = state.pipeline_state
        dtype = d0.qpos.dtype
        action = jnp.asarray(action)
        xy_before = self._xy(d0)
        d = d0.replace(ctrl=action.astype(dtype))
        d = jax.lax.fori_loop(0, self.frame_skip, lambda _, dd: mjx.step(self.sys, dd), d)
        if self.name == "ant":
            d = mjx.rne_postconstraint(self.sys, d)   # cfrc_ext, as Gymnasium does
        xy_after = self._xy(d)
        vel = (xy_after - xy_before) / self.dt
        x_velocity = vel[0]

        forward = p["forward_reward_weight"] * x_velocity
        # in the action's dtype, like numpy does for Gymnasium's float32 actions
        ctrl_cost = (p["ctrl_cost_weight"] * jnp.sum(jnp.square(action))).astype(dtype)
        metrics = dict(state.metrics)
        metrics.update(reward_forward=forward, reward_ctrl=-ctrl_cost,
                       x_position=d.qpos[0], x_velocity=x_velocity)
        if self.name == "halfcheetah":
            reward = forward - ctrl_cost
            terminal = jnp.zeros((), dtype)
        else:
            healthy = self._healthy(d)
            survive = healthy.astype(dtype) * p["healthy_reward"]
            reward = forward + survive - ctrl_cost
            metrics["reward_survive"] = survive
            if p["terminate_when_unhealthy"]:
                terminal = (~healthy).astype(dtype)
            else:
                terminal = jnp.zeros((), dtype)
        if self.name == "ant":
            contact_cost = p["contact_cost_weight"] * jnp.sum(
                jnp.square(self._contact_forces(d)))
            reward = reward - contact_cost
            metrics.update(reward_contact=-contact_cost, y_position=d.qpos[1],
                           y_velocity=vel[1])

        steps = state.info["steps"] + 1
        cut = (steps >= self.episode_length).astype(dtype)
        info = dict(state.info)
        info.update(steps=steps, terminal=terminal, truncation=cut * (1.0 - terminal))
        return state.replace(pipeline_state=d, obs=self._obs(d), reward=reward.astype(dtype),
                             done=jnp.maximum(terminal, cut), metrics=metrics, info=info)


def make_gym_env(name: str, episode_length: int = EPISODE_LENGTH, **overrides) -> GymMJXEnv:
    """The Gymnasium v5 task ``name`` in MJX (see the module docstring). ``overrides`` replace
    v5 defaults (e.g. ``terminate_when_unhealthy=False``, ``reset_noise_scale=0.0``)."""
    return GymMJXEnv(name, episode_length, **overrides)


def state_from_qpos_qvel(env: GymMJXEnv, qpos, qvel):
    """A fresh ``State`` at (qpos, qvel), like Gymnasium's ``set_state`` (``mj_forward``; no
    ``rnePostConstraint``, so ant's ``cfrc_ext`` part of the obs is 0 as after a reset)."""
    import jax.numpy as jnp
    d = env._pipeline_init(np.asarray(qpos), np.asarray(qvel))
    return env._state(d, jnp.asarray(d.qpos).dtype)


def gym_parity(name: str, n_steps: int = 100, seed: int = 0, episode_length: int | None = None,
               **overrides) -> dict:
    """Roll Gymnasium's own ``<Env>-v5`` and this port side by side from the same state.

    Resets gymnasium with ``seed``, copies its qpos/qvel into the MJX env, applies the same
    ``n_steps`` uniform random actions (numpy seed ``seed``, float32 like the action space) to
    both, stepping on past termination, and returns per-step absolute deviations of obs and
    reward, both envs' ``terminated`` flags and gymnasium's/ours ``truncated``/``done``.
    Precision follows ``jax_enable_x64`` (set it before calling for a float64 comparison).
    Needs gymnasium's MuJoCo envs importable (``imageio`` installed)."""
    import gymnasium as gym
    import jax

    kw = dict(overrides)
    genv = gym.make(gym_id(name), max_episode_steps=episode_length or EPISODE_LENGTH, **kw)
    env = make_gym_env(name, episode_length or EPISODE_LENGTH, **kw)
    obs0, _ = genv.reset(seed=seed)
    u = genv.unwrapped
    state = state_from_qpos_qvel(env, u.data.qpos.copy(), u.data.qvel.copy())
    state = jax.device_put(state, jax.devices()[0])   # committed, like step's outputs
    step = jax.jit(env.step)
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("obs_err", "obs_rel_err", "reward_err", "reward", "gym_terminated",
                           "terminated", "gym_truncated", "truncation", "done")}
    out["reset_obs_err"] = float(np.abs(np.asarray(state.obs) - obs0).max())
    low, high = genv.action_space.low, genv.action_space.high
    for _ in range(n_steps):
        a = rng.uniform(low, high).astype(np.float32)
        o, r, term, trunc, _ = genv.step(a)
        state = step(state, a)
        mo = np.asarray(state.obs, dtype=np.float64)
        err = np.abs(mo - o)
        out["obs_err"].append(float(err.max()))
        out["obs_rel_err"].append(float((err / np.maximum(1.0, np.abs(o))).max()))
        out["reward_err"].append(abs(float(state.reward) - float(r)))
        out["reward"].append(float(r))
        out["gym_terminated"].append(bool(term))
        out["terminated"].append(bool(state.info["terminal"]))
        out["gym_truncated"].append(bool(trunc))
        out["truncation"].append(bool(state.info["truncation"]))
        out["done"].append(bool(state.done))
    genv.close()
    return out
