"""``experiments.train --algo bc|iql|td3bc|dql|idql`` and ``--shared ...`` on a qGDP run: the
baselines trained and scored as qGDP is (same data, reward convention, evaluation seeds and
episodes, run-folder layout, checkpoints and resume). Library calls only; train.py owns the CLI.

A method with a test-time knob (IDQL: N; DQL: softmax temperature) is scored on its whole knob
grid, and reported as qGDP is: the oracle setting (chosen and scored on the selection episodes)
and the held-out one (chosen there, scored on fresh episodes); the number of settings it was
picked from is written beside the score (``num_settings``). A knob-less method has one setting.
"""

from __future__ import annotations

import dataclasses
import os
import time

from experiments.common import write_json, write_text


def knob_grid(cfg_or_policy, profile_name: str) -> tuple:
    """The settings a method is selected from: its full grid, the first two in the tiny profile;
    IDQL's N no larger than the candidates it draws."""
    grid = tuple(cfg_or_policy.knob_grid)
    limit = getattr(getattr(cfg_or_policy, "config", cfg_or_policy), "max_candidates", None)
    if limit is not None and cfg_or_policy.knob == "N":
        grid = tuple(n for n in grid if n <= limit) or (float(limit),)
    return grid[:2] if profile_name == "tiny" else grid


def evaluate(name, policy, params, task, *, knob, grid, profile, seed, out_dir, backend,
             reference, info=None):
    """Score one policy's per-seed ``params`` on its knob grid with qGDP's grid evaluation
    (the knob in the q slot, lambda fixed at 0): the same selection and report episodes as
    qGDP's evaluation with this seed, in env family ``backend`` with ``reference`` scores (the
    data's: train's LoadedData). Returns (grid.json dict, seconds)."""
    t0 = time.perf_counter()
    member = knob_member(name, policy, params, knob, grid, out_dir, info)
    g, = evaluate_jointly([member], task, profile=profile, seed=seed, backend=backend,
                          reference=reference)
    return g, time.perf_counter() - t0


def knob_member(name, policy, params, knob, grid, out_dir, info=None):
    """A method scored on its knob grid (q slot, lambda 0) as a joint evaluation's member."""
    from qgdp_jax.evaluation.grid import GridMember
    return GridMember(name, policy, params, grid, (0.0,), out_dir,
                      dict(info or {}, knob=knob, num_settings=len(grid),
                           knob_values=list(grid)), plots=False)


def evaluate_jointly(members, task, *, profile, seed, backend, reference) -> list[dict]:
    """The ``GridMember``s' grids in one rollout (``grid.evaluate_grids``: a qGDP run and its
    shared-parts baselines), each with the profile's episodes and steps, then their selected
    pairs re-scored together (one more rollout) on the profile's final episodes where the task
    has them (AntMaze). Returns the grid.json dicts."""
    from qgdp_jax.envs import get_task
    from qgdp_jax.evaluation import grid as grid_eval
    from qgdp_jax.runs import training
    spec, steps = get_task(task, backend), training.eval_steps(profile, task)
    grids = grid_eval.evaluate_grids(members, spec, episodes=profile.eval_episodes,
                                     steps=steps, seed=seed, reference=reference)
    return grid_eval.with_finals(members, grids, spec, training.final_episodes(profile, spec),
                                 steps=steps, seed=seed, reference=reference)


def score_line(name: str, g: dict) -> str:
    """One report line: oracle and held-out score with the number of settings picked from."""
    sel = g["selection"]["full_grid"]
    knob = g.get("knob")
    o, h = sel["oracle"], sel.get("held_out")
    at = (lambda p: f" at {knob} = {p['q']:g}") if knob else (lambda p: "")
    line = (f"| {name} | {sel['num_pairs']} | {o['mean']:.1f} ± {o['std']:.1f}{at(o)} | ")
    line += (f"{h['mean']:.1f} ± {h['std']:.1f}{at(h)} |" if h else "– |")
    return line


SCORE_HEAD = ["| method | settings picked from | oracle | held-out |", "|---|---|---|---|"]


def make_run_config(args, profile):
    """The baseline's config from the profile, the task and ``--override``; its run folder.
    Checked (config values, resumable checkpoint) before any data is read or file written."""
    from experiments import train as train_cli
    from qgdp_jax import agents
    from qgdp_jax.runs import training

    fields = {f.name for f in dataclasses.fields(agents.CONFIGS[args.algo])}
    overrides = train_cli._parse_override(args.override, fields)
    cfg = agents.make_config(args.algo, task=args.task, profile=profile.name, **overrides)
    run_dir = args.run_dir or os.path.join(
        "runs", args.task, args.algo, f"{profile.name}-seeds{args.seeds}-seed{args.seed}")
    training.check_resumable(os.path.abspath(os.path.join(run_dir, "checkpoints")), cfg,
                             args.seeds, args.seed, data=train_cli.data_source_id(args))
    return cfg, run_dir


def run(args, cfg, run_dir: str, profile, data, ds, data_s: float, t0: float) -> dict:
    """Train ``cfg`` on ``ds`` (rewards already in the task's convention), evaluate it, write
    the run folder (config.json, metrics.jsonl, checkpoints/, grid/, summary.json, report.md).
    ``data``: train's LoadedData."""
    from experiments import train as train_cli
    from qgdp_jax import agents
    from qgdp_jax.runs import training
    from qgdp_jax.evaluation import seed_params

    os.makedirs(run_dir, exist_ok=True)
    if not os.access(run_dir, os.W_OK):
        raise PermissionError(f"output directory {run_dir} is not writable")
    ckpt_dir = os.path.abspath(os.path.join(run_dir, "checkpoints"))
    write_json(os.path.join(run_dir, "config.json"),
               {"task": args.task, "algo": args.algo, "seeds": args.seeds, "seed": args.seed,
                "profile": profile.name, "dataset": args.dataset, "config": cfg.to_dict()})
    result = training.train_baseline_seeds(
        cfg, ds, num_seeds=args.seeds, seed=args.seed, checkpoint_dir=ckpt_dir,
        checkpoint_every=profile.checkpoint_every,
        metrics_path=os.path.join(run_dir, "metrics.jsonl"),
        extra_meta=data.meta(args.task, profile.name),
        progress=not args.no_progress, stop_after=args.stop_after)
    if (args.stop_after is not None
            and len(result.metrics_rows) < len(training.baseline_chunks(cfg))):
        print(f"stopped after {args.stop_after} dispatches (--stop-after)", flush=True)
        return {"stopped": True}
    last = result.metrics_rows[-1]
    summary = {"task": args.task, "algo": args.algo, "variant": args.algo, "seeds": args.seeds,
               "seed": args.seed, "profile": profile.name, "dataset": data.source,
               "transitions": ds.size, "phase_seconds": result.phase_seconds,
               "steps_per_second": result.steps_per_second,
               "resumed_from_dispatch": result.resumed_from,
               "dispatch_seconds": training.dispatch_seconds(result.metrics_rows),
               "config": cfg.to_dict(), "behaviour_score": data.behaviour, "data_seconds": data_s,
               **{f"dataset_{k}": v for k, v in data.provenance.items()},
               "device_kind": training.train_devices(result.metrics_rows, result.resumed_from),
               "eval_device_kind": training.device_label(),
               "final": {"train": {k: v for k, v in last.items() if k != "per_seed"}}}
    print(f"{args.algo} training done: "
          + ", ".join(f"{k} {v:.4g}" for k, v in last.items() if k.endswith("loss")), flush=True)
    if args.defer_eval:  # scored later, in a qGDP run's joint rollout
        summary["eval_pending"] = {"backend": data.backend, "reference": data.reference}
    elif not args.no_eval:
        agent = agents.make_baseline(cfg, ds.obs_dim, ds.action_dim)
        grid = knob_grid(cfg, profile.name)
        g, secs = evaluate(args.algo, agent,
                           seed_params(agent.policy_params(result.state), args.seeds),
                           args.task, knob=cfg.knob, grid=grid, profile=profile, seed=args.seed,
                           out_dir=os.path.join(run_dir, "grid"), backend=data.backend,
                           reference=data.reference,
                           info={"checkpoint": ckpt_dir, "num_seeds": args.seeds,
                                 "algo": args.algo})
        summary["eval_seconds"] = secs
        summary["num_settings"] = len(grid)
        summary["grid"] = train_cli.grid_without_episodes(g)
    summary["total_seconds"] = time.perf_counter() - t0
    write_json(os.path.join(run_dir, "summary.json"), summary, default=float)
    _write_report(run_dir, summary)
    print(f"run folder: {run_dir}", flush=True)
    return summary


def check_pending(run_dirs, task: str, seed: int) -> None:
    """Before a qGDP run trains: each of ``run_dirs`` is a ``--defer-eval`` run of ``task``
    with base seed ``seed`` (its evaluation seed); UserError (one line) otherwise."""
    from experiments.common import UserError
    for run_dir in run_dirs:
        if not is_pending(run_dir):
            raise UserError(f"--joint-with {run_dir}: not a run waiting for its evaluation "
                            "(a baseline trained with --defer-eval)")
        s = _read_summary(run_dir)
        if (s["task"], s["seed"]) != (task, seed):
            raise UserError(f"--joint-with {run_dir}: task {s['task']}, seed {s['seed']}; this "
                            f"run is {task}, seed {seed} (one evaluation seed for all)")


def pending_members(run_dirs, profile) -> list:
    """The baseline runs in ``run_dirs`` trained with ``--defer-eval`` (summary.json's
    ``eval_pending``) as joint-evaluation members, each on its knob grid as ``run`` scores it,
    restored from its checkpoints; the runs must share task, base seed, env family and
    references (one evaluation). UserError (one line) for a run that is not pending or does
    not fit."""
    from experiments.common import UserError
    from qgdp_jax.evaluation.grid import checkpoint_member
    members, first = [], None
    for run_dir in run_dirs:
        s = _read_summary(run_dir)
        pending = s.get("eval_pending")
        if not pending:
            raise UserError(f"{run_dir}: not a run waiting for its evaluation (no eval_pending "
                            "in summary.json)")
        key = (s["task"], s["seed"], pending["backend"], pending["reference"])
        if first is not None and key != first:
            raise UserError(f"{run_dir}: task, seed, env family or references {key} differ "
                            f"from the other runs' {first}; they cannot share one evaluation")
        first = key
        ckpt = os.path.abspath(os.path.join(run_dir, "checkpoints"))
        m, _, _ = checkpoint_member(ckpt, task=s["task"], backend=pending["backend"],
                                    reference=pending["reference"])
        cfg = m.agent.config
        members.append(knob_member(s["algo"], m.agent, m.seed_params, cfg.knob,
                                   knob_grid(cfg, profile.name), os.path.join(run_dir, "grid"),
                                   {"checkpoint": ckpt, "num_seeds": s["seeds"],
                                    "algo": s["algo"]}))
    return members


def complete_pending(run_dir: str, grid: dict, eval_seconds: float) -> dict:
    """A ``--defer-eval`` run's summary.json and report.md, with its grid evaluation."""
    from experiments import train as train_cli
    s = _read_summary(run_dir)
    s.pop("eval_pending", None)
    s.update(eval_seconds=eval_seconds, num_settings=grid["num_settings"],
             grid=train_cli.grid_without_episodes(grid))
    write_json(os.path.join(run_dir, "summary.json"), s, default=float)
    _write_report(run_dir, s)
    return s


def evaluate_pending(run_dirs, profile) -> list[dict]:
    """The ``--defer-eval`` runs in ``run_dirs`` scored together in one rollout (no qGDP run
    to join); their summaries completed. Returns the grid.json dicts."""
    members = pending_members(run_dirs, profile)
    s = _read_summary(run_dirs[0])
    t0 = time.perf_counter()
    grids = evaluate_jointly(members, s["task"], profile=profile, seed=s["seed"],
                             backend=s["eval_pending"]["backend"],
                             reference=s["eval_pending"]["reference"])
    secs = time.perf_counter() - t0
    for run_dir, g in zip(run_dirs, grids):
        complete_pending(run_dir, g, secs)
    return grids


def is_pending(run_dir: str) -> bool:
    """Whether the run in ``run_dir`` was trained with ``--defer-eval`` and waits for its
    evaluation."""
    path = os.path.join(run_dir, "summary.json")
    return os.path.exists(path) and bool(_read_summary(run_dir).get("eval_pending"))


def _read_summary(run_dir: str) -> dict:
    import json
    with open(os.path.join(run_dir, "summary.json")) as f:
        return json.load(f)


def _write_report(run_dir: str, s: dict) -> None:
    lines = [f"# {s['algo']} on {s['task']} ({s['profile']} profile)", "",
             f"- dataset: {s['dataset']}, {s['transitions']} transitions",
             f"- seeds: {s['seeds']} (base seed {s['seed']}), trained together with vmap",
             f"- {s['config']['num_steps']} steps at batch {s['config']['batch_size']}, "
             f"{sum((s.get('dispatch_seconds') or s['phase_seconds']).values()):.1f} s"]
    lines += ["- final metrics: " + ", ".join(
        f"{k} {v:.4g}" for k, v in s["final"]["train"].items()
        if isinstance(v, float) and k not in ("seconds", "chunk", "phase_step"))]
    if s.get("eval_pending"):
        lines += ["- evaluation: pending (--defer-eval: scored with the task's qGDP run, in "
                  "its rollout)"]
    if s.get("grid"):
        g = s["grid"]
        lines += ["", f"Normalized score ({g['reference']} references), mean ± std over "
                      f"{len(g['run_s'])} seed(s) × {g['episodes']} episodes:", "", *SCORE_HEAD,
                  score_line(s["algo"], g)]
    write_text(os.path.join(run_dir, "report.md"), "\n".join(lines) + "\n")


def shared_members(names, args, run_dir: str, state, qcfg, ds, data, profile):
    """The shared-parts baselines of one finished qGDP run (``state``: its seed-stacked
    AgentState) as members of the run's joint evaluation, in RUN/shared/NAME/grid:
    diffusion_bc and idql_qgdp without training; iql_awr trained (checkpointed, resumable) on
    the frozen critic first. Returns (members, {name: its training facts})."""
    from qgdp_jax import agents
    from qgdp_jax.runs import training
    from qgdp_jax.agents import shared
    from qgdp_jax.evaluation import seed_params

    members, entries = [], {}
    n_seeds = args.seeds
    for name in names:
        where = os.path.join(run_dir, "shared", name)
        entry = {}
        if name == "iql_awr":
            cfg = agents.make_config("iql_awr", task=args.task, profile=profile.name,
                                     qgdp=qcfg.to_json())
            res = training.train_baseline_seeds(
                cfg, ds, num_seeds=n_seeds, seed=args.seed,
                checkpoint_dir=os.path.abspath(os.path.join(where, "checkpoints")),
                checkpoint_every=profile.checkpoint_every,
                metrics_path=os.path.join(where, "metrics.jsonl"),
                extra_meta=data.meta(args.task, profile.name),
                progress=not args.no_progress,
                prepare=lambda st: shared.with_critic(st, state.critic))
            policy = agents.make_baseline(cfg, ds.obs_dim, ds.action_dim)
            params = seed_params(policy.policy_params(res.state), n_seeds)
            knob, grid = None, (0.0,)
            entry.update(config=cfg.to_dict(), train_seconds=res.phase_seconds,
                         dispatch_seconds=training.dispatch_seconds(res.metrics_rows))
        else:
            policy = shared.make_policy(name, qcfg, ds.obs_dim, ds.action_dim)
            params = seed_params(shared.policy_params(name, state), n_seeds)
            knob, grid = policy.knob, knob_grid(policy, profile.name)
        members.append(knob_member(name, policy, params, knob, grid, os.path.join(where, "grid"),
                                   {"algo": name, "num_seeds": n_seeds}))
        entries[name] = entry
    return members, entries


def write_shared(entries: dict, grids: dict, eval_seconds: float, run_dir: str) -> dict:
    """Each shared-parts baseline's RUN/shared/NAME/result.json (its training facts, its
    grid.json without episodes, ``eval_seconds``: the joint evaluation's); returns them."""
    from experiments import train as train_cli
    out = {}
    for name, entry in entries.items():
        g = grids[name]
        entry = dict(entry, eval_seconds=eval_seconds, num_settings=g["num_settings"],
                     grid=train_cli.grid_without_episodes(g))
        # result.json, not summary.json: the suite and report.collect take those for runs
        write_json(os.path.join(run_dir, "shared", name, "result.json"), entry, default=float)
        out[name] = entry
        print("\n".join(SCORE_HEAD + [score_line(name, g)]), flush=True)
    return out


def shared_report_lines(shared_summaries: dict) -> list[str]:
    if not shared_summaries:
        return []
    return (["", "## Shared-parts baselines (same evaluation seed and episodes)", "", *SCORE_HEAD]
            + [score_line(n, e["grid"]) for n, e in shared_summaries.items()])


def parse_shared(text: str | None) -> list[str]:
    from qgdp_jax.agents import SHARED
    if not text:
        return []
    names = [t for t in text.split(",") if t]
    bad = [n for n in names if n not in SHARED]
    if bad or len(set(names)) < len(names):
        raise ValueError(f"--shared wants distinct names of {', '.join(SHARED)}, got {text!r}")
    return names
