"""Throughput of the behaviour SAC (``data.behaviour_sac``) in the Gymnasium-v5 port: env steps
and SAC updates per second of ``train_chunk`` for several (num_envs, updates_per_iter) pairs.

    python -m experiments.bench_sac --envs hopper halfcheetah --configs 128:32 1024:256 \\
        --iters 20 --json-out FILE

Each config is compiled once (the first chunk, timed apart), then ``--repeats`` chunks of
``--iters`` iterations are timed; updates run from the first iteration (no warm-up), so a
chunk's cost is its physics plus its updates, as in a training run past its warm-up.
"""

from __future__ import annotations

import sys
import time

import jax

from experiments.common import (ArgumentParser, UserError, at_least, cli_main, exit_status,
                                output_file, record_rows)
from qgdp_jax import envs
from qgdp_jax.data import behaviour_sac as sac
from qgdp_jax.data import generated as datasets


def parse_config(text: str) -> tuple[int, int]:
    """``"1024:256"`` -> (num_envs, updates_per_iter)."""
    try:
        n, u = (int(x) for x in text.split(":"))
    except ValueError:
        raise UserError(f"--configs: {text!r} is not NUM_ENVS:UPDATES_PER_ITER") from None
    at_least(n, 1, "--configs num_envs")
    at_least(u, 1, "--configs updates_per_iter")
    return n, u


def chunk_throughput(env_name: str, num_envs: int, updates_per_iter: int, iters: int,
                     repeats: int, batch_size: int = 512) -> dict:
    env = datasets.make_physics_env(env_name, 1000, "gym")
    obs_dim, act_dim = datasets.obs_action_dims(env_name, "v2")
    cfg = sac.SACConfig(num_envs=num_envs, updates_per_iter=updates_per_iter,
                        batch_size=batch_size, warmup_steps=0)
    init, train_chunk, _ = sac.make_sac(env, obs_dim, act_dim, cfg)
    ts = init(jax.random.PRNGKey(0))
    t0 = time.time()
    ts, m = train_chunk(ts, iters)
    jax.block_until_ready(m)
    compile_s = time.time() - t0
    walls = []
    for _ in range(repeats):
        t0 = time.time()
        ts, m = train_chunk(ts, iters)
        jax.block_until_ready(m)
        walls.append(time.time() - t0)
    best = min(walls)
    return dict(env=env_name, physics="gym", num_envs=num_envs,
                updates_per_iter=updates_per_iter, batch_size=batch_size, iters=iters,
                compile_and_first_s=round(compile_s, 2), walls_s=[round(w, 4) for w in walls],
                ms_per_iter=round(1e3 * best / iters, 3),
                env_steps_per_s=round(num_envs * iters / best, 1),
                updates_per_s=round(updates_per_iter * iters / best, 1))


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["hopper"], choices=envs.ENVS)
    p.add_argument("--configs", nargs="+", default=["128:32", "1024:256"])
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json-out")
    a = p.parse_args(argv)
    configs = [parse_config(c) for c in a.configs]
    at_least(a.iters, 1, "--iters")
    at_least(a.repeats, 1, "--repeats")
    if a.json_out:
        output_file(a.json_out, "--json-out")
    record_rows((chunk_throughput(e, n, u, a.iters, a.repeats)
                 for e in a.envs for n, u in configs), a.json_out)
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
