"""Roll a behaviour snapshot in Gymnasium itself (``gymnasium.make("<Env>-v5")``, MuJoCo C) and
in the MJX port (``qgdp_jax.envs.gym_mjx``) from the same start state, with the snapshot's
deterministic action computed by the same numpy code from each simulator's own observation;
prints one JSON line: both returns, episode ends, per-step max |obs difference|.

    JAX_ENABLE_X64=1 python -m experiments.gym_check hopper --steps 1000 [--recipe v2] \\
        [--snapshot expert]

Run with JAX_ENABLE_X64=1 for the float64 comparison (Gymnasium runs in float64).
"""

from __future__ import annotations

import json
import sys

import numpy as np

from experiments.common import ArgumentParser, UserError, at_least, cli_main, exit_status
from qgdp_jax.data import generated as datasets
from qgdp_jax.envs import gym_mjx


def numpy_policy(beh: dict, index: int):
    """The snapshot's deterministic action tanh(mean) in float64 numpy, cast to float32."""
    w = {k: np.asarray(v[index], np.float64) for k, v in beh["actor"].items()}
    n = len(beh["hidden"])

    def policy(obs):
        x = np.asarray(obs, np.float64)
        for i in range(n):
            x = np.maximum(x @ w[f"params/Dense_{i}/kernel"] + w[f"params/Dense_{i}/bias"], 0)
        out = x @ w[f"params/Dense_{n}/kernel"] + w[f"params/Dense_{n}/bias"]
        return np.tanh(out[: out.shape[-1] // 2]).astype(np.float32)

    return policy


def compare(name: str, policy, steps: int, seed: int = 0) -> dict:
    import gymnasium as gym
    import jax
    env = gym_mjx.make_gym_env(name, steps)
    step = jax.jit(env.step)
    g = gym.make(gym_mjx.gym_id(name), max_episode_steps=steps)
    obs, _ = g.reset(seed=seed)
    u = g.unwrapped
    s = gym_mjx.state_from_qpos_qvel(env, u.data.qpos.copy(), u.data.qvel.copy())
    ret = [0.0, 0.0]
    ends = [None, None]
    err = []
    for t in range(steps):
        if ends[0] is None:
            obs, r, term, trunc, _ = g.step(policy(obs))
            ret[0] += float(r)
            if term or trunc:
                ends[0] = [t + 1, bool(term)]
        if ends[1] is None:
            s = step(s, policy(np.asarray(s.obs)))
            ret[1] += float(s.reward)
            if float(s.done) > 0:
                ends[1] = [t + 1, bool(s.info["terminal"] > 0)]
        if ends[0] is None and ends[1] is None:
            err.append(float(np.abs(np.asarray(s.obs, np.float64) - obs).max()))
        if ends[0] and ends[1]:
            break
    g.close()
    return dict(env=name, gymnasium_return=ret[0], port_return=ret[1], ends=ends,
                max_obs_err=max(err) if err else 0.0, obs_err=err,
                x64=bool(jax.config.jax_enable_x64))


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("env", choices=gym_mjx.GYM_ENVS)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--recipe", choices=("v1", "v2"), default="v1",
                   help="whose behaviour artefact (v1 works for hopper/walker2d/halfcheetah, "
                        "whose obs layout brax and Gymnasium share)")
    p.add_argument("--snapshot", default="expert", help="expert, medium or an index")
    p.add_argument("--assets", default=None)
    a = p.parse_args(argv)
    at_least(a.steps, 1, "--steps")
    at_least(a.seed, 0, "--seed")
    beh = datasets.load_behaviour(a.env, a.assets, a.recipe)
    n = len(next(iter(beh["actor"].values())))  # snapshots on the leading axis
    idx = {"expert": beh["expert_index"], "medium": beh["medium_index"]}.get(a.snapshot)
    if idx is None:
        if not a.snapshot.lstrip("-").isdigit() or not -n <= int(a.snapshot) < n:
            raise UserError(f"--snapshot wants expert, medium or an index below {n}, "
                            f"got {a.snapshot!r}")
        idx = int(a.snapshot)
    out = compare(a.env, numpy_policy(beh, idx), a.steps, a.seed)
    out.update(recipe=a.recipe, snapshot=a.snapshot, artefact_sha256=beh["sha256"])
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
