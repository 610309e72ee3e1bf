"""Benchmark: ms per training step of each baseline (paper-profile config: its own batch and
networks), its seeds vmapped as the training driver runs them, inside one lax.scan, compile
excluded; with qGDP's from ``experiments.bench`` on the same card, the Table 4 analog.

    python -m experiments.bench_baselines [--algos iql,dql,idql,td3bc,bc] [--seeds 3]
        [--steps 1000] [--repeats 3] [--mish-backward autodiff,recompute]
        [--out docs/results/bench_baselines.json]

Synthetic data with walker2d's dims (obs 17, action 6), 1M transitions, device-resident.
``total_s_estimate`` is ms/step x the profile's steps (training alone, compile excluded).
``--mish-backward`` times the Mish baselines (dql, idql, idql_pub) once per listed setting
(default: the profile's; records ``ALGO`` for autodiff, ``ALGO_recompute``); the others once.
``hlo``: the step's fusions, dots and XLA's FLOP and byte counts (``bench._kernel_counts``).
"""

from __future__ import annotations

import datetime
import os
import platform
import sys

import jax

from experiments.common import (ArgumentParser, at_least, choice_list, cli_main, exit_status,
                                output_file, write_json)


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(prog="python -m experiments.bench_baselines",
                                description=__doc__.split("\n")[0])
    p.add_argument("--algos", default="iql,dql,idql,td3bc,bc")
    p.add_argument("--seeds", type=int, default=3, help="seeds vmapped in one step")
    p.add_argument("--steps", type=int, default=1000, help="steps per timed scan")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--profile", default="paper", help="whose config: paper | cpu | tiny")
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--mish-backward", default=None,
                   help="comma list of autodiff, recompute for dql / idql / idql_pub "
                        "(default: the profile's)")
    p.add_argument("--out", default=None, help="write the JSON record here")
    args = p.parse_args(argv)

    from experiments import bench
    from experiments.bench import _kernel_counts, _timeit
    from qgdp_jax import agents
    from qgdp_jax.agents.common import MISH_BACKWARDS

    # every flag checked before the dataset is built or anything compiled
    for flag, v in (("--seeds", args.seeds), ("--steps", args.steps), ("--repeats", args.repeats),
                    ("--transitions", args.transitions)):
        at_least(v, 1, flag)
    if args.out:
        output_file(args.out, "--out")
    algos = choice_list(args.algos, "--algos", agents.BASELINES)
    mish = (choice_list(args.mish_backward, "--mish-backward", MISH_BACKWARDS)
            if args.mish_backward else [None])
    cfgs = {}
    for a in algos:
        cfg = agents.make_config(a, task="walker2d-medium", profile=args.profile)
        for m in (mish if hasattr(cfg, "mish_backward") else [None]):
            c = cfg if m is None else cfg.replace(mish_backward=m)
            cfgs[a if getattr(c, "mish_backward", "autodiff") == "autodiff"
                 else f"{a}_{c.mish_backward}"] = c
    (obs_dim, act_dim), n = bench.WALKER_DIMS, args.transitions
    ds = bench.synthetic_dataset(n)
    dev = jax.devices()[0]
    record = {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
              "device": getattr(dev, "device_kind", str(dev)), "platform": dev.platform,
              "jax": jax.__version__, "python": platform.python_version(),
              "seeds": args.seeds, "steps_per_scan": args.steps, "repeats": args.repeats,
              "transitions": n, "obs_dim": obs_dim, "action_dim": act_dim,
              "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "command": "python -m experiments.bench_baselines " + " ".join(
                  sys.argv[1:] if argv is None else argv), "results": {}}
    keys = jax.random.split(jax.random.key(0), args.seeds)
    for name, cfg in cfgs.items():
        agent = agents.make_baseline(cfg, obs_dim, act_dim)
        state = jax.jit(jax.vmap(agent.init, in_axes=(0, None)))(keys, ds)
        scan = jax.jit(jax.vmap(agent.train_scan, in_axes=(0, None, 0, None)), static_argnums=3)
        c_s, best, runs = _timeit(scan, state, ds, keys, args.steps, repeats=args.repeats,
                                  static=(3,))
        ms = 1e3 * best / args.steps
        record["results"][name] = {
            "algo": cfg.algo, "mish_backward": getattr(cfg, "mish_backward", None),
            "step_ms": ms, "step_ms_per_seed": ms / args.seeds, "compile_s": c_s,
            "runs_s": runs, "batch_size": cfg.batch_size, "num_steps": cfg.num_steps,
            "total_s_estimate": ms * cfg.num_steps / 1e3,
            "hlo": _kernel_counts(scan, state, ds, keys, args.steps)}
        print(f"{name}: {ms:.3f} ms/step at {args.seeds} seed(s), batch {cfg.batch_size} "
              f"(compile {c_s:.1f} s); {cfg.num_steps} steps ~ {ms * cfg.num_steps / 1e3:.0f} s",
              flush=True)
    if args.out:
        write_json(args.out, record)
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
