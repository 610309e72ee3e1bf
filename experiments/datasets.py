"""Build and inspect the MJX D4RL-protocol datasets, or inspect real D4RL/Minari data.

    python -m experiments.datasets build TASK [--recipe v1|v2] [--seed 0] [--data-dir DIR] [--force]
    python -m experiments.datasets info TASK [--recipe v2] [--no-build]   # prints JSON
    python -m experiments.datasets export TASK --recipe v2 --d4rl-out FILE.hdf5
    python -m experiments.datasets info --d4rl hopper-medium-v2  # a real D4RL hdf5 (name or path)
    python -m experiments.datasets info --minari mujoco/hopper/medium-v0

TASK is ENV-KIND, ENV in {hopper, walker2d, halfcheetah} (v2 also ant), KIND in {random,
medium, medium-replay, medium-expert, expert}, or an AntMaze task (antmaze-umaze,
antmaze-umaze-diverse, antmaze-{medium,large}-{play,diverse}; recipe v1 only, see
docs/antmaze.md). Datasets are cached under $QGDP_DATA_DIR (default ~/.cache/qgdp_jax): v1 and
AntMaze as D4RL hdf5, v2 as Minari datasets under DIR/minari
(``MINARI_DATASETS_PATH=DIR/minari`` then ``minari.load_dataset("mjx/hopper/medium-v2")``).
A v2 build that does not reproduce the sha256 committed in assets/recipes/v2.json is refused
(exit 2, nothing written) unless --accept-sha256-mismatch. On CPU, XLA is capped to AVX2
(``--xla_cpu_max_isa=AVX2`` in XLA_FLAGS, set here before JAX starts) so the bytes are the
same on every x86 machine with AVX2. Errors print one line and exit with status 2.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time

from experiments.common import (ArgumentParser, UserError, at_least, cli_main, exit_status,
                                output_dir, output_file, read_json, write_json)
from qgdp_jax import envs
from qgdp_jax.envs import antmaze
from qgdp_jax.data import recipes
from qgdp_jax.data import d4rl_io, episode_returns
from qgdp_jax.data import generated as datasets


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
                      "walker2d": ("-", "1093"), "ant": ("-", "-")},
    "antmaze": ("1M", "1000"),   # 999 episodes of 1001 steps and a 1-step one
}


def report(stats_json: str) -> str:
    """A markdown table of ``info`` results (a JSON list) beside D4RL's counts."""
    rows = read_json(stats_json, "report")
    try:
        return _report_table(rows)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise UserError(f"report {stats_json}: not a list of `info` results ({type(e).__name__}: "
                        f"{e}); write one with `info TASK ... --json-out FILE`") from None


def _report_table(rows) -> str:
    marked = False
    out = ["| task | transitions | episodes (complete) | terminals | return mean ± std "
           "(complete) | min | max | normalized | build s | D4RL transitions | D4RL episodes |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        if r["task"].startswith("antmaze-"):
            env, kind, d = "antmaze", "antmaze", D4RL_COUNTS["antmaze"]
        else:
            spec = envs.get_task(r["task"])
            env, kind = spec.env, spec.kind
            d = D4RL_COUNTS[kind]
            d = d[env] if isinstance(d, dict) else d
        ns = "-" if r.get("normalized_score") is None else f"{r['normalized_score']:.1f}"
        late = None if ns != "-" or env == "antmaze" else _normalized_now(r)
        if late is not None:   # measured before its env's references were committed
            ns, marked = f"{late:.1f}†", True
        bs = r.get("build_seconds")
        bs = "-" if bs is None else ("concat" if kind == "medium-expert" else f"{bs:.0f}")
        out.append(f"| {r['task']} | {r['transitions']:,} | {r['episodes']:,} "
                   f"({r.get('complete_episodes', r['episodes']):,}) | {r['terminals']:,} | "
                   f"{r.get('complete_mean_return', r['mean_return']):.1f} ± "
                   f"{r.get('complete_std_return', r['std_return']):.1f} | {r['min_return']:.1f} | "
                   f"{r['max_return']:.1f} | {ns} | {bs} | {d[0]} | {d[1]} |")
    if marked:
        out.append("\n† normalized here with the references committed now: the `info` was "
                   "written before they were")
    return "\n".join(out)


def _normalized_now(row: dict) -> float | None:
    """The normalized score of an ``info`` row's complete-episode mean return under its
    recipe's references as committed now (None where there are none yet, or the row names
    no recipe: which references apply is then unknown)."""
    from qgdp_jax.data import generated
    if not row.get("recipe"):
        return None
    return generated.normalized_return(
        row["task"], row.get("complete_mean_return", row["mean_return"]), row["recipe"])


def check_task(task: str, recipe: str | None) -> None:
    """``task`` names a generated set of ``recipe`` (EnvError / DataError, one line)."""
    if antmaze.is_task(task):
        datasets.task_recipe(task, recipe)   # AntMaze: recipe v1 only
        return
    envs.parse_task(task)


def _validate(a) -> None:
    """Every flag, task name, input file and output path checked before anything is built or
    written (replay-check, record-sha256 and export too)."""
    if a.cmd == "record-sha256":
        rows = read_json(a.stats_json, "record-sha256")
        a.rows = rows if isinstance(rows, list) else [rows]
        recipe_file = a.recipe_file or recipes.recipe_path("v2")
        read_json(recipe_file, "--recipe-file")
        output_file(recipe_file, "--recipe-file")
        return
    at_least(a.seed, 0, "--seed")
    if a.cmd == "replay-check":
        check_task(a.task, "v2")
        if envs.parse_task(a.task)[1] != "medium-replay":
            raise UserError(f"replay-check: {a.task} is not a medium-replay task")
        for step in a.totals_from or ():
            at_least(step, 0, "--totals-from")
        return
    at_least(a.num_envs, 1, "--num-envs")
    at_least(a.transitions, 1, "--transitions")
    tasks = a.task if a.cmd == "info" else [a.task]
    for t in tasks:
        check_task(t, a.recipe)
    if a.cmd == "export":
        if not a.d4rl_out and not a.minari:
            raise UserError("export needs --d4rl-out FILE or --minari")
        if a.minari and recipes.check_recipe(a.recipe) != "v1":
            raise UserError("--minari exports v1 sets (v2 sets are Minari datasets already)")
        if a.minari and antmaze.is_task(a.task):
            raise UserError(f"--minari: {a.task} is an AntMaze task; export it with --d4rl-out")
        if a.d4rl_out:
            output_file(a.d4rl_out, "--d4rl-out")
        if a.minari:
            output_dir(datasets.minari_root(a.data_dir),
                       "--data-dir" if a.data_dir else "QGDP_DATA_DIR")
        return
    if a.cmd == "info":
        sources = [x for x in (a.task, a.d4rl, a.minari) if x]
        if not sources:
            raise UserError("info needs TASK, --d4rl or --minari")
        if len(sources) > 1:
            raise UserError("info takes one of TASK..., --d4rl or --minari, not several")
        if a.json_out:
            output_file(a.json_out, "--json-out")
    if a.cmd == "build" or (a.cmd == "info" and a.task and not a.no_build):
        output_dir(datasets.data_dir(a.data_dir), "--data-dir" if a.data_dir else "QGDP_DATA_DIR")


def _built_info(a, task: str, kw: dict) -> dict:
    """``datasets.info`` of ``task``, building it if missing (unless --no-build), with the
    build's progress on stderr: stdout is the JSON."""
    with contextlib.redirect_stdout(sys.stderr):
        return datasets.info(task, a.seed, a.data_dir, build_missing=not a.no_build,
                             verbose=True, **kw)


@cli_main
def main(argv=None) -> int:
    recipes.pin_cpu_isa(strict=False)  # before anything starts JAX: XLA reads its flags once
    recipes.pin_gpu_determinism(strict=False)  # same bytes on every run of a GPU build
    p = ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="generate TASK into the cache")
    i = sub.add_parser("info", help="print JSON statistics")
    x = sub.add_parser("export", help="write a built TASK as D4RL hdf5 (or v1 as Minari)")
    for q in (b, i, x):
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--data-dir", default=None)
        q.add_argument("--recipe", choices=recipes.RECIPES, default=None,
                       help=f"v1: brax MJX physics, D4RL hdf5; v2: Gymnasium-v5 physics, Minari "
                            f"(default {recipes.DEFAULT_RECIPE}; AntMaze tasks: v1)")
    for q in (b, i):
        q.add_argument("--accept-sha256-mismatch", action="store_true",
                       help="v2: keep a build whose sha256 differs from the committed recipe's")
    b.add_argument("task")
    b.add_argument("--force", action="store_true")
    x.add_argument("task")
    x.add_argument("--d4rl-out", help="D4RL-schema hdf5 file to write")
    x.add_argument("--minari", action="store_true",
                   help="v1 only: also write it as Minari dataset mjx-v1/ENV/KIND-v1")
    for q in (b, i, x):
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
    rc = sub.add_parser("replay-check", help="v2 medium-replay: regenerated episode returns per "
                                             "snapshot interval against the training curve")
    rc.add_argument("task")
    rc.add_argument("--seed", type=int, default=0)
    rc.add_argument("--data-dir", default=None)
    rc.add_argument("--totals-from", type=int, nargs="+", default=None, metavar="ENV_STEP",
                    help="also the episodes pooled from each of these env steps on: prints "
                         "{intervals, totals}")
    rs = sub.add_parser("record-sha256", help="commit the sha256 of v2 sets (an info "
                                              "--recipe v2 --json-out file) into the recipe")
    rs.add_argument("stats_json")
    rs.add_argument("--recipe-file", default=None, help="default: the package's v2.json")
    a = p.parse_args(argv)
    if a.cmd == "report":
        print(report(a.stats_json))
        return 0
    _validate(a)
    if a.cmd == "replay-check":
        rows = datasets.replay_vs_curve(a.task, a.seed, a.data_dir)
        if a.totals_from is not None:
            rows = {"intervals": rows,
                    "totals": [datasets.replay_totals(rows, s) for s in a.totals_from]}
        print(json.dumps(rows, indent=1))
        return 0
    if a.cmd == "record-sha256":
        table = recipes.record_sha256(a.rows, a.recipe_file)
        print(f"{sum(len(v) for v in table['sha256'].values())} digests in the recipe")
        return 0
    kw = dict(recipe=a.recipe, transitions=a.transitions, num_envs=a.num_envs)
    if a.cmd == "export":
        ekw = dict(transitions=a.transitions, num_envs=a.num_envs)
        if a.d4rl_out:
            digest = datasets.export_d4rl(a.task, a.d4rl_out, a.seed, a.data_dir, a.recipe, **ekw)
            print(f"wrote {a.d4rl_out} (sha256 {digest})")
        if a.minari:
            print(f"wrote {datasets.export_minari(a.task, a.seed, a.data_dir, **ekw)}")
        return 0
    if recipes.check_recipe(a.recipe) == "v2":
        kw["accept_mismatch"] = a.accept_sha256_mismatch
    if a.cmd == "build":
        t0 = time.time()
        path = datasets.build(a.task, a.seed, a.data_dir, force=a.force, verbose=True, **kw)
        if datasets.task_recipe(a.task, a.recipe) == "v1":
            datasets.verify(path)
        else:
            datasets.load_arrays(a.task, a.seed, a.data_dir, build_missing=False, **kw)
        print(f"built {path} in {time.time() - t0:.1f}s")
        return 0
    if a.d4rl or a.minari:
        out = _real_info(a)
    elif len(a.task) == 1:
        out = _built_info(a, a.task[0], kw)
        if a.json_out:
            write_json(a.json_out, [out], indent=1)
    else:
        out = []
        for t in a.task:
            t0 = time.time()
            out.append(_built_info(a, t, kw))
            out[-1]["info_seconds"] = round(time.time() - t0, 2)
            print(json.dumps(out[-1]), flush=True)
            if a.json_out:
                write_json(a.json_out, out, indent=1)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
