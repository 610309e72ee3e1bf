"""Env steps per second of the Gymnasium-v5 port (``gym_mjx``) against brax's MJX env for the
same batch: ``jit(lax.scan)`` of STEPS steps of uniform-random actions over a ``vmap`` of N
envs (finished envs are not reset, which does not change the cost of a step).

    python -m experiments.bench_physics --envs hopper walker2d halfcheetah ant --batch 128 1000 \\
        --steps 200 --json-out FILE
"""

from __future__ import annotations

import sys
import time

import jax

from experiments.common import (ArgumentParser, at_least, cli_main, exit_status, output_file,
                                record_rows)
from qgdp_jax import envs
from qgdp_jax.data import generated as datasets


def steps_per_second(env_name: str, physics: str, batch: int, steps: int, repeats: int = 3):
    env = datasets.make_physics_env(env_name, 1000, physics)
    act = datasets.obs_action_dims(env_name, "v2" if physics == "gym" else "v1")[1]
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)

    @jax.jit
    def run(key):
        s = v_reset(jax.random.split(key, batch))

        def body(s, k):
            return v_step(s, jax.random.uniform(k, (batch, act), minval=-1.0, maxval=1.0)), None

        s, _ = jax.lax.scan(body, s, jax.random.split(key, steps))
        return s.obs.sum()

    return dict(env=env_name, physics=physics, batch=batch, steps=steps,
                **time_keyed(run, batch * steps, repeats))


def time_keyed(run, env_steps: int, repeats: int = 3) -> dict:
    """Time a jitted ``run(key)`` of ``env_steps`` env steps: the first call (compile + run)
    with key 0, then ``repeats`` calls with keys 1.. (the same program, other draws); env steps
    per second from the best of those."""
    t0 = time.time()
    run(jax.random.PRNGKey(0)).block_until_ready()
    compile_s = time.time() - t0
    walls = []
    for i in range(repeats):
        t0 = time.time()
        run(jax.random.PRNGKey(i + 1)).block_until_ready()
        walls.append(time.time() - t0)
    return dict(compile_and_first_s=round(compile_s, 2), walls_s=[round(w, 4) for w in walls],
                env_steps_per_s=round(env_steps / min(walls), 1))


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["hopper", "walker2d", "halfcheetah", "ant"],
                   choices=envs.ENVS)
    p.add_argument("--physics", nargs="+", default=["brax", "gym"], choices=("brax", "gym"))
    p.add_argument("--batch", type=int, nargs="+", default=[128, 1000])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--json-out")
    a = p.parse_args(argv)
    at_least(min(a.batch), 1, "--batch")
    at_least(a.steps, 1, "--steps")
    if a.json_out:
        output_file(a.json_out, "--json-out")
    record_rows((steps_per_second(e, ph, b, a.steps)
                 for e in a.envs for b in a.batch for ph in a.physics), a.json_out)
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
