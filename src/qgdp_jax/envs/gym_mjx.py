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

import contextlib
import functools
import os
from typing import Any

import numpy as np

from qgdp_jax.envs.registry import ENVS as GYM_ENVS, EPISODE_LENGTH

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

# Not overridable: the XML, and layout/noise details that are fixed in Gymnasium v5.
_FIXED = {"xml_file", "qvel_noise", "exclude", "clip_qvel"}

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


# ------------------------------------------------------------ MuJoCo-C contact frames in MJX
# MJX 3.17's plane-capsule collider aligns the contact tangent with the capsule axis only when
# the axis' projection onto the plane has norm >= 0.5 and otherwise uses world y. MuJoCo C
# (mjc_PlaneCapsule + mju_makeFrame) uses the projected axis whenever the axis is defined, so
# for a capsule within 30 degrees of the plane normal the two rotate the friction pyramid
# (pyramidal cone, condim 3) differently and the contact forces differ. Gymnasium's ant hits
# this on its first foot contact (a 0.05 qpos error after one step). The collider below is
# MJX's own with MuJoCo C's frame rule; it is swapped into MJX's dispatch table only while this
# module traces/runs its own reset/step (MJX has no jit cache of its own, so brax envs traced
# outside are unaffected). Not thread-safe against concurrent tracing of other MJX code.

@functools.lru_cache(maxsize=None)
def _plane_capsule_c():
    import jax.numpy as jp
    from mujoco.mjx._src import math as mjx_math
    from mujoco.mjx._src.collision_primitive import _plane_sphere, collider

    @collider(ncon=2)
    def plane_capsule(plane, cap):
        n, axis = plane.mat[:, 2], cap.mat[:, 2]
        b, b_norm = mjx_math.normalize_with_norm(axis - n * jp.dot(n, axis))
        y, z = jp.array([0.0, 1.0, 0.0]), jp.array([0.0, 0.0, 1.0])
        # only a capsule exactly normal to the plane falls back (MJX's fallback)
        b = jp.where(b_norm < 1e-12, jp.where((-0.5 < n[1]) & (n[1] < 0.5), y, z), b)
        frame = jp.array([[n, b, jp.cross(n, b)]])
        segment = axis * cap.size[1]
        dists, poss = [], []
        for offset in (segment, -segment):
            dist, pos = _plane_sphere(n, plane.pos, cap.pos + offset, cap.size[0])
            dists.append(dist[None])
            poss.append(pos[None])
        return jp.concatenate(dists), jp.concatenate(poss), jp.concatenate([frame, frame])

    return plane_capsule


@contextlib.contextmanager
def c_plane_capsule_frames(enabled: bool = True):
    """Context: MJX programs traced inside it collide planes with capsules in MuJoCo C's
    contact frames (``_plane_capsule_c``) instead of MJX's own; ``enabled=False`` is a no-op.
    Only tracing is affected (a compiled program keeps the frames it was traced with); the
    swap patches a module-level table, so it is not thread-safe against other tracing."""
    if not enabled:
        yield
        return
    try:   # private MJX API (mujoco-mjx 3.17); fall back to MJX's frames if it moved
        from mujoco.mjx._src import collision_driver as cd
        from mujoco.mjx._src.types import GeomType
        key = (GeomType.PLANE, GeomType.CAPSULE)
        old = cd._COLLISION_FUNC[key]
        new = _plane_capsule_c()
    except (ImportError, AttributeError, KeyError) as e:
        import warnings
        warnings.warn(f"gym_mjx: cannot install MuJoCo-C plane-capsule contact frames ({e!r}); "
                      "using MJX's own (see docs/gym_mjx.md)", RuntimeWarning, stacklevel=3)
        yield
        return
    cd._COLLISION_FUNC[key] = new
    try:
        yield
    finally:
        cd._COLLISION_FUNC[key] = old


class GymMJXEnv:
    """One Gymnasium v5 locomotion task in MJX; see the module docstring.

    ``c_contact_frames=False`` keeps MJX's own plane-capsule contact frames (a measured
    deviation from MuJoCo C; see the comment above ``_plane_capsule_c``)."""

    def __init__(self, name: str, episode_length: int = EPISODE_LENGTH,
                 c_contact_frames: bool = True, **overrides):
        from mujoco import mjx

        self.name = _check(name)
        if episode_length < 1:
            raise GymMJXError(f"episode_length must be >= 1, got {episode_length}")
        unknown = set(overrides) - (set(_DEFAULTS[name]) - _FIXED)
        if unknown:
            raise GymMJXError(f"unknown option(s) for {name}: {', '.join(sorted(unknown))}")
        self.overrides = dict(overrides)   # Gymnasium v5 kwargs that differ from the defaults
        self.params = {**_DEFAULTS[name], **overrides}
        self.episode_length = int(episode_length)
        self.c_contact_frames = bool(c_contact_frames)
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
        qpos = jnp.asarray(qpos, dtype)
        d = d.replace(qpos=qpos, qvel=jnp.asarray(qvel, dtype))
        with c_plane_capsule_frames(self.c_contact_frames):
            d = mjx.forward(self.sys, d)   # Gymnasium's set_state: mj_forward, no rnePost
        # MJX's kinematics writes normalized free-joint quaternions back into qpos; MuJoCo's
        # mj_forward leaves qpos alone (ant's reset obs shows the raw noisy quaternion). The
        # dynamics are the same either way (both normalize before integrating).
        return d.replace(qpos=qpos)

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
        return self._init_state(qpos, qvel)

    def _init_state(self, qpos, qvel):
        """State at (qpos, qvel); jitted once per env (eager MJX forward dispatches op by op,
        ~50 s on CPU) and inlined when called under an outer jit."""
        import jax
        fn = self.__dict__.get("_jit_init_state")
        if fn is None:
            def init(qpos, qvel):
                d = self._pipeline_init(qpos, qvel)
                return self._state(d, d.qpos.dtype)
            fn = self.__dict__["_jit_init_state"] = jax.jit(init)
        return fn(qpos, qvel)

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
        with c_plane_capsule_frames(self.c_contact_frames):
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


def make_gym_env(name: str, episode_length: int = EPISODE_LENGTH, c_contact_frames: bool = True,
                 **overrides) -> GymMJXEnv:
    """The Gymnasium v5 task ``name`` in MJX (see the module docstring). ``overrides`` replace
    v5 defaults (e.g. ``terminate_when_unhealthy=False``, ``reset_noise_scale=0.0``)."""
    return GymMJXEnv(name, episode_length, c_contact_frames, **overrides)


def state_from_qpos_qvel(env: GymMJXEnv, qpos, qvel):
    """A fresh ``State`` at (qpos, qvel), like Gymnasium's ``set_state`` (``mj_forward``; no
    ``rnePostConstraint``, so ant's ``cfrc_ext`` part of the obs is 0 as after a reset)."""
    import jax.numpy as jnp
    dtype = jnp.result_type(float)
    return env._init_state(jnp.asarray(np.asarray(qpos), dtype),
                           jnp.asarray(np.asarray(qvel), dtype))


def classic_rk4_step(model, data, ctrl, n_frames: int) -> None:
    """Gymnasium's ``_step_mujoco_simulation`` with MuJoCo's classic RK4 (the MuJoCo 3.x C
    algorithm, which MJX 3.17 implements) built from C ``mj_forward``/``mj_integratePos``.

    MuJoCo 4.0.1's C ``mj_step`` RK4 differs from it by ~5e-10 in qpos per step for models with
    a free joint (ant); the two agree to ~1e-19 with MJX. Euler models don't use this."""
    import mujoco
    h = model.opt.timestep
    a_diag, b = (0.5, 0.5, 1.0), (1.0 / 6, 1.0 / 3, 1.0 / 3, 1.0 / 6)
    data.ctrl[:] = ctrl
    for _ in range(n_frames):
        mujoco.mj_forward(model, data)
        q0, v0 = data.qpos.copy(), data.qvel.copy()
        fv, fa = [v0.copy()], [data.qacc.copy()]
        for a in a_diag:
            q = q0.copy()
            mujoco.mj_integratePos(model, q, a * fv[-1], h)
            data.qpos[:] = q
            data.qvel[:] = v0 + a * fa[-1] * h
            mujoco.mj_forward(model, data)
            fv.append(data.qvel.copy())
            fa.append(data.qacc.copy())
        dv = sum(w * f for w, f in zip(b, fv))
        da = sum(w * f for w, f in zip(b, fa))
        q = q0.copy()
        mujoco.mj_integratePos(model, q, dv, h)
        data.qpos[:] = q
        data.qvel[:] = v0 + da * h
        data.qacc_warmstart[:] = data.qacc
        data.time += h
    mujoco.mj_rnePostConstraint(model, data)


def gym_parity(name: str, n_steps: int = 100, seed: int = 0, episode_length: int | None = None,
               action_scale: float = 1.0, self_check_eps: float | None = None, env=None,
               c_contact_frames: bool = True, classic_rk4: bool = False, **overrides) -> dict:
    """Roll Gymnasium's own ``<Env>-v5`` and this port side by side from the same state.

    Resets gymnasium with ``seed``, copies its qpos/qvel into the MJX env, applies the same
    ``n_steps`` uniform random actions (numpy seed ``seed``, float32 like the action space,
    times ``action_scale``) to both, stepping on past termination, and returns per-step
    deviations of obs (``obs_err`` absolute, ``obs_rel_err`` divided by max(1, |obs|)) and
    reward, both envs' ``terminated`` flags, and gymnasium's ``truncated`` against our
    ``truncation``/``done``. With ``self_check_eps`` a second gymnasium env started from qpos
    perturbed by that much (N(0, 1) * eps) gives ``gym_self_obs_rel_err``/``gym_self_reward_err``:
    Gymnasium's own sensitivity, the yardstick for chaotic rollouts. Precision follows
    ``jax_enable_x64`` (set it before building ``env`` for a float64 comparison). ``env``: reuse
    an env (and its compiled step) built by ``make_gym_env``. ``classic_rk4``: gymnasium steps
    with ``classic_rk4_step`` instead of C ``mj_step`` (RK4 models only; see there). Needs
    gymnasium's MuJoCo envs (``imageio`` installed)."""
    import mujoco
    import gymnasium as gym
    import jax

    if env is None:
        env = make_gym_env(name, episode_length or EPISODE_LENGTH, c_contact_frames, **overrides)
    kw = dict(env.overrides)
    genv = gym.make(gym_id(name), max_episode_steps=env.episode_length, **kw)
    obs0, _ = genv.reset(seed=seed)
    u = genv.unwrapped
    state = state_from_qpos_qvel(env, u.data.qpos.copy(), u.data.qvel.copy())
    state = jax.device_put(state, jax.devices()[0])   # committed, like step's outputs
    if classic_rk4:
        if u.model.opt.integrator != mujoco.mjtIntegrator.mjINT_RK4:
            raise GymMJXError(f"classic_rk4 needs an RK4 model; {name} is not one")
        u._step_mujoco_simulation = functools.partial(classic_rk4_step, u.model, u.data)
    step = env.__dict__.get("_jit_step")
    if step is None:
        step = env.__dict__["_jit_step"] = jax.jit(env.step)
    other = None
    if self_check_eps is not None:
        other = gym.make(gym_id(name), max_episode_steps=env.episode_length, **kw)
        other.reset(seed=seed)
        noise = np.random.default_rng(seed + 1).standard_normal(u.model.nq)
        other.unwrapped.set_state(u.data.qpos + self_check_eps * noise, u.data.qvel.copy())
        if classic_rk4:
            ou = other.unwrapped
            ou._step_mujoco_simulation = functools.partial(classic_rk4_step, ou.model, ou.data)
    rng = np.random.default_rng(seed)
    keys = ["obs_err", "obs_rel_err", "reward_err", "reward", "gym_terminated", "terminated",
            "gym_truncated", "truncation", "done"]
    if other is not None:
        keys += ["gym_self_obs_rel_err", "gym_self_reward_err"]
    out = {k: [] for k in keys}
    out["reset_obs_err"] = float(np.abs(np.asarray(state.obs) - obs0).max())
    low, high = genv.action_space.low, genv.action_space.high
    for _ in range(n_steps):
        a = (rng.uniform(low, high) * action_scale).astype(np.float32)
        o, r, term, trunc, _ = genv.step(a)
        state = step(state, a)
        err = np.abs(np.asarray(state.obs, dtype=np.float64) - o)
        out["obs_err"].append(float(err.max()))
        out["obs_rel_err"].append(float((err / np.maximum(1.0, np.abs(o))).max()))
        out["reward_err"].append(abs(float(state.reward) - float(r)))
        out["reward"].append(float(r))
        out["gym_terminated"].append(bool(term))
        out["terminated"].append(bool(state.info["terminal"]))
        out["gym_truncated"].append(bool(trunc))
        out["truncation"].append(bool(state.info["truncation"]))
        out["done"].append(bool(state.done))
        if other is not None:
            o2, r2, *_ = other.step(a)
            out["gym_self_obs_rel_err"].append(
                float((np.abs(o2 - o) / np.maximum(1.0, np.abs(o))).max()))
            out["gym_self_reward_err"].append(abs(float(r2) - float(r)))
    genv.close()
    if other is not None:
        other.close()
    return out
