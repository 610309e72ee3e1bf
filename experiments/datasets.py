"""Build and inspect the MJX D4RL-protocol datasets, or inspect real D4RL/Minari data.

    python -m experiments.datasets build TASK [--seed 0] [--data-dir DIR] [--force]
    python -m experiments.datasets info TASK [--no-build]        # prints JSON
    python -m experiments.datasets info --d4rl hopper-medium-v2  # a real D4RL hdf5 (name or path)
    python -m experiments.datasets info --minari mujoco/hopper/medium-v0

TASK is ENV-KIND, ENV in {hopper, walker2d, halfcheetah}, KIND in {random, medium,
medium-replay, medium-expert, expert}. Datasets are cached under $QGDP_DATA_DIR
(default ~/.cache/qgdp_jax). Errors print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from experiments.common import write_json
from qgdp_jax import envs
from qgdp_jax.data import d4rl_io
from qgdp_jax.data import generated as datasets
from qgdp_jax.data import DataError, episode_returns


def _real_info(args) -> dict:
    import numpy as np
    if args.d4rl:
        ds, ends = d4rl_io.load_d4rl(args.d4rl)
        name, ref = args.d4rl, "d4rl"
    else:
        ds, ends = d4rl_io.load_minari(args.minari)
        name, ref = args.minari, "d4rl"
    ret = episode_returns(np.asarray(ds.rewards), ends)
    out = dict(source=name, transitions=ds.size, episodes=int(ends.sum()),
               mean_return=float(ret.mean()), min_return=float(ret.min()),
               max_return=float(ret.max()))
    env = next((e for e in envs.ENVS if e in name.lower().replace("_", "")), None)
    if env:
        out["normalized_score_d4rl"] = float(envs.normalized_score(env, ret.mean(), ref))
    return out



# D4RL's sizes, from its protocol (shared/reference/d4rl_reference.json): transitions, episodes
D4RL_COUNTS = {
    "random": ("1M", "-"), "medium": ("1M", "-"), "expert": ("1M", "-"),
    "medium-expert": ("2M", "-"),
    "medium-replay": {"halfcheetah": ("202k", "202"), "hopper": ("-", "2041"),
                      "walker2d": ("-", "1093")},
}


def report(stats_json: str) -> str:
    """A markdown table of ``info`` results (a JSON list) beside D4RL's counts."""
    with open(stats_json) as f:
        rows = json.load(f)
    out = ["| task | transitions | episodes (complete) | terminals | return mean ± std "
           "(complete) | min | max | normalized | build s | D4RL transitions | D4RL episodes |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        spec = envs.get_task(r["task"])
        env, kind = spec.env, spec.kind
        d = D4RL_COUNTS[kind]
        d = d[env] if isinstance(d, dict) else d
        ns = "-" if r.get("normalized_score") is None else f"{r['normalized_score']:.1f}"
        bs = r.get("build_seconds")
        bs = "-" if bs is None else ("concat" if kind == "medium-expert" else f"{bs:.0f}")
        out.append(f"| {r['task']} | {r['transitions']:,} | {r['episodes']:,} "
                   f"({r.get('complete_episodes', r['episodes']):,}) | {r['terminals']:,} | "
                   f"{r.get('complete_mean_return', r['mean_return']):.1f} ± "
                   f"{r.get('complete_std_return', r['std_return']):.1f} | {r['min_return']:.1f} | "
                   f"{r['max_return']:.1f} | {ns} | {bs} | {d[0]} | {d[1]} |")
    return "\n".join(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="generate TASK into the cache")
    i = sub.add_parser("info", help="print JSON statistics")
    for q in (b, i):
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--data-dir", default=None)
    b.add_argument("task")
    b.add_argument("--force", action="store_true")
    for q in (b, i):
        q.add_argument("--num-envs", type=int, default=None,
                       help="parallel envs for random/medium/expert (default: 1000 on a GPU, "
                            "100 on CPU; medium-replay: the SAC run's)")
        q.add_argument("--transitions", type=int, default=1_000_000,
                       help="size of random/medium/expert (the protocol's 1M by default)")
    i.add_argument("task", nargs="*", help="one or more tasks")
    i.add_argument("--json-out", help="also write the results (a JSON list) here, after each task")
    i.add_argument("--no-build", action="store_true", help="fail instead of building")
    i.add_argument("--d4rl", help="a D4RL hdf5 path or task name (see d4rl_io.d4rl_default_path)")
    i.add_argument("--minari", help="a local Minari dataset id")
    r = sub.add_parser("report", help="markdown table of an info --json-out file")
    r.add_argument("stats_json")
    a = p.parse_args(argv)
    if a.cmd == "report":
        print(report(a.stats_json))
        return 0
    try:
        if a.cmd == "build":
            t0 = time.time()
            path = datasets.build(a.task, a.seed, a.data_dir, force=a.force,
                                  num_envs=a.num_envs, transitions=a.transitions, verbose=True)
            datasets.verify(path)
            print(f"built {path} in {time.time() - t0:.1f}s")
        else:
            if a.d4rl or a.minari:
                out = _real_info(a)
            elif len(a.task) == 1:
                out = datasets.info(a.task[0], a.seed, a.data_dir, build_missing=not a.no_build,
                                     transitions=a.transitions, num_envs=a.num_envs)
            elif a.task:
                out = []
                for t in a.task:
                    t0 = time.time()
                    out.append(datasets.info(t, a.seed, a.data_dir, build_missing=not a.no_build,
                                     transitions=a.transitions, num_envs=a.num_envs))
                    out[-1]["info_seconds"] = round(time.time() - t0, 2)
                    print(json.dumps(out[-1]), flush=True)
                    if a.json_out:
                        write_json(a.json_out, out, indent=1)
            else:
                p.error("info needs TASK, --d4rl or --minari")
            print(json.dumps(out, indent=1))
    except (d4rl_io.DatasetNotFoundError, DataError, envs.EnvError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
