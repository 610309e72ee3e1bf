"""End-to-end qGDP training: dataset -> critic + quantile phase -> labels -> diffusion phase ->
checkpoints -> grid evaluation -> a run folder with config, metrics, plots and report.md.

    python -m experiments.train --task walker2d-medium-replay [--variant q|geq] [--seeds N]
        [--profile paper|cpu|tiny] [--seed S] [--dataset generated|PATH.hdf5|minari:ID]
        [--run-dir DIR] [--algo qgdp|bc|iql|td3bc|dql|idql] [--recipe v2|v1]
        [--shared diffusion_bc,idql_qgdp,iql_awr] [--defer-eval] [--joint-with RUN_DIRS]

``--algo`` trains a baseline instead (docs/baselines.md; folder runs/TASK/ALGO/...);
``--shared`` adds the baselines built from the qGDP run's own parts, scored with its seeds;
``--defer-eval`` trains a baseline only, and a qGDP run's ``--joint-with`` scores such runs in
its own rollout.
Generated data is scored in the physics it came from: v2 (the default recipe) in the
Gymnasium-v5 port with its ``mjx_v2`` references, v1 in brax's MJX envs (``mjx``).

The run folder is runs/TASK/VARIANT/PROFILE-seedsN-seedS unless --run-dir is given, so rerunning
the same command after an interrupt (Ctrl-C, kill -9) resumes from the newest checkpoint there and
ends with the same final metrics as an uninterrupted run. Bad input gives one line on stderr and
exit code 2; a non-finite loss stops with exit code 3 and keeps the earlier checkpoints.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, NamedTuple

from experiments.common import (ArgumentParser, UserError, at_least, cli_main, input_file,
                                output_dir, write_json, write_text)


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m experiments.train", description=__doc__.split("\n")[0])
    p.add_argument("--task", default="hopper-medium-replay", help="D4RL-style task name")
    p.add_argument("--variant", default="q", help="q (qGDP-Q, eq. 12) or geq (qGDP-GeQ, eq. 13)")
    p.add_argument("--algo", default="qgdp",
                   help="qgdp, or a baseline: bc, iql, td3bc, dql, idql, idql_pub "
                        "(docs/baselines.md)")
    p.add_argument("--shared", default=None, metavar="NAMES",
                   help="qGDP only: also score diffusion_bc, idql_qgdp, iql_awr (comma list) "
                        "from this run's parts")
    p.add_argument("--seeds", type=int, default=1,
                   help="seeds trained together in one program (vmapped, or folded with "
                        "--override seed_batching=fold, the paper profile's default)")
    p.add_argument("--seed", type=int, default=0, help="base random seed")
    p.add_argument("--profile", default="cpu", help="paper | cpu | tiny")
    p.add_argument("--dataset", default="generated",
                   help="'generated' (MJX-D4RL, built on first use), a D4RL .hdf5 path, "
                        "or minari:ID")
    p.add_argument("--data-seed", type=int, default=0, help="seed of the generated dataset")
    p.add_argument("--recipe", default=None,
                   help="recipe of the generated dataset: v2 (Gymnasium-v5 physics, the "
                        "default) or v1 (brax's MJX envs, the earlier results'); AntMaze: v1")
    p.add_argument("--run-dir", default=None, help="output folder (default runs/TASK/VARIANT/...)")
    p.add_argument("--no-eval", action="store_true", help="skip the grid evaluation")
    p.add_argument("--defer-eval", action="store_true",
                   help="a baseline: train only; its evaluation waits for a qGDP run's "
                        "--joint-with (or the suite's --joint-eval)")
    p.add_argument("--joint-with", default=None, metavar="RUN_DIRS",
                   help="qGDP: also score these --defer-eval baseline runs (comma list) in "
                        "this run's evaluation rollout")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--stop-after", type=int, default=None, help=argparse.SUPPRESS)  # resume tests
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="override a QGDPConfig field, e.g. --override critic_steps=1000")
    return p


def _parse_override(items, cfg_fields):
    out = {}
    for item in items:
        if "=" not in item:
            raise UserError(f"--override expects KEY=VALUE (a QGDPConfig field), got {item!r}")
        k, v = item.split("=", 1)
        if k == "variant":
            raise UserError(f"--override {item}: set the variant with --variant q|geq (it also "
                            "names the run folder)")
        if k not in cfg_fields:
            raise UserError(f"--override: unknown config field {k!r}; expected one of "
                            f"{', '.join(sorted(cfg_fields - {'variant'}))}")
        try:  # numbers, booleans, null as JSON; anything else (critic_pass, ...) as text
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v  # QGDPConfig's validation names a bad value in one line
    return out


class Plan(NamedTuple):
    """What a validated command line will do: the env, profile, config and run folder."""

    env_name: str
    profile: Any
    cfg: Any
    run_dir: str
    ckpt_dir: str


def _profile_and_seeds(args):
    """The --profile's ``Profile``, once --seeds and --seed are checked (one-line UserError)."""
    from qgdp_jax.runs import training
    if args.profile not in training.PROFILES:
        raise UserError(f"--profile must be one of {', '.join(sorted(training.PROFILES))}, got "
                        f"{args.profile!r}")
    at_least(args.seeds, 1, "--seeds")
    at_least(args.seed, 0, "--seed")
    return training.get_profile(args.profile)


def validate(args) -> Plan:
    """Check every flag, the override values (QGDPConfig), the dataset's file and the run
    folder (writable; a checkpoint there of the same config and seeds), writing nothing.
    Raises a one-line user error (``experiments.common.user_errors``)."""
    import dataclasses

    from qgdp_jax import envs
    from qgdp_jax.config import VARIANTS, QGDPConfig
    from qgdp_jax.runs import training

    spec = envs.get_task(args.task)
    env_name = spec.env
    if args.variant not in VARIANTS:
        raise UserError(f"--variant must be one of {', '.join(VARIANTS)}, got {args.variant!r}")
    profile = _profile_and_seeds(args)
    at_least(args.data_seed, 0, "--data-seed")
    at_least(args.stop_after, 1, "--stop-after")
    overrides = {"expectile": spec.expectile, **profile.config}  # task tau, then the profile
    overrides.update(_parse_override(args.override,
                                     {f.name for f in dataclasses.fields(QGDPConfig)}))
    cfg = QGDPConfig(variant=args.variant, **overrides)
    data_id = data_source_id(args)
    if args.dataset.startswith("minari:"):
        if not args.dataset[len("minari:"):]:
            raise UserError("--dataset minari:ID needs a Minari dataset id after 'minari:'")
    elif args.dataset != "generated":  # a D4RL file: a path, or a name under D4RL_DATASET_DIR
        from qgdp_jax.data import d4rl_io
        path = args.dataset
        if not (os.path.sep in path or path.endswith(".hdf5")):
            path = d4rl_io.d4rl_default_path(path)
        if not os.path.exists(path):
            raise d4rl_io._d4rl_missing(path)
        input_file(path, "--dataset")

    run_dir = args.run_dir or os.path.join(
        "runs", args.task, args.variant, f"{profile.name}-seeds{args.seeds}-seed{args.seed}")
    output_dir(run_dir, "--run-dir")
    ckpt_dir = os.path.abspath(os.path.join(run_dir, "checkpoints"))
    try:
        training.check_resumable(ckpt_dir, cfg, args.seeds, args.seed, data=data_id)
    except training.TrainingError as e:  # another run's checkpoint: a clashing --run-dir
        raise UserError(str(e)) from None
    return Plan(env_name, profile, cfg, run_dir, ckpt_dir)


def data_source_id(args) -> str:
    """What a run trains on, recorded in its checkpoints so a resume on other data is refused:
    ``generated-v2`` / ``generated-v1`` (the recipe), or the file or Minari id as given.
    Checks --recipe (one line, before anything is read)."""
    from qgdp_jax.data import generated as datasets
    if args.dataset != "generated":
        if args.recipe is not None:
            raise UserError(f"--recipe {args.recipe} names a generated dataset's recipe; "
                            f"--dataset {args.dataset} is a file")
        return args.dataset
    return f"generated-{datasets.task_recipe(args.task, args.recipe)}"


class LoadedData(NamedTuple):
    """A task's data as train uses it. source: a one-line description; backend, reference: the
    evaluation env family ("brax", "gym" or "antmaze") and the references its returns are
    normalized with; behaviour: the data's normalized score (None without references);
    provenance: the generated file's recipe and sha256 ({} for real data); data_id:
    ``data_source_id``."""

    dataset: Any
    episode_ends: Any
    source: str
    backend: str
    reference: str
    behaviour: float | None
    provenance: dict
    data_id: str

    def meta(self, task: str, profile: str) -> dict:
        """The checkpoints' extra meta: what grid_eval and a resume read back."""
        return {"task": task, "backend": self.backend, "reference": self.reference,
                "data": self.data_id, "profile": profile}


def build_dataset(task: str, seed: int, recipe: str) -> None:
    """Build a generated locomotion set with the datasets CLI in a child process: it caps
    XLA's CPU code to AVX2 and turns on deterministic GPU ops before JAX starts (flags XLA
    reads once), so the set has the bytes the recipe's digests name; this process keeps its
    own, faster, flags for training. Its progress shows on stderr; a failed build is one line."""
    import subprocess
    cmd = [sys.executable, "-m", "experiments.datasets", "build", task, "--recipe", recipe,
           "--seed", str(seed)]
    print(f"building {task} ({recipe}, seed {seed}): {' '.join(cmd[1:])}", flush=True)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))   # experiments' parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        x for x in (root, os.environ.get("PYTHONPATH")) if x))
    # on a GPU this process may already hold XLA's preallocated share: the child takes what
    # it needs instead
    env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    rc = subprocess.run(cmd, env=env, stdout=sys.stderr).returncode
    if rc:
        raise UserError(f"building {task} (recipe {recipe}) failed with exit code {rc} (the "
                        f"line above says why); run `python {' '.join(cmd[1:])}` to see it "
                        f"alone")


def _load_data(args, spec) -> LoadedData:
    """The task's dataset, from the generator's cache or a D4RL / Minari file.

    The behaviour score is the normalized mean return of the dataset's episodes; for generated
    data the complete episodes only, as ``experiments.datasets info`` reports it (computed from
    the arrays already read, so the file is read and hashed once)."""
    import numpy as np

    from qgdp_jax import envs
    from qgdp_jax.data import d4rl_io
    from qgdp_jax.data import generated as datasets
    from qgdp_jax.data import DataError, episode_returns

    spec = envs.get_task(spec)

    if args.dataset == "generated":
        recipe = datasets.task_recipe(spec.name, args.recipe)
        if spec.backend != "antmaze" and not datasets.is_built(spec.name, args.data_seed,
                                                                 recipe=recipe):
            build_dataset(spec.name, args.data_seed, recipe)
        raw = datasets.load_arrays(spec.name, seed=args.data_seed, recipe=recipe)
        ds, ends = datasets.from_arrays(spec.name, raw, recipe)
        st = datasets.stats(spec.name, raw, recipe=recipe)
        # AntMaze: the share of the data's episodes that reach the evaluation goal (x 100),
        # on the scale of its success-rate score
        behaviour = (st["behaviour_success"] if spec.backend == "antmaze"
                     else st["normalized_score"])
        backend, reference = datasets.eval_target(spec.name, recipe)
        return LoadedData(ds, ends, f"generated MJX-D4RL {recipe} dataset (seed "
                          f"{args.data_seed})", backend, reference, behaviour,
                          datasets.provenance(spec.name, args.data_seed, recipe=recipe),
                          data_source_id(args))
    # Real data: locomotion is evaluated in the MJX port of Gymnasium v5 (Gymnasium-MuJoCo
    # returns), AntMaze in its own MJX env (D4RL's ant); the file must have that env's dims. The
    # file is read and checked first: the env is built only for a sound file.
    if spec.backend != "antmaze":
        spec = envs.get_task(spec, "gym")
    if args.dataset.startswith("minari:"):
        ds, ends = d4rl_io.load_minari(args.dataset[len("minari:"):])
        source = args.dataset
    else:
        ds, ends = d4rl_io.load_d4rl(args.dataset)
        source = f"D4RL hdf5 {args.dataset}"
    obs_dim, action_dim = spec.obs_dim, spec.action_dim
    if (ds.obs_dim, ds.action_dim) != (obs_dim, action_dim):
        raise DataError(f"{args.dataset}: observation dim {ds.obs_dim}, action dim "
                        f"{ds.action_dim}; {args.task} needs {obs_dim}, {action_dim}")
    try:
        ret = episode_returns(np.asarray(ds.rewards), ends)
        if spec.backend == "antmaze":
            from qgdp_jax.data import antmaze_data
            behaviour = antmaze_data.behaviour_success(ret)
        else:
            behaviour = float(spec.normalized_score(ret.mean(), "d4rl"))
    except (envs.EnvError, ValueError):
        behaviour = None  # no reference scores for this env
    return LoadedData(ds, ends, source, spec.backend, spec.reference, behaviour, {},
                      data_source_id(args))


def check_scorable(args, data: LoadedData) -> None:
    """Before training: the references the evaluation will normalize with exist (e.g. ant has
    no ``mjx_v2`` references until its behaviour artefact is committed); EnvError otherwise."""
    if args.no_eval:
        return
    from qgdp_jax import envs
    from qgdp_jax.evaluation.grid import scorer
    scorer(envs.get_task(args.task, data.backend), data.reference)


def run(args) -> dict:
    from qgdp_jax import envs
    from qgdp_jax.runs import training
    from qgdp_jax.data import normalize_rewards

    from experiments import baselines
    from qgdp_jax import agents

    if args.algo not in agents.ALGOS:
        raise UserError(f"--algo must be one of {', '.join(agents.ALGOS)}, got {args.algo!r}")
    try:
        shared = baselines.parse_shared(args.shared)
    except ValueError as e:
        raise UserError(str(e)) from None
    if shared and args.algo != "qgdp":
        raise UserError("--shared reads a qGDP run's parts; it needs --algo qgdp")
    if shared and args.no_eval:
        raise UserError("--shared scores baselines beside qGDP's grid; it cannot run with "
                        "--no-eval")
    joint_with = [d for d in (args.joint_with or "").split(",") if d]
    if args.defer_eval and (args.algo == "qgdp" or args.no_eval):
        raise UserError("--defer-eval is for a baseline (--algo) that is evaluated later; "
                        "with --algo qgdp or --no-eval it has no meaning")
    if joint_with and (args.algo != "qgdp" or args.no_eval):
        raise UserError("--joint-with scores baseline runs in a qGDP run's evaluation; it "
                        "needs --algo qgdp and no --no-eval")
    if args.algo != "qgdp":
        return _run_baseline(args)
    baselines.check_pending(joint_with, args.task, args.seed)
    env_name, profile, cfg, run_dir, ckpt_dir = validate(args)
    t0 = time.perf_counter()
    # the data is read (and checked: shapes, NaN/inf) before anything is written to the run
    # folder, so a bad file leaves an earlier run's config.json as it was
    spec = envs.get_task(args.task)
    data = _load_data(args, spec)
    check_scorable(args, data)
    os.makedirs(run_dir, exist_ok=True)
    write_json(os.path.join(run_dir, "config.json"),
               {"task": args.task, "variant": args.variant, "seeds": args.seeds,
                "seed": args.seed, "profile": profile.name, "dataset": args.dataset,
                "config": cfg.to_dict()})

    ds = normalize_rewards(data.dataset, spec.reward_convention, data.episode_ends)
    data_s = time.perf_counter() - t0
    print(f"data: {data.source}: {ds.size} transitions, obs {ds.obs_dim}, action {ds.action_dim} "
          f"({data_s:.1f} s)", flush=True)

    result = training.train_seeds(
        cfg, ds, num_seeds=args.seeds, seed=args.seed,
        checkpoint_dir=ckpt_dir,
        checkpoint_every=profile.checkpoint_every,
        metrics_path=os.path.join(run_dir, "metrics.jsonl"),
        extra_meta=data.meta(args.task, profile.name),
        progress=not args.no_progress, stop_after=args.stop_after)
    if args.stop_after is not None and len(result.metrics_rows) < len(training.phase_chunks(cfg)):
        print(f"stopped after {args.stop_after} dispatches (--stop-after)", flush=True)
        return {"stopped": True}
    training.plot_losses(result.metrics_rows, os.path.join(run_dir, "losses.png"))

    summary = {"task": args.task, "variant": args.variant, "seeds": args.seeds, "seed": args.seed,
               "profile": profile.name, "dataset": data.source, "transitions": ds.size,
               "phase_seconds": result.phase_seconds, "steps_per_second": result.steps_per_second,
               "resumed_from_dispatch": result.resumed_from,
               "dispatch_seconds": training.dispatch_seconds(result.metrics_rows),
               "config": cfg.to_dict(), "behaviour_score": data.behaviour, "data_seconds": data_s,
               **{f"dataset_{k}": v for k, v in data.provenance.items()},
               # where it trained (all its processes), and where this process evaluates
               "device_kind": training.train_devices(result.metrics_rows, result.resumed_from),
               "eval_device_kind": training.device_label(),
               "final": {ph: {k: v for k, v in r.items() if k not in ("per_seed",)}
                         for ph in training.PHASES
                         for r in [x for x in result.metrics_rows if x["phase"] == ph][-1:]}}
    for ph in training.PHASES:
        if ph in summary["final"]:
            losses = {k: f"{v:.4g}" for k, v in summary["final"][ph].items() if k.endswith("loss")}
            print(f"{ph} phase done: {losses}", flush=True)

    if not args.no_eval:
        # qGDP's grid and its shared-parts baselines' knob grids in one rollout (iql_awr
        # trains on the frozen critic first): one compile and one physics pass for them all
        from qgdp_jax.evaluation.grid import checkpoint_member
        task_spec = envs.get_task(spec, data.backend)
        member, _, _ = checkpoint_member(ckpt_dir, task=task_spec, q_axis=profile.eval_q,
                                         l_axis=profile.eval_guidance,
                                         reference=data.reference,
                                         out_dir=os.path.join(run_dir, "grid"))
        others, entries = (baselines.shared_members(shared, args, run_dir, result.state, cfg,
                                                    ds, data, profile)
                           if shared else ([], {}))
        pending = baselines.pending_members(joint_with, profile)
        t_eval = time.perf_counter()
        grids = baselines.evaluate_jointly([member, *others, *pending], task_spec,
                                           profile=profile, seed=args.seed,
                                           backend=data.backend, reference=data.reference)
        summary["eval_seconds"] = time.perf_counter() - t_eval
        summary["grid"] = grid_without_episodes(grids[0])
        if shared:
            summary["shared"] = baselines.write_shared(
                entries, {m.name: g for m, g in zip(others, grids[1:])},
                summary["eval_seconds"], run_dir)
        for run, g in zip(joint_with, grids[1 + len(others):]):
            baselines.complete_pending(run, g, summary["eval_seconds"])
    summary["total_seconds"] = time.perf_counter() - t0
    # atomic: the suite takes a run with a summary.json as finished
    write_json(os.path.join(run_dir, "summary.json"), summary, default=float)
    _write_report(run_dir, summary, cfg)
    print(f"run folder: {run_dir}", flush=True)
    return summary


def _load_task_data(args, task):
    """(LoadedData, dataset in the task's reward convention, seconds)."""
    from qgdp_jax.data import normalize_rewards
    t0 = time.perf_counter()
    from qgdp_jax import envs
    data = _load_data(args, task)
    ds = normalize_rewards(data.dataset, envs.get_task(task).reward_convention,
                           data.episode_ends)
    return data, ds, time.perf_counter() - t0


def _run_baseline(args) -> dict:
    from experiments import baselines
    from qgdp_jax import envs
    envs.get_task(args.task)  # the name checked before anything is read
    profile = _profile_and_seeds(args)
    cfg, run_dir = baselines.make_run_config(args, profile)  # before anything is read or written
    t0 = time.perf_counter()
    data, ds, data_s = _load_task_data(args, args.task)
    check_scorable(args, data)
    print(f"data: {data.source}: {ds.size} transitions, obs {ds.obs_dim}, action {ds.action_dim} "
          f"({data_s:.1f} s)", flush=True)
    return baselines.run(args, cfg, run_dir, profile, data, ds, data_s, t0)


PER_EPISODE = ("scores", "returns", "lengths")


def grid_without_episodes(grid: dict) -> dict:
    """``grid.json`` without each pair's per-episode arrays (they stay in ``grid/grid.json``):
    a 3-seed paper-profile summary is ~28 KB instead of ~437 KB, and no result is stored
    twice."""
    pairs = [{k: ({f: x for f, x in v.items() if f not in PER_EPISODE}
                  if isinstance(v, dict) else v) for k, v in p.items()} for p in grid["pairs"]]
    return dict(grid, pairs=pairs, per_episode="grid/grid.json")


def _wall_time_line(s) -> str:
    """Phase times over every invocation of the run (its dispatches' own times), so a run that
    was resumed after its critic phase does not read "critic 0.0 s"; this invocation's apart."""
    from qgdp_jax.runs.report import whole_run_phase_seconds
    whole = whole_run_phase_seconds(s)
    this = s["phase_seconds"]
    line = ("- wall time: "  # n/a: resumed from rows that predate their dispatch times
            + ", ".join(f"{ph} " + (f"{whole.get(ph, 0.0):.1f} s" if whole else "n/a")
                        for ph in ("critic", "actor"))
            + (f", grid evaluation {s['eval_seconds']:.1f} s" if "eval_seconds" in s else ""))
    if s.get("resumed_from_dispatch") is not None:
        line += (f" (resumed at dispatch {s['resumed_from_dispatch']}; this invocation: critic "
                 f"{this['critic']:.1f} s, actor {this['actor']:.1f} s)")
    return line


def _write_report(run_dir, s, cfg) -> None:
    beh = s.get("behaviour_score")
    lines = [f"# qGDP-{s['variant'].upper()} on {s['task']} ({s['profile']} profile)", "",
             f"- dataset: {s['dataset']}, {s['transitions']} transitions",
             f"- behaviour (the dataset's own normalized score): "
             f"{'n/a' if beh is None else format(beh, '.1f')}",
             f"- seeds: {s['seeds']} (base seed {s['seed']}), trained together "
             + ("in one program, folded into the networks' member axis"
                if cfg.seed_batching == "fold" and s["seeds"] > 1 else "with vmap"),
             f"- critic phase: {cfg.critic_steps} steps, actor phase: {cfg.actor_steps} steps, "
             f"batch {cfg.batch_size}, N = {cfg.num_quantiles} quantiles",
             _wall_time_line(s), "", "![losses](losses.png)", ""]
    for ph, r in s["final"].items():
        lines.append(f"- final {ph} metrics: " + ", ".join(
            f"{k} {v:.4g}" for k, v in r.items() if isinstance(v, float)))
    g = s.get("grid")
    if g:
        lams = g["grid"]["guidance"]
        cell = {(p["q"], p["guidance"]): p["select"] for p in g["pairs"]}
        # a cell pools every seed's selection episodes (as the oracle and held-out rows do);
        # run_s holds one entry per evaluated seed
        k = len(g["run_s"])
        pooled = (f"{g['episodes']} selection episodes per pair" if k == 1 else
                  f"{k} seeds × {g['episodes']} selection episodes per pair, pooled")
        lines += ["", "## Grid evaluation", "",
                  f"Normalized score ({g['reference']} references, {g['backend']} env), "
                  f"mean ± std over {pooled}, {g['steps']} steps; "
                  f"compile {g['compile_s']:.1f} s, run {sum(g['run_s']):.1f} s "
                  f"({k} seed(s)).", "",
                  "| q \\ λ | " + " | ".join(f"{l:g}" for l in lams) + " |",
                  "|---" * (len(lams) + 1) + "|"]
        for q in g["grid"]["q"]:
            lines.append(f"| {q:g} | " + " | ".join(
                f"{cell[(q, l)]['mean']:.1f} ± {cell[(q, l)]['std']:.1f}" for l in lams) + " |")
        lines += ["", "| selection | grid | pair (q, λ) | score |", "|---|---|---|---|"]
        for name, sel in (g.get("selection") or {}).items():
            if not sel:
                continue
            o = sel["oracle"]
            lines.append(f"| oracle (chosen and scored on the same episodes) | {name} | "
                         f"({o['q']:g}, {o['guidance']:g}) | {o['mean']:.1f} ± {o['std']:.1f} |")
            h = sel.get("held_out")
            if h:
                lines.append(f"| held-out (chosen at {h['select_mean']:.1f}, scored on fresh "
                             f"episodes) | {name} | ({h['q']:g}, {h['guidance']:g}) | "
                             f"{h['mean']:.1f} ± {h['std']:.1f} |")
        for name, f in (g.get("final") or {}).items():
            lines.append(f"| {name.replace('_', '-')} pair again on {f['episodes']} fresh "
                         f"episodes per seed | full | ({f['q']:g}, {f['guidance']:g}) | "
                         f"{f['mean']:.1f} ± {f['std']:.1f} |")
        lines += ["", "![heatmap](grid/heatmap.png)", "", "![score vs q](grid/score_vs_q.png)"]
    from experiments.baselines import shared_report_lines
    lines += shared_report_lines(s.get("shared"))
    write_text(os.path.join(run_dir, "report.md"), "\n".join(lines) + "\n")


@cli_main
def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from qgdp_jax.runs.training import TrainingError
    try:
        run(args)
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to resume from the newest checkpoint",
              file=sys.stderr)
        return 130
    except TrainingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
