"""Run the paper's locomotion suite (tasks x variants, seeds together) and tabulate it.

    python -m experiments.suite run [--tasks table1|T1,T2] [--variants q,geq] [--seeds 3] [--seed 0]
        [--seed-runs 0,1,2] [--profile paper] [--root runs/suite] [--export OUT.tar.gz]
        [--wall-budget SECONDS] [--algos qgdp,iql,dql,idql,td3bc,bc] [--joint-eval]
    python -m experiments.suite report [--root runs/suite] [--profile paper]
        [--out docs/results/locomotion_table.md]

``run`` calls ``experiments.train`` once per (task, variant) with the run folder
ROOT/TASK/VARIANT/PROFILE-seedsN[-seedS] (the N seeds vmapped in one program, split from base
seed S, default 0), or with ``--seed-runs`` once per (task, variant, listed seed) as a 1-seed
run in ROOT/TASK/VARIANT/PROFILE-seedS (docs/results/locomotion.md gives each run's time);
``experiments/device_suite.sh`` resumes runs over several calls of bounded wall time on one
machine. ``report`` pools the seeds of all runs of a (task, variant). An interrupted suite
resumes where it stopped and finished runs are skipped. ``--export`` packs the light files of
every finished run (no checkpoints) into one tar.gz after each run, so a call that is cut still
returns what finished.
``--wall-budget`` starts no new run after that many seconds. ``report`` writes the Table 1 and
Table 4 analogs (``qgdp_jax.runs.report``) with the paper's numbers beside them, and the Table 1
analog as a bar chart (OUT.png beside ``--out OUT.md``, else ROOT/table1.png).
``--algos`` adds baselines (docs/baselines.md), one run per (task, baseline) in
ROOT/TASK/ALGO/... (``qgdp``, the default, stands for the ``--variants``); ``--shared`` is
handed to the runs of the first of ``--variants`` only (qGDP-Q in ``q,geq``): one set of
shared-parts baselines per task, each from one qGDP run. ``--joint-eval`` trains a task's
baselines first, with ``--defer-eval``, and scores them in the task's first qGDP run's rollout
(``--joint-with``), beside its grid and shared-parts baselines: one rollout and one compile per
task instead of one per method; baselines with no qGDP run to join are scored together after
the task's runs.
"""

from __future__ import annotations

import os
import sys
import tarfile
import time
from typing import NamedTuple

from experiments.common import (ArgumentParser, UserError, at_least, atomic_open, choice_list,
                                cli_main, exit_status, finite_positive, output_dir, output_file,
                                read_json, write_json, write_text)

LIGHT = ("summary.json", "config.json", "metrics.jsonl", "report.md", "losses.png",
         "grid/grid.json", "grid/heatmap.png", "grid/score_vs_q.png",
         *(f"shared/{n}/{f}" for n in ("diffusion_bc", "idql_qgdp", "iql_awr")
           for f in ("result.json", "grid/grid.json", "metrics.jsonl")))
# the paper's tables (copied from the project's reference folder into the package)
PAPER = os.path.join(os.path.dirname(__import__("qgdp_jax").__file__), "assets",
                     "paper_results.json")


def _tasks(spec: str) -> list[str]:
    from qgdp_jax.runs.report import ANTMAZE_TASKS, TABLE1_TASKS
    named = {"table1": TABLE1_TASKS, "antmaze": ANTMAZE_TASKS}
    return list(named[spec]) if spec in named else [t for t in spec.split(",") if t]


def _export(root: str, path: str) -> None:
    from experiments import baselines
    with atomic_open(path, "wb") as out, tarfile.open(fileobj=out, mode="w:gz") as tar:
        for dirpath, _, files in os.walk(root):
            if "summary.json" not in files or baselines.is_pending(dirpath):
                continue  # unfinished, or trained and waiting for its evaluation
            for name in LIGHT:
                f = os.path.join(dirpath, name)
                if os.path.exists(f):
                    tar.add(f, arcname=os.path.relpath(f, root))


# train's flags that the suite sets itself for every run
SUITE_FLAGS = ("--task", "--variant", "--algo", "--shared", "--seeds", "--seed", "--profile",
               "--run-dir")


def _plan(a) -> list["Run"]:
    """Every run of the suite as (what, run folder, train's argv), after checking every flag,
    every name and each pending run's train command line (``train.validate``: overrides,
    dataset file, run folder), so that a bad value is refused before the first run starts."""
    from experiments import train
    from qgdp_jax import envs
    from qgdp_jax.config import VARIANTS
    tasks = _tasks(a.tasks)
    if not tasks:
        raise UserError(f"--tasks wants 'table1' or a comma list of tasks, got {a.tasks!r}")
    for t in tasks:
        envs.get_task(t)  # every name checked before anything runs
    variants = choice_list(a.variants, "--variants", VARIANTS)
    if a.seed_runs is not None and (a.seeds is not None or a.seed is not None):
        raise UserError("--seed-runs gives one 1-seed run per listed seed; it takes no --seeds "
                        "or --seed")
    if a.seed_runs is not None:
        try:
            seed_runs = [int(x) for x in a.seed_runs.split(",") if x != ""]
        except ValueError:
            seed_runs = []
        if not seed_runs or min(seed_runs) < 0 or len(set(seed_runs)) < len(seed_runs):
            raise UserError(f"--seed-runs wants distinct seeds >= 0 like 0,1,2, got "
                            f"{a.seed_runs!r}")
        # (folder, --seeds, --seed): one 1-seed run per listed seed
        layouts = [(f"{a.profile}-seed{s}", 1, s) for s in seed_runs]
    else:  # the base seed names the folder unless it is 0 (older folders keep their names)
        a.seeds = 3 if a.seeds is None else at_least(a.seeds, 1, "--seeds")
        a.seed = 0 if a.seed is None else at_least(a.seed, 0, "--seed")
        layouts = [(f"{a.profile}-seeds{a.seeds}" + (f"-seed{a.seed}" if a.seed else ""),
                    a.seeds, a.seed)]
    finite_positive(a.wall_budget, "--wall-budget")
    clash = [x for x in a.train_args if x.split("=", 1)[0] in SUITE_FLAGS]
    if clash:
        raise UserError(f"{', '.join(clash)} after --: the suite sets train's "
                        f"{', '.join(SUITE_FLAGS)} for each run; use its own --tasks, "
                        "--variants, --algos, --shared, --seeds, --seed, --profile, --root")
    from qgdp_jax import agents
    algos = choice_list(a.algos, "--algos", agents.ALGOS)
    output_dir(a.root, "--root")
    if a.export:
        output_file(a.export, "--export")
    # (folder name, train arguments): qGDP's variants, then each baseline
    # the shared-parts baselines from the first variant's run only: a second set (from the
    # GeQ run) would cost its training and rollout again and is another parent's model
    shared = ["--shared", a.shared] if a.shared else []
    methods = [(v, ["--variant", v, *(shared if i == 0 else [])])
               for i, v in enumerate(variants if "qgdp" in algos else [])]
    methods += [(x, ["--algo", x]) for x in algos if x != "qgdp"]
    if a.joint_eval and any(x.split("=", 1)[0] in ("--no-eval", "--defer-eval", "--joint-with")
                            for x in a.train_args):
        raise UserError("--joint-eval sets --defer-eval and --joint-with itself; no "
                        "--no-eval, --defer-eval or --joint-with after --")
    runs = []
    for task in tasks:
        task_runs = []
        for variant, method_args in methods:
            for folder, n_seeds, seed in layouts:
                run_dir = os.path.join(a.root, task, variant, folder)
                argv = ["--task", task, *method_args, "--seeds", str(n_seeds),
                        "--seed", str(seed), "--profile", a.profile,
                        "--run-dir", run_dir] + a.train_args
                baseline = "--algo" in method_args
                if not baseline and not os.path.exists(
                        os.path.join(run_dir, "summary.json")):  # a baseline checks its own
                    train.validate(train._parser().parse_args(argv))
                task_runs.append(Run(f"{task} {variant} {folder}", run_dir, argv, task,
                                     baseline, seed))
        # --joint-eval: a task's baselines train first, to be scored in its qGDP run's rollout
        runs += sorted(task_runs, key=lambda r: not r.baseline) if a.joint_eval else task_runs
    return runs


class Run(NamedTuple):
    """One run of the suite: a label, its folder, train's argv; its task, whether it is a
    baseline, its base (evaluation) seed."""

    what: str
    run_dir: str
    argv: list
    task: str
    baseline: bool
    seed: int


def run(a) -> int:
    from experiments import baselines, train
    runs = _plan(a)
    t0 = time.time()
    for i, r in enumerate(runs):
        last_of_task = i + 1 == len(runs) or runs[i + 1].task != r.task
        if baselines.is_pending(r.run_dir):
            print(f"[suite] {r.what}: trained (--defer-eval), its evaluation waits"
                  + ("" if a.joint_eval else " for a --joint-eval suite"), flush=True)
        elif os.path.exists(os.path.join(r.run_dir, "summary.json")):
            print(f"[suite] {r.what}: done, skipped", flush=True)
        elif a.wall_budget and time.time() - t0 > a.wall_budget:
            print(f"[suite] wall budget {a.wall_budget:.0f} s spent; stopping before "
                  f"{r.what}", flush=True)
            return 0
        else:
            argv = list(r.argv)
            if a.joint_eval and r.baseline:
                argv.append("--defer-eval")
            elif a.joint_eval:  # the task's waiting baselines join this run's rollout
                waiting = _waiting(runs, r.task, r.seed)
                argv += ["--joint-with", ",".join(waiting)] if waiting else []
            print(f"[suite] {r.what}: python -m experiments.train {' '.join(argv)}", flush=True)
            rc = train.main(argv)
            if rc:
                if rc != 2:  # exit 2: train's own line on stderr already says what was wrong
                    print(f"[suite] {r.what} failed (exit {rc})", file=sys.stderr)
                return rc
            if a.export:
                _export(a.root, a.export)
        if a.joint_eval and last_of_task:  # waiting baselines without a qGDP run to join
            for seed in sorted({x.seed for x in runs if x.task == r.task}):
                waiting = _waiting(runs, r.task, seed)
                if waiting:
                    print(f"[suite] {r.task}: scoring {', '.join(waiting)} in one rollout",
                          flush=True)
                    baselines.evaluate_pending(waiting, _profile(a.profile))
                    if a.export:
                        _export(a.root, a.export)
    return 0


def _waiting(runs, task: str, seed: int) -> list[str]:
    """The folders of the task's baseline runs of this base seed that wait for their
    evaluation (trained with --defer-eval)."""
    from experiments import baselines
    return [r.run_dir for r in runs
            if r.baseline and r.task == task and r.seed == seed and baselines.is_pending(r.run_dir)]


def _profile(name: str):
    from qgdp_jax.runs import training
    return training.get_profile(name)


def report(a) -> int:
    from qgdp_jax.runs import report as rp
    rows = [r for r in rp.collect(a.root) if a.profile in (None, r["profile"])]
    if not rows:
        raise UserError(f"no finished runs under {a.root}"
                        + (f" with profile {a.profile}" if a.profile else ""))
    # the package's copy of the paper's tables may be left out of an install; a given file not
    paper = read_json(a.paper, "--paper") if a.paper != PAPER or os.path.exists(PAPER) else {}
    if not isinstance(paper, dict):
        raise UserError(f"--paper {a.paper}: expected a JSON object of the paper's tables")
    # the figure sits beside the tables (OUT.md -> OUT.png), or in ROOT without --out
    png = os.path.splitext(a.out)[0] + ".png" if a.out else os.path.join(a.root, "table1.png")
    output_dir(a.root, "--root")
    if a.out:
        output_file(a.out, "--out")
        output_file(png, "--out")
    ant_rows = [r for r in rows if r["task"].startswith("antmaze-")]
    loc_rows = [r for r in rows if not r["task"].startswith("antmaze-")]
    ant_png = os.path.splitext(png)[0] + "_antmaze.png"
    methods_png = os.path.splitext(png)[0] + "_methods.png"
    if a.out:
        for extra in (ant_png, methods_png):
            output_file(extra, "--out")
    t1 = paper.get("table1_diffusion_methods")
    try:
        text = ""
        if loc_rows:
            text += ("## Table 1 analog (normalized score, oracle / held-out pair per seed, "
                     "mean ± std over seeds; seeds in brackets)\n\n" + rp.table1(loc_rows, t1)
                     + f"\n\n![Table 1 analog]({os.path.basename(png)})\n\n")
        if ant_rows:
            text += ("## Table 1 analog, AntMaze (100 x success rate; the oracle pair per seed, "
                     "then the pooled oracle and held-out pairs on 100 fresh episodes per seed; "
                     "mean ± std over seeds, seeds in brackets)\n\n"
                     + rp.table1(ant_rows, t1, rp.ANTMAZE_TASKS, rp.ANTMAZE_COLUMNS)
                     + f"\n\n![Table 1 analog, AntMaze]({os.path.basename(ant_png)})\n\n")
        text += ("## Table 4 analog (runtime)\n\n"
                 + rp.runtime(rows, paper.get("table4_runtime")) + "\n")
        methods = [m for m in rp.method_rows(a.root) if a.profile in (None, m["profile"])]
        with_baselines = any(not m["method"].startswith("qgdp-") for m in methods)
        if with_baselines:
            text += ("\n## Baselines beside qGDP (same data, evaluation seeds and episodes; "
                     "oracle / held-out per seed, mean ± std over seeds; docs/baselines.md)\n\n"
                     + rp.methods_table(methods, t1)
                     + f"\n\n![all methods]({os.path.basename(methods_png)})\n"
                     + "\n## Does qGDP beat each baseline here? (gap = qGDP minus the other, "
                       "means over seeds; spread = the two std over seeds added; the verdict "
                       "reads the held-out gap)\n\n" + rp.verdicts_table(methods) + "\n")
    except ValueError as e:  # mixed profiles or datasets in one table
        raise UserError(str(e)) from None
    write_json(os.path.join(a.root, "rows.json"), rows, indent=1)
    if loc_rows:
        rp.plot_table1(loc_rows, png, t1)
    if ant_rows:
        rp.plot_table1(ant_rows, ant_png, t1, tasks=rp.ANTMAZE_TASKS)
    if with_baselines:
        rp.plot_methods(methods, methods_png)
    if a.out:
        write_text(a.out, text)
    print(text)
    return 0


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(prog="python -m experiments.suite", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--tasks", default="table1",
                   help="'table1' (the 9 locomotion tasks), 'antmaze' (the 6 "
                        "AntMaze tasks) or a comma list")
    r.add_argument("--variants", default="q,geq")
    r.add_argument("--algos", default="qgdp",
                   help="qgdp (its --variants) and/or baselines: bc, iql, td3bc, dql, idql, "
                        "idql_pub")
    r.add_argument("--shared", default=None, metavar="NAMES",
                   help="the first variant's qGDP runs also score diffusion_bc,idql_qgdp,"
                        "iql_awr from their parts")
    r.add_argument("--seeds", type=int, default=None, help="seeds vmapped in one run (3)")
    r.add_argument("--seed", type=int, default=None,
                   help="base seed of the vmapped run, 0 (its seeds are split from this key)")
    r.add_argument("--seed-runs", default=None, metavar="S1,S2",
                   help="instead: one 1-seed run per listed seed (PROFILE-seedS folders)")
    r.add_argument("--profile", default="paper")
    r.add_argument("--root", default="runs/suite")
    r.add_argument("--export", default=None, help="tar.gz of the finished runs' light files")
    r.add_argument("--wall-budget", type=float, default=None)
    r.add_argument("--joint-eval", action="store_true",
                   help="per task: the baselines train first (--defer-eval) and are scored in "
                        "the qGDP run's rollout (--joint-with); without one, together")
    r.add_argument("train_args", nargs="*", help="passed on to experiments.train (after --)")
    q = sub.add_parser("report")
    q.add_argument("--root", default="runs/suite")
    q.add_argument("--out", default=None)
    q.add_argument("--profile", default=None, help="only runs of this profile")
    q.add_argument("--paper", default=PAPER)
    a = p.parse_args(argv)
    return run(a) if a.cmd == "run" else report(a)


if __name__ == "__main__":
    sys.exit(exit_status(main()))
