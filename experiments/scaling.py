"""Scaling over devices: the same workloads on 1, 2, ..., N of ``jax.devices()``.

    python -m experiments.scaling [--env walker2d --pairs 70 --episodes 100 --steps 1000
                                   --seeds 8 --train-steps 2000 --devices 1,2,4,8 --out FILE]

(a) grid evaluation: ``pairs`` x ``episodes`` rollouts of ``steps`` steps (untrained paper-size
    agent; the cost does not depend on the policy, every env runs every step), the flat env
    batch split over the first k devices with shard_map;
(b) training: ``seeds`` qGDP-Q agents for ``train-steps`` critic steps and as many actor steps,
    vmapped, the seed axis sharded over the first k devices (synthetic walker2d-sized data).
For each k: compile and run time, speed-up and parallel efficiency against k = 1, and the largest
deviation of the results from the k = 1 run with the same keys. CPU smoke run:
``XLA_FLAGS=--xla_force_host_platform_device_count=2 python -m experiments.scaling --pairs 2
--episodes 2 --steps 10 --seeds 2 --train-steps 10 --devices 1,2``.
"""

from __future__ import annotations

import datetime
import json
import sys
import time

from experiments.common import (ArgumentParser, UserError, at_least, cli_main, exit_status,
                                int_list, output_file, write_json)


def _grid(args, k, agent, params):
    import jax
    import numpy as np

    from qgdp_jax import envs
    from qgdp_jax import evaluation as ev
    from qgdp_jax.util.devices import batch_mesh

    env = envs.make_env(args.env, episode_length=args.steps)
    evaluator = ev.make_grid_evaluator(agent, env, args.steps, mesh=batch_mesh(jax.devices()[:k]))
    qs = np.linspace(0.5, 2.0, args.pairs)
    lams = np.full(args.pairs, 1.0)
    keys = ev.episode_keys(jax.random.key(0), args.pairs, args.episodes)
    a = evaluator.prepare(params, qs, lams, keys)
    out, compile_s, run_s = ev.compile_and_run(evaluator, a)
    return compile_s, run_s, evaluator.finish(out, a).returns


def _train(args, k, agent, ds):
    import jax
    import numpy as np

    from qgdp_jax.util.devices import batch_mesh, replicate, shard_leading

    mesh = batch_mesh(jax.devices()[:k])
    keys = jax.random.split(jax.random.key(1), args.seeds)
    states = jax.vmap(agent.init)(keys)
    states, keys_s = shard_leading((states, keys), mesh)
    data = replicate(ds, mesh)
    n = args.train_steps

    def run(st, d, ks):
        st, _ = jax.vmap(agent.critic_scan, in_axes=(0, None, 0, None))(st, d, ks, n)
        counts = jax.vmap(agent.label_counts, in_axes=(0, None))(st, d)
        st, m = jax.vmap(agent.actor_scan, in_axes=(0, None, 0, 0, None))(st, d, counts, ks, n)
        return st, m

    f = jax.jit(run)
    t0 = time.perf_counter()
    exe = f.lower(states, data, keys_s).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    st, m = exe(states, data, keys_s)
    jax.block_until_ready(st)
    run_s = time.perf_counter() - t0
    return compile_s, run_s, np.asarray(m["diffusion_loss"])


@cli_main
def main(argv=None):
    """The scaling record (2 on bad input: one line on stderr, nothing run or written)."""
    p = ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="walker2d")
    p.add_argument("--pairs", type=int, default=70)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--seeds", type=int, default=8)
    p.add_argument("--train-steps", type=int, default=2000)
    p.add_argument("--devices", default=None,
                   help="comma-separated device counts (default 1,2,4,..)")
    p.add_argument("--skip-grid", action="store_true")
    p.add_argument("--skip-train", action="store_true")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    for flag in ("pairs", "episodes", "steps", "seeds", "train_steps"):
        at_least(getattr(args, flag), 1, "--" + flag.replace("_", "-"))
    if args.out:
        output_file(args.out, "--out")

    import jax
    import numpy as np

    from qgdp_jax import QGDPConfig, envs, make_agent, make_dataset

    spec = envs.env_spec(args.env)
    n_dev = len(jax.devices())
    counts = (int_list(args.devices, "--devices", minimum=1) if args.devices
              else [k for k in (1, 2, 4, 8, 16) if k <= n_dev])
    if any(k > n_dev for k in counts):
        raise UserError(f"--devices {args.devices}: counts must lie in 1..{n_dev} (the devices "
                        "jax sees)")
    cfg = QGDPConfig()
    agent = make_agent(cfg, spec.obs_dim, spec.action_dim)
    params = agent.init(jax.random.key(0)).actor.params
    rng = np.random.default_rng(0)
    n = 100_000
    ds = make_dataset(rng.normal(size=(n, spec.obs_dim)), rng.uniform(-1, 1, (n, spec.action_dim)),
                      rng.normal(size=n), rng.normal(size=(n, spec.obs_dim)), np.zeros(n))
    record = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "device": getattr(jax.devices()[0], "device_kind", str(jax.devices()[0])),
              "num_devices": n_dev, "args": vars(args), "grid": [], "train": []}
    for name, skip, fn, arg in (("grid", args.skip_grid, _grid, params),
                                ("train", args.skip_train, _train, ds)):
        if skip:
            continue
        base = None
        for k in counts:
            c, r, res = fn(args, k, agent, arg)
            base = (r, res) if base is None else base
            row = {"devices": k, "compile_s": c, "run_s": r, "speedup": base[0] / r,
                   "efficiency": base[0] / r / k,
                   "max_abs_dev_vs_first": float(np.max(np.abs(res - base[1])))}
            record[name].append(row)
            print(json.dumps({name: row}), flush=True)
    if args.out:
        write_json(args.out, record)
    return record


if __name__ == "__main__":
    sys.exit(exit_status(main()))
