"""Parity of ``qgdp_jax.envs.gym_mjx`` (MJX port of Gymnasium v5 locomotion) with Gymnasium itself.

Promise, checked here on CPU in float64: from Gymnasium's own reset state (``seed=0``) and under
the same ``N_STEPS`` (120) uniform random float32 actions (numpy seed 0, stepping on past
termination), every observation entry agrees with ``gymnasium.make("<Env>-v5")`` to
``OBS_TOL`` = 1e-6 (absolute, or relative for entries larger than 1) and every reward to
``REW_TOL`` = 1e-6 at every step where Gymnasium is itself predictable, i.e. where a second
Gymnasium env started 1e-12 away in qpos is still within 1e-6 of the first. For hopper,
walker2d and halfcheetah (half-range actions) that is all 120 steps; full-range actions make
halfcheetah (and ant at any range) chaotic, so there the checked horizon is >= 25 / 50 steps.
``terminated`` agrees at every predictable step, and with ``episode_length=EPISODE`` (50) the
time limit agrees with Gymnasium's ``TimeLimit`` (``done`` = terminated or truncated;
``info['truncation']`` = truncated and not terminated, the brax/D4RL ``timeouts`` convention).
Measured deviations are ~1e-10 or below on those horizons (docs/gym_mjx.md); the tolerances
leave room for other CPUs/XLA builds. ant is compared against Gymnasium stepping with MuJoCo
3.x's classic RK4 (``gym_mjx.classic_rk4_step``): MuJoCo 4.0.1's C RK4 (this machine) differs
from it for free joints, MJX implements the 3.x one. float32 (the default, and what runs on
GPU) is not held to these bounds; docs/gym_mjx.md reports what was measured.

x64 must not leak into the rest of the suite, so the rollouts run in subprocesses (one per env,
started together) with ``JAX_ENABLE_X64=1`` and XLA's CPU backend at optimization level 1
without expensive LLVM passes (cuts MJX's compile time; the rollouts stay fast). One compile of
``step`` and one of the init/reset per env.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("imageio", reason="gymnasium's MuJoCo envs need imageio (gymnasium[mujoco])")
gym = pytest.importorskip("gymnasium")

from qgdp_jax.envs import gym_mjx  # noqa: E402

N_STEPS = 120
EPISODE = 50
OBS_TOL = 1e-6        # on |obs_mjx - obs_gym| / max(1, |obs_gym|)
REW_TOL = 1e-6
SELF_EPS = 1e-12      # perturbation of Gymnasium's twin that measures its own sensitivity
SUBPROCESS_TIMEOUT = 900

# (name, rollout) -> gym_parity kwargs. "main" rollouts must be predictable (see below) for
# >= MIN_HORIZON steps; full-range random actions make halfcheetah and ant chaotic (Gymnasium's
# own twin started 1e-12 away differs by O(1) within ~100 steps), hence half-range actions for
# halfcheetah's main rollout, plus a full-range one held to the same rule. ant's references
# step with MuJoCo 3.x's classic RK4 (``gym_mjx.classic_rk4_step``, what MJX implements)
# because MuJoCo 4.0.1's C RK4 differs for free joints (see docs/gym_mjx.md).
ROLLOUTS = {
    "hopper": {"main": {}},
    "walker2d": {"main": {}},
    "halfcheetah": {"main": {"action_scale": 0.5}, "full": {}},
    "ant": {"main": {"action_scale": 0.5, "classic_rk4": True}},
}
MIN_HORIZON = {("hopper", "main"): 120, ("walker2d", "main"): 120,
               ("halfcheetah", "main"): 120, ("halfcheetah", "full"): 25, ("ant", "main"): 50}

_SCRIPT = r"""
import json, sys
import jax
import numpy as np
from qgdp_jax.envs import gym_mjx
assert jax.config.jax_enable_x64
name, n, episode, self_eps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
rollouts = json.loads(sys.argv[5])
env = gym_mjx.make_gym_env(name, episode)
out = {key: gym_mjx.gym_parity(name, n_steps=n, seed=0, env=env, self_check_eps=self_eps, **kw)
       for key, kw in rollouts.items()}
st = env.reset(jax.random.PRNGKey(3))
s = env.params["reset_noise_scale"]
d = st.pipeline_state
out["reset"] = {
    "qpos_noise": float(np.abs(np.asarray(d.qpos) - env.init_qpos).max() / s),
    "qvel_noise": float(np.abs(np.asarray(d.qvel) - env.init_qvel).max() / s),
    "obs_consistent": float(np.abs(np.asarray(gym_mjx.state_from_qpos_qvel(
        env, d.qpos, d.qvel).obs) - np.asarray(st.obs)).max()),
    "obs_shape": list(np.shape(st.obs))}
print("JSON" + json.dumps(out))
"""


@pytest.fixture(scope="module")
def parity():
    """name -> {rollout: gym_parity output, "reset": checks}; envs run concurrently."""
    flags = "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true"
    env = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flags).strip())
    procs = {name: subprocess.Popen(
        [sys.executable, "-c", _SCRIPT, name, str(N_STEPS), str(EPISODE), str(SELF_EPS),
         json.dumps(ROLLOUTS[name])],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        for name in gym_mjx.GYM_ENVS}
    results = {}
    for name, p in procs.items():
        out, err = p.communicate(timeout=SUBPROCESS_TIMEOUT)
        lines = [ln for ln in out.splitlines() if ln.startswith("JSON")]
        assert p.returncode == 0 and lines, f"{name} parity subprocess failed:\n{err[-3000:]}"
        results[name] = json.loads(lines[-1][4:])
    dump = os.environ.get("QGDP_GYM_PARITY_JSON")   # optional: keep the raw numbers
    if dump:
        with open(dump, "w") as f:
            json.dump(results, f)
    return results


def _cases():
    return [(n, k) for n in gym_mjx.GYM_ENVS for k in ROLLOUTS[n]]


# ----------------------------------------------------------------------------- cheap checks

def test_names_sizes_and_dt_match_gymnasium():
    for name in gym_mjx.GYM_ENVS:
        env = gym_mjx.make_gym_env(name)
        genv = gym.make(gym_mjx.gym_id(name))
        u = genv.unwrapped
        assert env.observation_size == genv.observation_space.shape[0], name
        assert env.action_size == genv.action_space.shape[0], name
        assert env.frame_skip == u.frame_skip and env.dt == pytest.approx(u.dt), name
        np.testing.assert_array_equal(env.action_low, genv.action_space.low)
        np.testing.assert_array_equal(env.action_high, genv.action_space.high)
        np.testing.assert_array_equal(env.init_qpos, u.init_qpos)
        assert os.path.samefile(gym_mjx.xml_path(name), u.fullpath), name
        genv.close()
    assert (gym_mjx.make_gym_env("hopper").observation_size,
            gym_mjx.make_gym_env("ant").observation_size) == (11, 105)


def test_errors():
    with pytest.raises(gym_mjx.GymMJXError):
        gym_mjx.make_gym_env("humanoid")
    with pytest.raises(gym_mjx.GymMJXError):
        gym_mjx.make_gym_env("hopper", episode_length=0)
    with pytest.raises(gym_mjx.GymMJXError) as e:
        gym_mjx.make_gym_env("halfcheetah", healthy_reward=1.0)
    assert "\n" not in str(e.value)


# -------------------------------------------------------------------------- parity (float64)

@pytest.mark.long
@pytest.mark.parametrize("name,rollout", _cases())
def test_obs_reward_parity_float64(parity, name, rollout):
    """MJX matches Gymnasium to OBS_TOL/REW_TOL at every step where Gymnasium is itself
    predictable (its twin started SELF_EPS away stays within OBS_TOL), and that predictable
    horizon is at least MIN_HORIZON steps (all N_STEPS for the non-chaotic main rollouts)."""
    out = parity[name][rollout]
    assert out["reset_obs_err"] == 0.0
    obs = np.array(out["obs_rel_err"])
    rew = np.array(out["reward_err"])
    twin = np.maximum.accumulate(np.array(out["gym_self_obs_rel_err"]))
    horizon = int(np.argmax(twin > OBS_TOL)) if (twin > OBS_TOL).any() else len(twin)
    assert len(obs) == N_STEPS >= 100
    assert horizon >= MIN_HORIZON[(name, rollout)], (name, rollout, horizon)
    assert obs[:horizon].max() <= OBS_TOL, (name, obs[:horizon].max(), int(obs.argmax()))
    assert rew[:horizon].max() <= REW_TOL, (name, rew[:horizon].max(), int(rew.argmax()))


@pytest.mark.long
@pytest.mark.parametrize("name,rollout", _cases())
def test_termination_and_truncation_match(parity, name, rollout):
    out = parity[name][rollout]
    g_term = np.array(out["gym_terminated"])
    g_trunc = np.array(out["gym_truncated"])
    twin = np.maximum.accumulate(np.array(out["gym_self_obs_rel_err"]))
    ok = twin <= 1e-3        # terminated is a threshold of the state: compare while predictable
    np.testing.assert_array_equal(np.array(out["terminated"])[ok], g_term[ok])
    t = np.arange(1, N_STEPS + 1)
    np.testing.assert_array_equal(g_trunc, t >= EPISODE)   # gymnasium's TimeLimit
    term = np.array(out["terminated"])
    np.testing.assert_array_equal(np.array(out["done"]), term | (t >= EPISODE))
    np.testing.assert_array_equal(np.array(out["truncation"]), (t >= EPISODE) & ~term)
    if name in ("hopper", "walker2d"):
        assert g_term.any()          # random actions make them fall: termination exercised
    if name == "halfcheetah":
        assert not g_term.any()


@pytest.mark.long
@pytest.mark.parametrize("name", gym_mjx.GYM_ENVS)
def test_reset_noise_and_obs(parity, name):
    out = parity[name]["reset"]
    assert out["obs_shape"] == [gym_mjx.make_gym_env(name).observation_size]
    assert 0.0 < out["qpos_noise"] <= 1.0        # uniform in [-s, s]
    if gym_mjx.make_gym_env(name).params["qvel_noise"] == "uniform":
        assert 0.0 < out["qvel_noise"] <= 1.0
    else:
        assert out["qvel_noise"] > 0.0             # s * N(0, 1)
    assert out["obs_consistent"] <= 1e-12
