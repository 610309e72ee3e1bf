"""Grid evaluation runs: a policy scored on a (q, lambda) grid x episodes, written to
OUT/grid.json (+ heatmap.png, score_vs_q.png), resumable seed by seed.

    result = evaluate_grid(agent, seed_params, "hopper-medium", out_dir="runs/grid_eval/x")
    result = evaluate_checkpoint("runs/.../checkpoints", q_axis=PAPER_Q, l_axis=PAPER_GUIDANCE)

Every pair is rolled out on ``episodes`` selection episodes plus ``report_episodes`` fresh
episodes (other seeds), all in one compiled call (``evaluator.GridEvaluator``). The result
names the oracle pair (chosen and scored on the selection episodes, as the paper reports) and
the held-out pair (chosen on the selection episodes, scored on the fresh ones), for the full grid
and for Table 3's small grid. ``python -m experiments.grid_eval`` is the command line.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from typing import Any, NamedTuple

from qgdp_jax.envs.registry import EnvError, TaskSpec, get_task
from qgdp_jax.evaluation import evaluator as ev
from qgdp_jax.util.files import atomic_open


def _write_json(path: str, obj, indent: int = 1) -> None:
    text = json.dumps(obj, indent=indent) + "\n"  # encoded first: a failure keeps the old file
    with atomic_open(path) as f:
        f.write(text)


def scorer(spec: TaskSpec, reference: str = "auto"):
    """(returns -> normalized scores, the references used, a note or None). ``"auto"``: the
    spec's default references (``"mjx"`` on brax: D4RL's where no MJX ones are measured;
    ``"success"`` on AntMaze: 100 x success rate)."""
    if reference == "auto" and spec.reference != "mjx":
        reference = spec.reference
    if reference not in ("auto", "mjx", "d4rl"):  # the task's own scale (AntMaze's success)
        spec.reference_scores(reference)
        return (lambda r: spec.normalized_score(r, reference)), reference, None
    if reference in ("auto", "mjx"):
        try:
            spec.reference_scores("mjx")
            return (lambda r: spec.normalized_score(r, "mjx")), "mjx", None
        except EnvError as e:
            if reference == "mjx":
                raise
            note = (f"{e}; fell back to D4RL's REF_MIN/REF_MAX scores, which are Gymnasium "
                    "MuJoCo returns and NOT comparable with these MJX returns")
    else:
        note = "D4RL references requested; not comparable with MJX returns"
    return (lambda r: spec.normalized_score(r, "d4rl")), "d4rl", note


def _table(qs_axis, lams_axis, mean, std) -> str:
    head = "q \\ lambda".ljust(11) + "".join(f"{l:>14g}" for l in lams_axis)
    rows = [head]
    for i, q in enumerate(qs_axis):
        cells = "".join(f"{mean[i, j]:>8.1f}±{std[i, j]:<5.1f}" for j in range(len(lams_axis)))
        rows.append(f"{q:<11g}" + cells)
    return "\n".join(rows)


def _plots(out_dir, qs_axis, lams_axis, mean, std, title, oracle):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(1.0 + 0.8 * len(qs_axis), 1.2 + 0.6 * len(lams_axis)))
    spread = float(np.nanmax(mean) - np.nanmin(mean)) if np.isfinite(mean).any() else 0.0
    digits = 0 if spread >= 20 else 1
    im = ax.imshow(mean.T, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(qs_axis)), [f"{q:g}" for q in qs_axis])
    ax.set_yticks(range(len(lams_axis)), [f"{l:g}" for l in lams_axis])
    ax.set_xlabel("quantile label q")
    ax.set_ylabel("guidance λ")
    for i in range(len(qs_axis)):
        for j in range(len(lams_axis)):
            ax.text(i, j, f"{mean[i, j]:.{digits}f}", ha="center", va="center", fontsize=7,
                    color="w" if mean[i, j] < np.nanmean(mean) else "k")
    if oracle is not None:
        i, j = oracle
        ax.add_patch(plt.Rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, ec="red", lw=2))
    fig.colorbar(im, ax=ax, label="normalized score")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "heatmap.png"), dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 4))
    for j, lam in enumerate(lams_axis):
        ax.errorbar(qs_axis, mean[:, j], yerr=std[:, j], marker="o", ms=3, capsize=2,
                    label=f"λ={lam:g}")
    ax.set_xlabel("quantile label q")
    ax.set_ylabel("normalized score (mean ± std over episodes)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(os.path.join(out_dir, "score_vs_q.png"), dpi=120)
    plt.close(fig)


def evaluate_checkpoint(checkpoint: str, step: int | None = None,
                        task: str | TaskSpec | None = None, q_axis=None, l_axis=None, *,
                        episodes=10, report_episodes=None,
                        steps=1000, seed=0, reference="auto", backend="auto", out_dir=None,
                        plots=True, seeds_per_rollout=None, final_episodes=0) -> dict:
    """``evaluate_grid`` of the checkpoint in ``checkpoint`` (newest ``step`` by default) on
    ``task`` (default: the checkpoint's extra.task) and ``backend`` (``"auto"``: its
    extra.backend, else brax) with ``reference`` (``"auto"``: its extra.reference, else the
    spec's default): ``checkpoint_member``'s policy. ``final_episodes`` > 0: the oracle and
    held-out pairs are scored again on that many fresh episodes per seed
    (``with_finals``), kept as ``"final"`` in grid.json."""
    m, spec, reference = checkpoint_member(checkpoint, step, task, q_axis, l_axis,
                                           reference=reference, backend=backend,
                                           out_dir=out_dir)
    g = evaluate_grid(m.agent, m.seed_params, spec, m.q_axis, m.l_axis, episodes=episodes,
                      report_episodes=report_episodes, steps=steps, seed=seed,
                      seeds_per_rollout=seeds_per_rollout, reference=reference,
                      out_dir=m.out_dir, plots=plots, info=m.info)
    return with_finals([m], [g], spec, final_episodes, steps=steps, seed=seed,
                       reference=reference)[0]


def checkpoint_member(checkpoint: str, step: int | None = None,
                      task: str | TaskSpec | None = None, q_axis=None, l_axis=None, *,
                      reference="auto", backend="auto", out_dir=None, name=None):
    """(``GridMember``, task spec, references) of the policy in a checkpoint, as
    ``evaluate_checkpoint`` scores it: dims and references are checked before the state is
    restored; a baseline's checkpoint (meta ``algo``) is scored on its knob grid (q slot,
    lambda 0) unless axes are given. ``name``: default the checkpoint's algo, or ``qgdp-V``
    for variant V."""
    from qgdp_jax.agent import make_agent
    from qgdp_jax.runs import checkpoint as ckpt

    meta = ckpt.read_meta(checkpoint, step)
    extra = meta.get("extra") or {}
    task = task or extra.get("task")
    if not task:
        raise ev.EvaluationError("the checkpoint names no task (meta extra.task); pass --task")
    if backend == "auto":
        backend = extra.get("backend", "brax")
    if reference == "auto":  # the references its training data is scored with, if recorded
        reference = extra.get("reference", "auto")
    spec = get_task(task, backend)
    ev.check_dims(meta, spec.env, (spec.obs_dim, spec.action_dim))
    scorer(spec, reference)  # fail early if the references are missing

    state, config, meta = ckpt.restore(checkpoint, step)
    info = {}
    if meta.get("algo"):  # a baseline (qgdp_jax.agents): its knob grid in the q slot, lambda 0
        from qgdp_jax import agents
        agent = agents.make_baseline(config, meta["obs_dim"], meta["action_dim"])
        seeds = ev.seed_params(agent.policy_params(state), meta.get("num_seeds"))
        if q_axis is None:
            q_axis = ev.validate_grid(config.knob_grid, (0.0,))[0]
        if l_axis is None:
            l_axis = ev.validate_grid((0.0,), (0.0,))[1]
        info = {"algo": meta["algo"], "knob": config.knob,
                "num_settings": len(q_axis) * len(l_axis)}
    else:
        agent = make_agent(config, meta["obs_dim"], meta["action_dim"])
        seeds = ev.seed_params(state.actor.params, meta.get("num_seeds"))
    info = {"checkpoint": os.path.abspath(checkpoint), "checkpoint_step": meta.get("step"),
            "num_seeds": meta.get("num_seeds"), **info}
    name = name or meta.get("algo") or f"qgdp-{config.variant}"
    return (GridMember(name, agent, seeds, q_axis, l_axis,
                       out_dir or os.path.join("runs", "grid_eval", spec.name), info),
            spec, reference)


def with_finals(members, grids, spec: TaskSpec, final_episodes: int, *, steps, seed,
                reference) -> list[dict]:
    """Each ``GridMember``'s grid (an ``evaluate_grids`` result) with ``"final"`` added: its
    oracle and held-out pairs scored again on ``final_episodes`` fresh episodes per seed, every
    member's pairs in one rollout (``rescore_jointly``); each OUT/grid.json rewritten with it.
    The grids as they are for ``final_episodes`` 0."""
    if not final_episodes:
        return list(grids)
    finals = rescore_jointly(members, grids, spec, episodes=int(final_episodes), steps=steps,
                             seed=seed, reference=reference)
    out = []
    for m, grid, final in zip(members, grids, finals):
        grid = dict(grid, final=final)
        _write_json(os.path.join(m.out_dir, "grid.json"), grid, indent=1)
        for name, r in final.items():
            print(f"final {m.name} {name} q={r['q']:g} λ={r['guidance']:g}: {r['mean']:.1f}±"
                  f"{r['std']:.1f} over {len(r['per_seed'])} seed(s) x {r['episodes']} fresh "
                  "episodes", flush=True)
        out.append(grid)
    return out


FRESH_SEED_OFFSET = 1_000_003   # evaluation seed of the re-scored pairs: no grid episode again


def rescore_jointly(members, grids, spec: TaskSpec, *, episodes: int, steps=1000, seed=0,
                    reference="auto") -> list[dict]:
    """The full-grid oracle and held-out pairs of each ``GridMember``'s grid scored again on
    ``episodes`` fresh episodes per seed (AntMaze's protocol scores the reported setting on
    100), evaluation seed ``seed + FRESH_SEED_OFFSET``, all members' distinct pairs in ONE
    ``evaluate_grids`` rollout (a qGDP run and its baselines: one compile and one physics pass
    instead of one per pair; a held-out pair equal to the oracle's is rolled once). Each pair
    is a 1 x 1 member written under the member's ``out_dir/final/{oracle,held_out}/``, so a cut
    call rolls out again only the pairs it had not saved. Returns each member's
    ``{name: {q, guidance, episodes, mean, std, per_seed}}`` (mean, std over seeds x episodes,
    per_seed: each seed's mean)."""
    import numpy as np

    pairs, slots = [], []   # one 1 x 1 member per distinct pair of each member
    for i, (m, grid) in enumerate(zip(members, grids)):
        fdir = os.path.join(m.out_dir, "final")
        sel, seen = grid["selection"]["full_grid"], {}
        for name in ("oracle", "held_out"):
            pair = sel.get(name)
            if pair is None:
                continue
            key = (pair["q"], pair["guidance"])
            if key not in seen:
                seen[key] = len(pairs)
                pairs.append(GridMember(f"{m.name}/{name}", m.agent, m.seed_params,
                                        [pair["q"]], [pair["guidance"]],
                                        os.path.join(fdir, name), plots=False))
            slots.append((i, name, pair, seen[key]))
    rescored = evaluate_grids(pairs, spec, episodes=episodes, report_episodes=0, steps=steps,
                              seed=seed + FRESH_SEED_OFFSET, reference=reference) if pairs else []
    out = [{} for _ in members]
    for i, name, pair, k in slots:
        p = rescored[k]["pairs"][0]["select"]
        out[i][name] = {"q": pair["q"], "guidance": pair["guidance"], "episodes": int(episodes),
                        "mean": p["mean"], "std": p["std"],
                        "per_seed": [float(np.mean(x)) for x in p["scores"]]}
    return out


def rollout_fingerprint(setup: dict, params) -> str:
    """A hex digest of a grid rollout's inputs: ``setup`` (JSON-able: task, grid, episodes,
    steps, seed, agent config, ...) and the actor params' dtypes, shapes and bytes."""
    import jax
    import numpy as np

    h = hashlib.sha256(json.dumps(setup, sort_keys=True).encode())
    for leaf in jax.tree.leaves(params):
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:32]


def _save_partial(path: str, returns, lengths, run_s: float) -> None:
    import numpy as np

    with atomic_open(path, "wb") as f:  # a cut save leaves no partial file
        np.savez(f, returns=np.asarray(returns), lengths=np.asarray(lengths), run_s=run_s)


def _load_partial(path: str):
    """The saved seed's arrays, or None if there is none (or it cannot be read: redo it)."""
    import numpy as np

    if not os.path.exists(path):
        return None
    try:
        with np.load(path) as z:
            return {k: z[k] for k in ("returns", "lengths", "run_s")}
    except Exception:  # a damaged file costs one rollout, not the evaluation
        return None


def _load_from_grid_json(path: str, fingerprints: list, with_report: bool):
    """Per seed, the arrays of an earlier OUT/grid.json with that seed's rollout fingerprint
    (a call cut after writing it, while plotting or writing train's summary), or None; and
    that file's (compile_s, rollout_s) and joint_rollout record. A missing or unreadable file
    gives Nones."""
    import numpy as np

    out = [None] * len(fingerprints)
    try:
        with open(path) as f:
            g = json.load(f)
        old = list(g.get("rollout_fingerprints") or [])
        for i, fp in enumerate(fingerprints):
            if fp in old:
                j = old.index(fp)
                parts = [[p["select"][k][j] + (p["report"][k][j] if with_report else [])
                          for p in g["pairs"]] for k in ("returns", "lengths")]
                out[i] = {"returns": np.asarray(parts[0], np.float32),
                          "lengths": np.asarray(parts[1], np.int32),
                          "run_s": float(g["per_seed"][j]["run_s"])}
        return (out, (float(g.get("compile_s", 0.0)), list(g.get("rollout_s", []))),
                g.get("joint_rollout"))
    except (OSError, ValueError, AttributeError, KeyError, IndexError, TypeError):
        return [None] * len(fingerprints), (0.0, []), None  # roll out again


def _episode_counts(episodes, report_episodes, steps) -> tuple[int, int]:
    """(selection, report) episodes per pair, checked; report defaults to selection's."""
    n_sel = int(episodes)
    n_rep = n_sel if report_episodes is None else int(report_episodes)
    if n_sel < 1 or n_rep < 0 or steps < 1:
        raise ev.EvaluationError(f"need episodes >= 1, report_episodes >= 0, steps >= 1; got "
                                 f"{n_sel}, {n_rep}, {steps}")
    return n_sel, n_rep


def _axes(agent, spec: TaskSpec, q_axis, l_axis):
    """The grid's axes (the paper's by default), checked, once the agent fits the task."""
    ev.check_dims({"obs_dim": agent.obs_dim, "action_dim": agent.action_dim}, spec.env,
                  (spec.obs_dim, spec.action_dim))
    return ev.validate_grid(ev.PAPER_Q if q_axis is None else q_axis,
                            ev.PAPER_GUIDANCE if l_axis is None else l_axis)


def _rollout_setup(agent, spec: TaskSpec, q_axis, l_axis, n_sel, n_rep, steps, seed,
                   devices) -> dict:
    """Everything a grid rollout depends on but the params: with their bytes, it names the
    rollout's saved results (``rollout_fingerprint``)."""
    return dict(task=spec.name, backend=spec.backend, steps=int(steps), episodes=n_sel,
                report_episodes=n_rep, seed=int(seed), q=q_axis.tolist(),
                guidance=l_axis.tolist(), config=agent.config.to_dict(),
                obs_dim=agent.obs_dim, action_dim=agent.action_dim, devices=devices)


class _Saved(NamedTuple):
    """Per seed: the rollout's fingerprint, its partial file (or grid.json where it came from
    there) and its saved arrays (None: still to roll out); OUT/grid.json; that file's timing
    and joint record (read only where every seed came from it)."""

    fingerprints: list
    caches: list
    done: list
    grid_path: str
    timing: tuple = (0.0, [])
    joint: dict | None = None


def _saved_rollouts(out_dir: str, setup: dict, seeds: list, with_report: bool) -> _Saved:
    """What earlier calls left for these seeds' rollouts under ``out_dir``: each seed's file
    OUT/partial/FINGERPRINT.npz (kept until grid.json is written, so a call cut mid-grid redoes
    only the seeds it had not finished), else its arrays in an earlier OUT/grid.json of the same
    fingerprints (a call cut after writing it, in the plots or train's summary)."""
    fingerprints = [rollout_fingerprint(setup, p) for p in seeds]
    caches = [os.path.join(out_dir, "partial", f"{fp}.npz") for fp in fingerprints]
    grid_path = os.path.join(out_dir, "grid.json")
    done = [_load_partial(c) for c in caches]
    from_grid, timing, joint = _load_from_grid_json(grid_path, fingerprints, with_report)
    for i, d in enumerate(from_grid):
        if done[i] is None and d is not None:
            done[i], caches[i] = d, grid_path
    return _Saved(fingerprints, caches, done, grid_path, timing, joint)


class GridMember(NamedTuple):
    """One policy of a joint evaluation (``evaluate_grids``): what ``evaluate_grid`` takes for
    it. name: how grid.json's ``joint_rollout`` lists it (e.g. ``qgdp-q``, ``idql_qgdp``);
    plots: its heatmap and score-vs-q figures."""

    name: str
    agent: Any
    seed_params: list
    q_axis: Any
    l_axis: Any
    out_dir: str
    info: dict | None = None
    plots: bool = True


def evaluate_grids(members, task: str | TaskSpec, *, episodes=10, report_episodes=None,
                   steps=1000, seed=0, reference="auto",
                   backend: str | None = None) -> list[dict]:
    """``evaluate_grid`` of each ``GridMember`` (a qGDP run's grid and its baselines' knob
    grids, on one task) with all their envs in ONE compiled rollout
    (``evaluator.JointEvaluator``) instead of one rollout and one compile each: on a GPU the
    physics step is latency-bound, so the bigger batch costs about one rollout. Each member's
    seeds play the episodes ``evaluate_grid`` gives them (the same selection and report keys
    for every member), so its results are those of its own evaluation up to float rounding;
    the joint results are saved as each member's per-seed partial files, then each member's
    ``evaluate_grid`` reads them and writes its OUT/grid.json, with ``joint_rollout`` (the
    members rolled together, their envs, compile and rollout seconds; each seed's ``run_s`` is
    its share of the envs; ``seeds``: the member's seeds rolled there). Seeds an earlier call
    saved are not rolled out again. Returns the grid.json dicts in ``members``' order."""
    from qgdp_jax.util import devices as dev

    spec = get_task(task, backend)
    n_sel, n_rep = _episode_counts(episodes, report_episodes, steps)
    scorer(spec, reference)  # the references exist: fail before any rollout
    names = [m.name for m in members]
    if len(set(names)) < len(names):
        raise ev.EvaluationError(f"joint evaluation members need distinct names, got {names}")
    devices = int(dev.batch_mesh().devices.size)
    live = []  # (member, pairs, seeds to roll out, their partial files)
    for m in members:
        q_axis, l_axis = _axes(m.agent, spec, m.q_axis, m.l_axis)
        setup = _rollout_setup(m.agent, spec, q_axis, l_axis, n_sel, n_rep, steps, seed,
                               devices)
        saved = _saved_rollouts(m.out_dir, setup, list(m.seed_params), n_rep > 0)
        todo = [i for i, d in enumerate(saved.done) if d is None]
        if todo:
            live.append((m, ev.grid_pairs(q_axis, l_axis), todo, saved.caches))
    joint = None
    if len(live) > 1:  # one policy left: evaluate_grid rolls it out alone, as it always has
        env = ev.make_eval_env(spec.env, steps, spec.backend)
        evaluator = ev.make_joint_evaluator([m.agent for m, *_ in live], env, steps)
        args = evaluator.prepare(
            [ev.stack_seed_params([m.seed_params[i] for i in todo]) for m, _, todo, _ in live],
            [qs for _, (qs, _), _, _ in live], [lams for _, (_, lams), _, _ in live],
            [ev.selection_keys(seed, len(qs), n_sel, n_rep) for _, (qs, _), _, _ in live])
        envs = [len(qs) * (n_sel + n_rep) for _, (qs, _), _, _ in live]  # per seed
        total = sum(e * len(todo) for e, (_, _, todo, _) in zip(envs, live))
        print(f"[grid_eval] {spec.name}: {', '.join(m.name for m, *_ in live)} in one rollout "
              f"of {total} envs x {steps} steps", flush=True)
        out, compile_s, rollout_s = ev.compile_and_run(evaluator, args)
        for (m, _, todo, caches), n_env, res in zip(live, envs, evaluator.finish(out, args)):
            for k, i in enumerate(todo):
                _save_partial(caches[i], res.returns[k], res.lengths[k],
                              rollout_s * n_env / total)
        joint = {"members": [m.name for m, *_ in live], "batch_envs": int(total),
                 "compile_s": compile_s, "rollout_s": [rollout_s]}
        print(f"[grid_eval] compiled in {compile_s:.1f} s; {total} episodes in "
              f"{rollout_s:.2f} s ({total * steps / rollout_s:.0f} env-steps/s)", flush=True)
    rolled = {m.name: todo for m, _, todo, _ in live} if joint else {}
    return [evaluate_grid(m.agent, m.seed_params, spec, m.q_axis, m.l_axis, episodes=n_sel,
                          report_episodes=n_rep, steps=steps, seed=seed, reference=reference,
                          out_dir=m.out_dir, plots=m.plots, info=m.info,
                          joint=dict(joint, seeds=rolled[m.name]) if m.name in rolled else None)
            for m in members]


def evaluate_grid(agent, seed_params, task: str | TaskSpec, q_axis=None, l_axis=None, *,
                  episodes=10, report_episodes=None, steps=1000, seed=0, reference="auto",
                  out_dir=None, plots=True, info=None, backend: str | None = None,
                  seeds_per_rollout=None, joint: dict | None = None) -> dict:
    """Score ``agent`` with each actor-params tree in ``seed_params`` (one per training seed) on
    the (q, lambda) grid of ``task`` (a spec, or a name: ``get_task(task, backend)``): one
    compiled rollout of seeds x pairs x (selection + report episodes) envs
    (``seeds_per_rollout`` seeds at a time; default all). Writes OUT/grid.json (+ PNGs) to
    ``out_dir`` (default runs/grid_eval/TASK) and returns the same dict. ``joint``:
    ``evaluate_grids``' record of the joint rollout whose saved results this call reads."""
    import jax
    import numpy as np

    spec = get_task(task, backend)
    task, env_name, backend = spec.name, spec.env, spec.backend
    if seeds_per_rollout is not None and int(seeds_per_rollout) < 1:
        raise ev.EvaluationError(f"seeds_per_rollout must be >= 1, got {seeds_per_rollout}")
    n_sel, n_rep = _episode_counts(episodes, report_episodes, steps)
    q_axis, l_axis = _axes(agent, spec, q_axis, l_axis)
    score, reference, ref_note = scorer(spec, reference)
    seeds = list(seed_params)
    env = ev.make_eval_env(env_name, steps, backend)
    evaluator = ev.make_grid_evaluator(agent, env, steps, stacked_params=True)
    qs, lams = ev.grid_pairs(q_axis, l_axis)
    n_pairs = len(qs)
    keys = ev.selection_keys(seed, n_pairs, n_sel, n_rep)
    n_env = n_pairs * (n_sel + n_rep)
    print(f"[grid_eval] {task}: {len(q_axis)} q x {len(l_axis)} λ = {n_pairs} pairs x "
          f"({n_sel} + {n_rep}) episodes x {steps} steps = {n_env} envs on "
          f"{evaluator.num_devices} {jax.devices()[0].platform} device(s), {len(seeds)} seed(s)",
          flush=True)

    out_dir = out_dir or os.path.join("runs", "grid_eval", task)
    os.makedirs(out_dir, exist_ok=True)
    partial_dir = os.path.join(out_dir, "partial")
    setup = _rollout_setup(agent, spec, q_axis, l_axis, n_sel, n_rep, steps, seed,
                           evaluator.num_devices)
    saved = _saved_rollouts(out_dir, setup, seeds, n_rep > 0)
    fingerprints, caches, done, grid_path = saved[:4]
    # seeds rolled out beside other policies just now (evaluate_grids) are not "earlier"
    joint_seeds = set(joint["seeds"]) if joint is not None else set()
    earlier = [d is not None and i not in joint_seeds for i, d in enumerate(done)]
    for i in np.flatnonzero(earlier):
        print(f"[grid_eval] seed {i}: {n_env} episodes from an earlier call ({caches[i]})",
              flush=True)
    if joint_seeds:
        print(f"[grid_eval] seed(s) {sorted(joint_seeds)}: rolled out with "
              f"{', '.join(joint['members'])}", flush=True)
    # Seeds not saved by an earlier call roll out together, seeds_per_rollout at a time (all by
    # default): one batch of S x pairs x episodes envs costs about one seed's time on a GPU.
    todo = [i for i in range(len(seeds)) if done[i] is None]
    chunk = int(seeds_per_rollout or len(seeds))
    groups = [todo[j:j + chunk] for j in range(0, len(todo), chunk)]
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = lambda x, **k: x  # noqa: E731
    compile_s, exe, exe_size, rollout_s = 0.0, None, 0, []
    for group in tqdm(groups, desc="seed groups", disable=len(groups) <= 1):
        stacked = ev.stack_seed_params([seeds[i] for i in group])
        a = evaluator.prepare(stacked, qs, lams, keys)
        if len(group) != exe_size:  # the last group may be smaller: compiled for its size
            t0 = time.perf_counter()
            exe, exe_size = evaluator.compile(a), len(group)
            dt = time.perf_counter() - t0
            compile_s += dt
            print(f"[grid_eval] compiled for {len(group)} seed(s) in {dt:.1f} s", flush=True)
        t1 = time.perf_counter()
        out = exe(*a[:4])
        jax.block_until_ready(out)
        rollout_s.append(time.perf_counter() - t1)
        res = evaluator.finish(out, a)
        for k, i in enumerate(group):  # each seed's share of the rollout's time
            done[i] = {"returns": res.returns[k], "lengths": res.lengths[k],
                       "run_s": rollout_s[-1] / len(group)}
            _save_partial(caches[i], res.returns[k], res.lengths[k], done[i]["run_s"])
        print(f"[grid_eval] seed(s) {group}: {len(group)} x {n_env} episodes in "
              f"{rollout_s[-1]:.2f} s ({len(group) * n_env * steps / rollout_s[-1]:.0f} "
              f"env-steps/s)", flush=True)
    if not groups and all(c == grid_path for c in caches):  # the earlier file, rewritten
        (compile_s, rollout_s), joint = saved.timing, saved.joint
    elif not groups and joint is not None:  # rolled out beside other policies (evaluate_grids)
        compile_s, rollout_s = joint["compile_s"], list(joint["rollout_s"])
    returns = np.stack([d["returns"] for d in done])  # (seeds, P, E_sel + E_rep)
    lengths = np.stack([d["lengths"] for d in done])
    run_s = [float(d["run_s"]) for d in done]
    scores = np.asarray(score(returns), np.float64)

    def pooled(x):  # (seeds, P, E) -> (P, seeds * E)
        return np.concatenate(list(x), axis=1)

    sel, rep = scores[:, :, :n_sel], (scores[:, :, n_sel:] if n_rep else None)
    sel_p, rep_p = pooled(sel), (pooled(rep) if n_rep else None)
    small = ev.subset_mask(qs, lams, ev.SMALL_Q, ev.SMALL_GUIDANCE)
    selection = {"full_grid": ev.selection_report(qs, lams, sel_p, rep_p),
                 "small_grid_table3": ev.selection_report(qs, lams, sel_p, rep_p, small)}
    per_seed = []
    for s in range(len(seeds)):
        per_seed.append({"seed_index": s, "full_grid": ev.selection_report(
            qs, lams, sel[s], rep[s] if n_rep else None),
            "small_grid_table3": ev.selection_report(qs, lams, sel[s], rep[s] if n_rep else None,
                                                     small), "run_s": run_s[s],
                         "from_earlier_call": earlier[s]})

    mean_sel, std_sel = ev.pair_stats(sel_p)
    pairs = []
    for p in range(n_pairs):
        row = {"q": float(qs[p]), "guidance": float(lams[p]),
               "select": {"mean": float(mean_sel[p]), "std": float(std_sel[p]),
                          "scores": sel[:, p].tolist(), "returns": returns[:, p, :n_sel].tolist(),
                          "lengths": lengths[:, p, :n_sel].tolist()}}
        if n_rep:
            m, s = ev.pair_stats(rep_p[p])
            row["report"] = {"mean": float(m), "std": float(s), "scores": rep[:, p].tolist(),
                             "returns": returns[:, p, n_sel:].tolist(),
                             "lengths": lengths[:, p, n_sel:].tolist()}
        pairs.append(row)

    result = {
        "task": task, "env": env_name, **(info or {}),
        "grid": {"q": q_axis.tolist(), "guidance": l_axis.tolist(), "pair_order": "q-major"},
        "episodes": n_sel, "report_episodes": n_rep, "steps": steps, "seed": seed,
        "reference": reference, "reference_note": ref_note, "backend": backend,
        "devices": [str(d) for d in jax.devices()], "batch_envs": n_env,
        # --xla_gpu_deterministic_ops=true makes a GPU evaluation bitwise reproducible
        # (docs/results/locomotion.md); without it the same keys give other scores
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "compile_s": compile_s, "run_s": run_s, "rollout_s": rollout_s,
        "seeds_per_rollout": chunk, "rollout_fingerprints": fingerprints,
        **({"joint_rollout": joint} if joint is not None and not groups else {}),
        "selection": selection, "per_seed": per_seed, "pairs": pairs,
    }

    _write_json(grid_path, result, indent=1)
    shutil.rmtree(partial_dir, ignore_errors=True)

    nq, nl = len(q_axis), len(l_axis)
    mean_g, std_g = mean_sel.reshape(nq, nl), std_sel.reshape(nq, nl)
    print(f"\nnormalized score ({reference} references), mean ± std over {sel_p.shape[1]} "
          f"selection episodes:")
    print(_table(q_axis, l_axis, mean_g, std_g))
    if ref_note:
        print(f"note: {ref_note}")
    for name, rep_ in selection.items():
        if rep_ is None:
            print(f"{name}: no pairs of the grid")
            continue
        o = rep_["oracle"]
        line = (f"{name} ({rep_['num_pairs']} pairs): oracle q={o['q']:g} λ={o['guidance']:g} "
                f"{o['mean']:.1f}±{o['std']:.1f}")
        if "held_out" in rep_:
            h = rep_["held_out"]
            line += (f" | held-out q={h['q']:g} λ={h['guidance']:g} "
                     f"{h['mean']:.1f}±{h['std']:.1f}"
                     f" (selected at {h['select_mean']:.1f})")
        print(line)
    print(f"compile {compile_s:.1f} s, run {sum(run_s):.2f} s; wrote {out_dir}/grid.json")

    if plots:
        o = selection["full_grid"]["oracle"]
        oi = (int(np.argmin(np.abs(q_axis - o["q"]))),
              int(np.argmin(np.abs(l_axis - o["guidance"]))))
        _plots(out_dir, q_axis, l_axis, mean_g, std_g,
               f"{task} ({reference} refs), {sel_p.shape[1]} episodes/pair", oi)
    return result
