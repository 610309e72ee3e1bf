"""Train D4RL-protocol behaviour policies (SAC) in the MJX envs and measure reference scores.

    python -m experiments.behaviour ENV --wall-seconds 180 --out DIR [--snapshot-every 6400]
    python -m experiments.behaviour ENV --physics gym --run-dir RUN --out DIR --wall-seconds 480
        # v2: Gymnasium-v5 physics (gym_mjx), resumable across calls, stops at a plateau

With ``--run-dir`` the run is resumable (``train_resumable``): each call trains for
``--wall-seconds``, then leaves an orbax checkpoint (with the replay buffer, and a light one
without it for a fresh machine) and its partial artefacts in RUN and exits with status 3; the
same command continues it. It stops when the return plateaus (``sac.plateau``: the last 20% of
env steps added < 5% of the return, on in-loop evaluations every ``--eval-every`` env steps)
or at ``--max-steps``, then scores the snapshots and writes DIR/ENV_policies.npz and
DIR/ENV_curve.json (status 0). With ``--defer-scoring`` it stops once trained (status 4) and
``--finalize --run-dir RUN --out DIR`` scores it later, on any machine (e.g. a CPU while the
GPU trains the next env). Snapshots are taken every ``--snapshot-every`` env steps up to
``--dense-until`` (medium-replay is regenerated from them), then every ``--eval-every``,
plus the final one; the expert is the highest-scored of them (``choose_expert``).

Snapshots are scored after training, in batched rollouts. Writes DIR/ENV_policies.npz (float16
actor snapshots 0..medium plus the expert, stacked on a leading axis, their env steps and
32-episode returns; medium/expert indices) and DIR/ENV_curve.json (training curve with every
snapshot's score, wall times, reference scores over 100 episodes, medium ratio). Meant for a
GPU; with tiny settings it also runs on CPU (tests/smoke).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time

import jax
import numpy as np

from experiments.common import (ArgumentParser, UserError, at_least, atomic_open, cli_main,
                                exit_status, finite_positive, input_file, output_dir,
                                output_file, read_json, write_json)
from qgdp_jax import envs
from qgdp_jax.data import behaviour_sac as sac
from qgdp_jax.data import generated as datasets


def _device() -> str:
    d = jax.devices()[0]
    return f"{d} ({d.device_kind})"


def _log(msg):
    print(msg, flush=True)


def train(env_name: str, out: str, wall_seconds: float, snapshot_every: int, max_steps: int,
          cfg: sac.SACConfig, chunk_iters: int, eval_episodes: int, ref_episodes: int,
          episode_length: int, seed: int, save_every_s: float = 30.0) -> dict:
    """SAC for ``wall_seconds``, snapshotting the (float16-rounded) actor every
    ``snapshot_every`` env steps without evaluating it; then every snapshot is scored in
    batched rollouts (``eval_episodes`` each), the expert (last snapshot) and uniform-random
    actions over ``ref_episodes``, and the medium snapshot is the one closest to 1/3 of the
    expert's return. Partial artefacts (snapshots, evals NaN) are saved every ``save_every_s``
    so a cut run can be completed with ``--finalize``."""
    t_start = time.time()
    env = envs.make_env(env_name, episode_length)
    spec = envs.env_spec(env_name)
    init, train_chunk, actor = sac.make_sac(env, spec.obs_dim, spec.action_dim, cfg)
    key = jax.random.PRNGKey(seed)
    key, k0 = jax.random.split(key)
    ts = init(k0)
    steps_per_chunk = chunk_iters * cfg.num_envs
    snaps, snap_steps, curve = [], [], []
    train_ret_sum = train_ret_cnt = 0.0
    t_train = time.time()
    next_snap = cfg.warmup_steps
    step = 0
    compile_s = None
    last_save = time.time()
    while True:
        ts, m = train_chunk(ts, chunk_iters)
        step += steps_per_chunk
        m = jax.device_get(m)
        if compile_s is None:
            compile_s = time.time() - t_train
        train_ret_sum += float(m["ret_sum"])
        train_ret_cnt += float(m["ret_cnt"])
        done = (time.time() - t_train > wall_seconds) or step >= max_steps
        if step >= next_snap or done:
            snaps.append(sac.params_to_numpy(sac.round_params(ts.actor)))
            snap_steps.append(int(step))
            tr = train_ret_sum / max(train_ret_cnt, 1)
            curve.append(dict(env_steps=step, wall_s=round(time.time() - t_train, 2),
                              train_return=tr, train_episodes=int(train_ret_cnt),
                              critic_loss=float(m["critic_loss"]), alpha=float(m["alpha"]),
                              entropy=float(m["entropy"]), q=float(m["q"])))
            if len(curve) % 10 == 1 or done:
                _log(f"[{env_name}] step {step} wall {curve[-1]['wall_s']}s train {tr:.1f} "
                     f"alpha {float(m['alpha']):.3f} q {float(m['q']):.1f}")
            train_ret_sum = train_ret_cnt = 0.0
            next_snap = step + snapshot_every
            if time.time() - last_save > save_every_s or done:
                _save(out, env_name, snaps, snap_steps, [float("nan")] * len(snaps), -1, cfg,
                      dict(env=env_name, partial=True, config=cfg._asdict(), env_steps=step,
                           chunk_iters=chunk_iters, episode_length=episode_length, seed=seed,
                           train_wall_s=round(time.time() - t_train, 2), curve=curve))
                last_save = time.time()
        if done:
            break
    train_wall = time.time() - t_train
    timing = dict(device=_device(), compile_and_first_chunk_s=round(compile_s, 2),
                  train_wall_s=round(train_wall, 2), env_steps=step)
    return _score_and_save(env_name, out, env, actor, snaps, snap_steps, curve, cfg,
                           dict(env=env_name, seed=seed, config=cfg._asdict(),
                                chunk_iters=chunk_iters, episode_length=episode_length, **timing),
                           eval_episodes, ref_episodes, episode_length, key, t_start)


def choose_expert(snap_eval) -> int:
    """The expert snapshot: the highest-scored one. A SAC actor is unsteady from one update to
    the next (walker2d's last actor scored 3,532 +- 2,095 where its snapshots of the plateau
    score 4,400-4,560 +- 20-55, docs/results/datasets_v2.md), so the last one is not taken on trust;
    its reference return is then measured again, over fresh episodes."""
    return int(np.argmax(np.asarray(snap_eval, np.float64)))


def choose_medium(snap_eval, snap_steps, expert_return: float, min_steps: int = 0) -> dict:
    """The medium snapshot: the one (the expert, last, excluded: pass the snapshots up to the
    expert) whose score is closest to 1/3 of the expert's return, among those at or after
    ``min_steps`` env steps when there are any
    (v2: the recipe's ``medium_replay_min``, so that medium-replay, the stream up to it, has
    D4RL's size; a SAC that passes 1/3 earlier then gets a medium above 1/3, as several of
    D4RL's own do). The unconstrained choice is reported beside it."""
    cand = np.asarray(snap_eval[:-1], np.float64)
    if not len(cand):
        return dict(medium_index=0, medium_rule="only the expert snapshot")
    dist = np.abs(cand - expert_return / 3.0)
    free = int(np.argmin(dist))
    late = np.flatnonzero(np.asarray(snap_steps[:len(cand)]) >= min_steps)
    if min_steps <= 0 or not len(late) or free in late:
        return dict(medium_index=free, medium_rule="closest to 1/3 of the expert")
    med = int(late[np.argmin(dist[late])])
    return dict(medium_index=med, medium_rule=f"closest to 1/3 of the expert at or after "
                f"{min_steps} env steps", unconstrained_medium_index=free,
                unconstrained_medium_ratio=float(cand[free] / expert_return))


def _score_and_save(env_name, out, env, actor, snaps, snap_steps, curve, cfg, result,
                    eval_episodes, ref_episodes, episode_length, key, t_start,
                    min_medium_steps: int = 0):
    """Score all snapshots and measure reference returns, then pick expert and medium, prune
    and write the artefacts (``select_and_save``)."""
    key, ks = jax.random.split(key)
    scores = score_snapshots(env, actor, snaps, ks, eval_episodes, ref_episodes,
                             episode_length)
    return _apply_scores_and_save(env_name, out, env, actor, snaps, snap_steps, curve, cfg,
                                  result, scores, episode_length, key, t_start,
                                  min_medium_steps)


def score_snapshots(env, actor, snaps, key, eval_episodes, ref_episodes,
                    episode_length, max_envs: int = 2048, done=None, on_group=None) -> dict:
    """Every snapshot's returns over ``eval_episodes`` episodes and the reference returns (the
    last snapshot's and uniform actions' over ``ref_episodes``), as a JSON-able record:
    eval_return / eval_std per snapshot, reference, eval_episodes, snapshot_eval_s.
    ``max_envs`` envs per compiled rollout; ``done`` / ``on_group``: to go on from a cut
    scoring (``sac.make_snapshot_evaluator``)."""
    t0 = time.time()
    flat = {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}
    # all snapshots and both references in one or two compiled calls: a batched step costs
    # about the same from 128 to 1000+ envs (docs/results/datasets_v2.md), so a 1000-step rollout is
    # the unit of cost
    ev, last_ret, rand_ret = sac.score_with_references(env, actor, flat, key, eval_episodes,
                                                       ref_episodes, episode_length,
                                                       max_envs=max_envs, done=done,
                                                       on_group=on_group)
    refs = dict(random=float(rand_ret.mean()), random_std=float(rand_ret.std()),
                expert=float(last_ret.mean()), expert_std=float(last_ret.std()),
                episodes=ref_episodes, policy="stochastic tanh-Gaussian (behaviour)",
                measured_on=_device())
    return dict(eval_return=[float(r.mean()) for r in ev], eval_std=[float(r.std()) for r in ev],
                reference=refs, eval_episodes=eval_episodes,
                snapshot_eval_s=round(time.time() - t0, 2))


def _apply_scores_and_save(env_name, out, env, actor, snaps, snap_steps, curve, cfg, result,
                           scores, episode_length, key, t_start, min_medium_steps):
    """``select_and_save`` with ``score_snapshots``' record written into the curve rows."""
    for row, m, sd in zip(curve, scores["eval_return"], scores["eval_std"]):
        row["eval_return"], row["eval_std"] = m, sd
    result.update(snapshot_eval_s=scores["snapshot_eval_s"],
                  eval_episodes=scores["eval_episodes"])
    return select_and_save(env_name, out, env, actor, snaps, snap_steps, curve, cfg, result,
                           scores["reference"], episode_length, key, t_start, min_medium_steps)


def select_and_save(env_name, out, env, actor, snaps, snap_steps, curve, cfg, result, refs,
                    episode_length, key, t_start, min_medium_steps: int = 0):
    """Given every snapshot's score (``curve`` rows' ``eval_return``) and ``refs``, the
    reference returns of the last snapshot and of uniform actions (``reference`` of a run
    record: random, random_std, expert, expert_std, episodes, ...): the expert
    (``choose_expert``; unless it is the last snapshot its reference is measured again over
    ``refs["episodes"]`` fresh episodes, and the last one's is kept as
    ``last_actor_reference``), the medium (``choose_medium`` among the snapshots before the
    expert), and the artefact: snapshots 0..medium (medium-replay regenerates from them) and
    the expert; the curve JSON keeps every snapshot's score."""
    snap_eval = np.asarray([row["eval_return"] for row in curve], np.float64)
    exp = choose_expert(snap_eval)
    refs = dict(refs)
    if exp != len(snaps) - 1:
        t0 = time.time()
        one = {k: np.asarray(v)[None] for k, v in snaps[exp].items()}
        exp_ret = sac.make_snapshot_evaluator(env, actor, int(refs["episodes"]),
                                              episode_length, 1)(
            one, jax.random.fold_in(key, exp), np.zeros(1, bool))[0]
        result.update(last_actor_reference=dict(
            env_steps=snap_steps[-1], expert=refs["expert"], expert_std=refs["expert_std"],
            episodes=refs["episodes"], measured_on=refs.get("measured_on")),
            expert_reference_s=round(time.time() - t0, 2))
        refs.update(expert=float(exp_ret.mean()), expert_std=float(exp_ret.std()),
                    expert_measured_on=_device())
    choice = choose_medium(snap_eval[:exp + 1], snap_steps[:exp + 1], refs["expert"],
                           min_medium_steps)
    med = choice["medium_index"]
    keep = list(range(med + 1)) + [exp]
    result.update(
        curve=curve, total_wall_s=round(time.time() - t_start, 2), reference=refs,
        expert_rule="the highest-scored snapshot", expert_env_steps=snap_steps[exp],
        expert_eval_return=float(snap_eval[exp]),
        **choice, medium_env_steps=snap_steps[med],
        medium_eval_return=float(snap_eval[med]),
        medium_ratio=float(snap_eval[med] / refs["expert"]), expert_index=len(keep) - 1,
        snapshots_total=len(snaps), snapshots_kept=keep)
    if min_medium_steps > 0:  # v2: does medium-replay reach D4RL's size? (before trimming tails)
        result.update(medium_replay_env_steps=snap_steps[med],
                      medium_replay_meets_d4rl_size=bool(snap_steps[med] >= min_medium_steps))
        if snap_steps[med] < min_medium_steps or snap_steps[med] > result["dense_until"]:
            _log(f"[{env_name}] warning: medium point at {snap_steps[med]} env steps (D4RL "
                 f"size {min_medium_steps}, dense snapshots up to {result['dense_until']})")
    _save(out, env_name, [snaps[i] for i in keep], [snap_steps[i] for i in keep],
          [float(snap_eval[i]) for i in keep], med, cfg, result)
    _log(f"[{env_name}] done: expert {refs['expert']:.1f} (snapshot {exp} at "
         f"{snap_steps[exp]}) random {refs['random']:.1f} medium idx {med} "
         f"({snap_eval[med]:.1f}, ratio {result['medium_ratio']:.3f}) "
         f"steps {result.get('env_steps')} snapshots {len(snaps)} "
         f"eval {result.get('snapshot_eval_s', 0):.0f}s")
    return result



def _save(out, env_name, snaps, snap_steps, snap_eval, med, cfg, result):
    """Write ENV_policies.npz and ENV_curve.json (called at every snapshot, so a killed run
    still leaves its latest state). Both writes create ``out``."""
    _write_snapshots(os.path.join(out, f"{env_name}_policies.npz"), snap_steps, snaps, cfg,
                     snap_eval=np.asarray(snap_eval, np.float64), medium_index=np.int64(med),
                     expert_index=np.int64(len(snaps) - 1))
    write_json(os.path.join(out, f"{env_name}_curve.json"), result, indent=1)



def finalize(env_name: str, out: str, eval_episodes: int, ref_episodes: int,
             episode_length: int, seed: int) -> dict:
    """Complete an artefact whose run was cut before scoring (a partial save): score every
    snapshot, measure random/expert returns, choose medium and prune, as a full run does."""
    path = input_file(os.path.join(out, f"{env_name}_policies.npz"), "--finalize --out")
    result = read_json(os.path.join(out, f"{env_name}_curve.json"), "--finalize --out")
    if not (isinstance(result, dict) and result.get("partial")):
        raise UserError(f"--finalize: {path} is already complete (not a partial save); "
                        "--finalize completes a cut run's partial save")
    snap_steps, snaps = read_snapshots(path, "--finalize")
    env = envs.make_env(env_name, episode_length)
    spec = envs.env_spec(env_name)
    cfg = record_config(result["config"])
    actor = sac.Actor(spec.action_dim, cfg.hidden)
    result.pop("partial")
    result.update(finalized_separately=True, finalized_on=_device())
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 12345)
    return _score_and_save(env_name, out, env, actor, snaps, snap_steps, result["curve"],
                           cfg, result, eval_episodes, ref_episodes, episode_length, key,
                           time.time())



def write_references(assets: str = "src/qgdp_jax/assets", recipe: str = "v1") -> dict:
    """Copy random/expert reference returns from behaviour/ENV_curve.json (v2:
    behaviour_v2/, into the ``mjx_v2`` table) into reference_scores.json (the table
    ``envs.normalized_score`` reads)."""
    path = os.path.join(assets, "reference_scores.json")
    with open(path) as f:
        table = json.load(f)
    sub, name = ("behaviour_v2", "mjx_v2") if recipe == "v2" else ("behaviour", "mjx")
    for env_name in envs.ENVS:
        cpath = os.path.join(assets, sub, f"{env_name}_curve.json")
        if not os.path.exists(cpath):
            continue
        with open(cpath) as f:
            ref = json.load(f).get("reference")
        if ref:
            table.setdefault(name, {})[env_name] = dict(
                random=ref["random"], expert=ref["expert"], random_std=ref["random_std"],
                expert_std=ref["expert_std"], episodes=ref["episodes"],
                expert_policy=f"{sub}/{env_name}_policies.npz expert snapshot, stochastic",
                measured_on=ref.get("measured_on", "unknown"))
    write_json(path, table, indent=1)
    return table



def plot_curves(assets: str = "src/qgdp_jax/assets/behaviour",
                out: str = "docs/results/behaviour/training_curves.png") -> str:
    """Return vs env steps of every ENV_curve.json in ``assets`` (a finished artefact folder
    or a folder of run records): batched evals of the float16 snapshots where scored, the
    resumable runs' evaluations (in-loop ones at the step their actor was frozen at), and the
    mean return of training episodes finished since the previous snapshot."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [e for e in envs.ENVS if os.path.exists(os.path.join(assets, f"{e}_curve.json"))]
    if not names:
        raise UserError(f"plot: no ENV_curve.json in {assets}")
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False)
    for ax, e in zip(axes[0], names):
        with open(os.path.join(assets, f"{e}_curve.json")) as f:
            d = json.load(f)
        c = d["curve"]
        x = [r["env_steps"] for r in c]
        if any("eval_return" in r for r in c):
            ax.plot(x, [r.get("eval_return", float("nan")) for r in c], "o-", ms=3,
                    label=f"snapshot eval ({d.get('eval_episodes', 32)} ep)")
        ev = d.get("evals") or []
        if ev:
            kind = "in-loop eval" if ev[0].get("in_loop") else "eval"
            ax.plot([r["env_steps"] for r in ev], [r["eval_return"] for r in ev], "D-", ms=4,
                    label=f"{kind} (actor frozen at this step)")
        tr = [r["train_return"] if r.get("train_episodes", 1) > 0 else float("nan") for r in c]
        ax.plot(x, tr, "s--", ms=2, alpha=0.6, label="training episodes (none finished = gap)")
        if d.get("medium_index") is not None and d["medium_index"] >= 0 and "eval_return" in c[0]:
            m = d["medium_index"]
            ax.plot([x[m]], [c[m]["eval_return"]], "r*", ms=14, label="medium snapshot")
        if d.get("expert_env_steps") in x and "eval_return" in c[0]:
            k = x.index(d["expert_env_steps"])
            ax.plot([x[k]], [c[k]["eval_return"]], "k^", ms=9, label="expert snapshot")
        reached = f", {d['env_steps'] / 1e6:.2f}M steps" if d.get("partial") else ""
        where = f"\non {d['device']}" if d.get("device") else ""
        ax.set_title(f"{e}: {d.get('train_wall_s', float('nan')):.0f} s SAC{reached}{where}",
                     fontsize=9)
        ax.set_xlabel("env steps")
        ax.set_ylabel("episode return")
        ax.grid(alpha=0.3)
    for ax in axes[0]:
        ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


# ----------------------------------------------------------------------------- resumable (v2)

class RunSettingsError(UserError):
    """A --run-dir holds a run made with other settings (bad input: exit 2)."""


_CFG_KEYS = ("physics", "seed", "episode_length", "chunk_iters", "snapshot_every", "dense_until",
             "eval_every")


def run_settings(physics: str, cfg: sac.SACConfig, *, seed: int, episode_length: int,
                 chunk_iters: int, snapshot_every: int, dense_until: int,
                 eval_every: int) -> dict:
    """The settings a resumable run is continued only with (``_CFG_KEYS`` and the SAC config)."""
    return dict(physics=physics, seed=seed, episode_length=episode_length,
                chunk_iters=chunk_iters, snapshot_every=snapshot_every, dense_until=dense_until,
                eval_every=eval_every, config=json.loads(json.dumps(cfg._asdict())))


def next_snapshot(step: int, snapshot_every: int, dense_until: int, sparse_every: int) -> int:
    """The env step of the snapshot after one at ``step``: every ``snapshot_every`` up to
    ``dense_until`` (the stream medium-replay regenerates), then every ``sparse_every`` (the
    candidates for the expert, ``choose_expert``)."""
    dense = step + snapshot_every
    return dense if dense <= dense_until else step + sparse_every


def check_run_dir(run_dir: str, env_name: str, want: dict) -> dict | None:
    """The run recorded in ``run_dir`` (None if it holds none yet), checked against ``want``
    (``run_settings``) before anything is built or written: RunSettingsError if it was made
    with other settings, UserError if its record is not a JSON object."""
    cpath = os.path.join(run_dir, f"{env_name}_curve.json")
    if not os.path.exists(cpath):
        return None
    prev = read_json(cpath, "--run-dir")
    if not isinstance(prev, dict):
        raise UserError(f"--run-dir {cpath}: not a run record (a JSON object)")
    config = prev.get("config")
    if isinstance(config, dict):  # a run recorded before a SACConfig field existed had its default
        config = json.loads(json.dumps(sac.SACConfig()._asdict())) | config
    have = {k: prev.get(k) for k in _CFG_KEYS} | {"config": config}
    if want != have:
        raise RunSettingsError(f"{run_dir} holds a run with other settings "
                               f"({sorted(k for k in want if want[k] != have[k])}); "
                               f"use another --run-dir")
    return prev


def catch_up_evals(env_name: str, env, actor, cfg: sac.SACConfig, run: dict, snaps: list,
                   snap_steps: list, episode_length: int, key, spacing: int,
                   plateau_frac: float, plateau_tol: float,
                   wall_s: float | None = None) -> dict | None:
    """Evaluations of the snapshots taken since the run's last evaluation, at least
    ``spacing`` env steps apart (``--eval-every``), each over ``eval_envs`` episodes of its
    stochastic policy as the in-loop groups roll it, all in one batched rollout; appended to
    ``run["evals"]`` (``in_loop`` False, ``catch_up`` True). Returns the plateau verdict over
    the evaluations then, or None when there was none to add. ``wall_s``: the training wall
    time to record (default: the run's saved ``train_wall_s``)."""
    last = run["evals"][-1]["env_steps"] if run["evals"] else -1
    pick, at = [], last
    for i, t in enumerate(snap_steps):
        if t > last and (at < 0 or t - at >= spacing):
            pick.append(i)
            at = t
    if not pick:
        return None
    t0 = time.time()
    flat = {k: np.stack([snaps[i][k] for i in pick]) for k in snaps[0]}
    r = sac.make_snapshot_evaluator(env, actor, cfg.eval_envs, episode_length,
                                    group=len(pick))(flat, key)
    wall = run.get("train_wall_s", 0.0) if wall_s is None else round(wall_s, 2)
    for i, ri in zip(pick, r):
        run["evals"].append(dict(env_steps=int(snap_steps[i]), wall_s=wall,
                                 eval_return=float(ri.mean()), eval_std=float(ri.std()),
                                 in_loop=False, catch_up=True))
    return _judge_plateau(env_name, run, plateau_frac, plateau_tol,
                          f"caught up {len(pick)} evaluations ({snap_steps[pick[0]]}-"
                          f"{snap_steps[pick[-1]]}, {time.time() - t0:.0f} s), last", r[-1])


def _judge_plateau(env_name: str, run: dict, frac: float, tol: float, head: str, r) -> dict:
    """The plateau verdict over ``run["evals"]``, kept in ``run["plateau"]`` and logged after
    ``head`` with the newest evaluation's returns ``r``."""
    pl = sac.plateau([e["env_steps"] for e in run["evals"]],
                     [e["eval_return"] for e in run["evals"]], frac, tol)
    run["plateau"] = pl
    _log(f"[{env_name}] {head} {r.mean():.1f} ± {r.std():.1f} plateau gain "
         f"{pl.get('gain', float('nan')):.1f} ({'yes' if pl['reached'] else 'no'})")
    return pl


def train_resumable(env_name: str, physics: str, run_dir: str, out: str, wall_seconds: float,
                    cfg: sac.SACConfig, *, snapshot_every: int, dense_until: int,
                    eval_every: int, max_steps: int, min_steps: int, plateau_frac: float,
                    plateau_tol: float, chunk_iters: int, eval_episodes: int,
                    ref_episodes: int, episode_length: int, seed: int, refill_steps: int,
                    full_every_s: float, save_every_s: float = 60.0,
                    defer_scoring: bool = False, score_seconds: float = 0.0,
                    catch_up_every: int = 0, score_max_envs: int = 2048) -> str:
    """SAC until the return plateaus, resumable across calls of ``wall_seconds`` each;
    returns "done" (artefacts written to ``out``), "cut" (state left in ``run_dir``) or, with
    ``defer_scoring``, "trained": training is over (final snapshot saved, ``trained`` in the
    record) and ``score_run`` is left to a later call, e.g. on a CPU (``--finalize --run-dir``).
    A run trained with less than ``score_seconds`` of ``wall_seconds`` left saves itself
    trained and returns "cut": the scoring would outlast the call, and the same command
    scores it first thing next time; so does a scoring whose next rollout would end past
    ``wall_seconds`` (``score_run``'s deadline). With in-loop evaluations, ``catch_up_every``
    > 0 also scores the snapshots since the newest evaluation every that many env steps of training
    (``catch_up_evals``): the groups' results lag ~1M env steps, a batched rollout does not.
    ``score_max_envs``: ``score_run``'s envs per compiled scoring rollout."""
    t_start = time.time()
    recipe = "v2" if physics == "gym" else "v1"
    env = datasets.make_physics_env(env_name, episode_length, physics)
    obs_dim, action_dim = datasets.obs_action_dims(env_name, recipe)
    init, train_chunk, actor = sac.make_sac(env, obs_dim, action_dim, cfg)
    evaluate = sac.make_evaluator(env, actor, eval_episodes, episode_length)
    key = jax.random.PRNGKey(seed)
    key, k0 = jax.random.split(key)
    ts = init(k0)
    run = dict(env=env_name, physics=physics, seed=seed, episode_length=episode_length,
               chunk_iters=chunk_iters, snapshot_every=snapshot_every, dense_until=dense_until,
               eval_every=eval_every, config=cfg._asdict(), partial=True, curve=[], evals=[],
               resumes=[], calls=0, train_wall_s=0.0)
    snaps, snap_steps = [], []
    full_dir, light_dir = os.path.join(run_dir, "full"), os.path.join(run_dir, "light")
    cpath = os.path.join(run_dir, f"{env_name}_curve.json")
    prev = check_run_dir(run_dir, env_name, run_settings(
        physics, cfg, seed=seed, episode_length=episode_length, chunk_iters=chunk_iters,
        snapshot_every=snapshot_every, dense_until=dense_until, eval_every=eval_every))
    held = None  # snapshots kept on the home machine (hold_snapshots)
    if prev is not None:
        run = prev
        if run.get("done") and os.path.exists(os.path.join(out, f"{env_name}_policies.npz")):
            _log(f"[{env_name}] {run_dir} is finished; artefacts in {out}")
            return "done"
        if run.get("trained"):
            if defer_scoring or run.get("snapshots_held_back"):
                _log(f"[{env_name}] {run_dir} is trained; score it with --finalize --run-dir")
                return "trained"
            res = score_run(env_name, run_dir, out, eval_episodes=eval_episodes,
                            ref_episodes=ref_episodes, max_envs=score_max_envs,
                            deadline=t_start + wall_seconds)
            return "cut" if res is None else "done"
        held = run.get("snapshots_held_back")
        snap_steps, snaps = read_snapshots(os.path.join(run_dir, f"{env_name}_policies.npz"))
        full_step, light_step = sac.latest_checkpoint(full_dir), sac.latest_checkpoint(light_dir)
        if full_step is not None and full_step >= (light_step or -1):
            ts = sac.restore_train_state(full_dir, ts, with_buffer=True)
            run["resumes"].append(dict(env_steps=int(full_step), kind="full"))
        elif light_step is not None:
            ts = sac.restore_train_state(light_dir, ts, with_buffer=False,
                                         refill_steps=refill_steps)
            run["resumes"].append(dict(env_steps=int(light_step), kind="light (buffer refilled)",
                                       refill_steps=refill_steps))
        # snapshots taken after the restored step belong to a lost stretch: drop them
        step0 = int(ts.env_steps)
        keep = [i for i, s in enumerate(snap_steps) if s <= step0]
        snaps, snap_steps = [snaps[i] for i in keep], [snap_steps[i] for i in keep]
        n_rows = len(snaps) + (held["count"] if held else 0)  # one curve row per snapshot
        run["curve"] = [r for r in run["curve"] if r["env_steps"] <= step0][:n_rows]
        run["evals"] = [r for r in run["evals"] if r["env_steps"] <= step0]
        _log(f"[{env_name}] resumed at env step {step0} ({run['resumes'][-1]['kind']})")
    run["calls"] = run.get("calls", 0) + 1
    step = int(ts.env_steps)
    caught_up = False
    if (prev is not None and cfg.eval_groups and run["resumes"]
            and run["resumes"][-1]["kind"] != "full"):
        # a light checkpoint holds no in-loop evaluations in flight: their next results would
        # come eval_length iterations (~1M env steps) later, so score the snapshots since
        # the last evaluation now, in one batched rollout
        pl = catch_up_evals(env_name, env, actor, cfg, run, snaps, snap_steps, episode_length,
                            jax.random.fold_in(jax.random.PRNGKey(seed), step), eval_every,
                            plateau_frac, plateau_tol)
        caught_up = pl is not None and pl["reached"] and step >= min_steps
    last_snap = max(snap_steps[-1] if snap_steps else -1, held["last_step"] if held else -1)
    next_snap = (next_snapshot(last_snap, snapshot_every, dense_until, eval_every)
                 if last_snap >= 0 else cfg.warmup_steps)
    next_eval = (run["evals"][-1]["env_steps"] + eval_every) if run["evals"] else eval_every
    next_catch_up = step + catch_up_every
    ret_sum = ret_cnt = 0.0
    t_train = time.time()
    wall0 = float(run.get("train_wall_s", 0.0))
    last_save = last_full = time.time()
    status = "done" if caught_up else "cut"

    def save(full: bool):
        run["train_wall_s"] = round(wall0 + time.time() - t_train, 2)
        run["env_steps"] = step
        if snaps:
            _save(run_dir, env_name, snaps, snap_steps, [float("nan")] * len(snaps), -1, cfg, run)
        else:
            write_json(cpath, run, indent=1)
        sac.save_train_state(light_dir, ts, step, with_buffer=False)
        if full:
            sac.save_train_state(full_dir, ts, step, with_buffer=True)

    while not caught_up:
        ts, m = train_chunk(ts, chunk_iters)
        step = int(ts.env_steps)
        m = jax.device_get(m)
        ret_sum += float(m["ret_sum"])
        ret_cnt += float(m["ret_cnt"])
        if step >= next_snap:
            snaps.append(sac.params_to_numpy(sac.round_params(ts.actor)))
            snap_steps.append(step)
            run["curve"].append(dict(env_steps=step, wall_s=round(wall0 + time.time() - t_train, 2),
                                     train_return=ret_sum / max(ret_cnt, 1),
                                     train_episodes=int(ret_cnt), alpha=float(m["alpha"]),
                                     q=float(m["q"]), critic_loss=float(m["critic_loss"])))
            ret_sum = ret_cnt = 0.0
            next_snap = next_snapshot(step, snapshot_every, dense_until, eval_every)
        finished = step >= max_steps
        ended = sac.finished_evals(m)  # in-loop evaluations (cfg.eval_groups > 0)
        for frozen_at, r in ended:
            run["evals"].append(dict(env_steps=frozen_at,
                                     wall_s=round(wall0 + time.time() - t_train, 2),
                                     eval_return=float(r.mean()), eval_std=float(r.std()),
                                     in_loop=True))
        if ended and catch_up_every:  # a group's result may be older than a caught-up one
            run["evals"].sort(key=lambda e: e["env_steps"])
        if ended:
            pl = _judge_plateau(env_name, run, plateau_frac, plateau_tol,
                                f"step {step} eval of step {ended[-1][0]}", ended[-1][1])
            finished |= pl["reached"] and step >= min_steps
        if cfg.eval_groups and catch_up_every and step >= next_catch_up:
            pl = catch_up_evals(env_name, env, actor, cfg, run, snaps, snap_steps,
                                episode_length, jax.random.fold_in(jax.random.PRNGKey(seed),
                                                                   step), eval_every,
                                plateau_frac, plateau_tol, wall0 + time.time() - t_train)
            finished |= pl is not None and pl["reached"] and step >= min_steps
            next_catch_up = step + catch_up_every
        if not cfg.eval_groups and step >= next_eval:
            key, ke = jax.random.split(key)
            r = np.asarray(evaluate(sac.round_params(ts.actor), ke))
            run["evals"].append(dict(env_steps=step, wall_s=round(wall0 + time.time() - t_train, 2),
                                     eval_return=float(r.mean()), eval_std=float(r.std())))
            next_eval = step + eval_every
            pl = _judge_plateau(env_name, run, plateau_frac, plateau_tol, f"step {step} eval", r)
            finished |= pl["reached"] and step >= min_steps
        if finished:
            status = "done"
            break
        if time.time() - t_start > wall_seconds:
            break
        if time.time() - last_save > save_every_s:
            full = time.time() - last_full > full_every_s
            save(full)
            last_save = time.time()
            last_full = last_full if not full else last_save
    if status == "cut":
        save(True)
        _log(f"[{env_name}] cut at env step {step} after {time.time() - t_start:.0f} s; "
             f"the same command resumes it")
        return status
    if not snap_steps or snap_steps[-1] != step:
        snaps.append(sac.params_to_numpy(sac.round_params(ts.actor)))
        snap_steps.append(step)
        run["curve"].append(dict(env_steps=step, wall_s=round(wall0 + time.time() - t_train, 2),
                                 train_return=ret_sum / max(ret_cnt, 1),
                                 train_episodes=int(ret_cnt)))
    run["trained"] = True
    run["stopped"] = "plateau" if step < max_steps else "max_steps"
    run["device"] = _device()  # of the call that finished training
    save(False)
    if defer_scoring or held:  # held-back snapshots: scoring needs them, on the home machine
        _log(f"[{env_name}] trained to env step {step}; score it with --finalize --run-dir"
             + (" after `unhold`" if held else ""))
        return "trained"
    if time.time() - t_start + score_seconds > wall_seconds:
        _log(f"[{env_name}] trained to env step {step}; too little time left to score it "
             f"(--score-seconds {score_seconds:g}): the same command scores it")
        return "cut"
    res = score_run(env_name, run_dir, out, eval_episodes=eval_episodes,
                    ref_episodes=ref_episodes, t_start=t_start, max_envs=score_max_envs,
                    deadline=t_start + wall_seconds)
    return "cut" if res is None else "done"


class _ScoringCut(Exception):
    """score_run's deadline came before its next rollout would end."""


def score_run(env_name: str, run_dir: str, out: str, *, eval_episodes: int, ref_episodes: int,
              t_start: float | None = None, max_envs: int = 2048,
              deadline: float | None = None) -> dict | None:
    """Score a trained resumable run (``train_resumable``'s record says ``trained``) on this
    machine: every snapshot (``eval_episodes`` each), the expert's and uniform actions'
    reference returns (``ref_episodes``), the medium choice, the medium-replay size check;
    writes ``out``/ENV_policies.npz and ENV_curve.json and marks the run done. ``max_envs``
    envs per compiled rollout. Each rollout's returns are kept in the run record (``scoring``:
    its settings, the rollouts measured, then the scores) as soon as they are measured, so a
    call cut during the scoring (ant's outlasts a 10-minute call) goes on from there, to the
    same numbers; other settings measure again. ``deadline`` (a ``time.time()``): a rollout
    is not started when the longest one of this call would end past it; the scoring then
    returns None, its rollouts so far kept (the call's time goes to saving, not to a rollout
    the limit would kill)."""
    cpath = os.path.join(run_dir, f"{env_name}_curve.json")
    run = read_json(cpath, "--run-dir")
    if not (isinstance(run, dict) and run.get("trained")):
        raise UserError(f"--finalize --run-dir: {run_dir} holds no trained run (its record "
                        f"says it is still training; resume it without --finalize)")
    if run.get("snapshots_held_back"):
        raise UserError(f"--finalize --run-dir: {run_dir}'s snapshots are held back "
                        f"elsewhere; put them back first: python -m experiments.behaviour "
                        f"unhold {env_name} {run_dir} HELD.npz")
    t_start = time.time() if t_start is None else t_start
    physics, episode_length = run["physics"], int(run["episode_length"])
    recipe = "v2" if physics == "gym" else "v1"
    env = datasets.make_physics_env(env_name, episode_length, physics)
    _, action_dim = datasets.obs_action_dims(env_name, recipe)
    cfg = record_config(run["config"])
    actor = sac.Actor(action_dim, cfg.hidden)
    snap_steps, snaps = read_snapshots(os.path.join(run_dir, f"{env_name}_policies.npz"))
    step = int(run["env_steps"])
    result = {k: v for k, v in run.items()
              if k not in ("partial", "curve", "done", "trained", "scoring")}
    result.update(device=run.get("device", _device()), scored_on=_device(), env_steps=step,
                  train_wall_s=run["train_wall_s"])
    key = jax.random.fold_in(jax.random.PRNGKey(int(run["seed"])), 12345)
    want = (datasets.recipes.load_recipe("v2")["envs"][env_name]["medium_replay_min"]
            if physics == "gym" else 0)
    key, ks = jax.random.split(key)   # as _score_and_save splits it: the same draws
    settings = [len(snaps), eval_episodes, ref_episodes, max_envs]
    rec = run.get("scoring")
    if not rec or rec["settings"] != settings:   # none yet, or measured otherwise
        rec = run["scoring"] = dict(settings=settings, groups={})
    if "scores" in rec:
        _log(f"[{env_name}] snapshot scores from the run record ({len(snaps)} snapshots)")
    else:
        done = {int(k): v for k, v in rec["groups"].items()}
        if done:
            _log(f"[{env_name}] {len(done)} scoring rollouts from the run record")

        rows = sac.scoring_rows(len(snaps), eval_episodes, ref_episodes)
        group = sac.scoring_group(rows, eval_episodes, max_envs)
        last_start = (rows - 1) // group * group
        timing = dict(t=time.time(), longest=0.0)

        def keep(start, returns):
            rec["groups"][str(start)] = np.asarray(returns).tolist()
            write_json(cpath, run, indent=1)
            now = time.time()
            timing["longest"] = max(timing["longest"], now - timing["t"])
            timing["t"] = now
            if deadline is not None and start < last_start and now + timing["longest"] > deadline:
                raise _ScoringCut
        try:
            rec["scores"] = score_snapshots(env, actor, snaps, ks, eval_episodes, ref_episodes,
                                            episode_length, max_envs=max_envs, done=done,
                                            on_group=keep)
        except _ScoringCut:
            _log(f"[{env_name}] {len(rec['groups'])} of {last_start // group + 1} scoring "
                 f"rollouts measured; the next would end past the call's time: the same "
                 f"command goes on")
            return None
        del rec["groups"]
        write_json(cpath, run, indent=1)
        _log(f"[{env_name}] scored {len(snaps)} snapshots in "
             f"{rec['scores']['snapshot_eval_s']:.0f} s (kept in the run record)")
    res = _apply_scores_and_save(env_name, out, env, actor, snaps, snap_steps, run["curve"],
                                 cfg, result, rec["scores"], episode_length, key, t_start,
                                 min_medium_steps=want)
    run["done"] = True
    write_json(cpath, run, indent=1)
    return res


def reselect(env_name: str, policies: str, scored: str, out: str) -> dict:
    """The artefact of a v2 run already scored under the last-actor rule, by the current one
    (``select_and_save``): ``policies``, the run's ENV_policies.npz with every snapshot (its
    run folder's, before pruning), and ``scored``, the ENV_curve.json its scoring wrote (every
    snapshot's score, the references). Only the expert's reference is rolled (when it is not
    the last actor); the snapshot scores are the recorded ones."""
    res = read_json(input_file(scored, "reselect SCORED.json"), "reselect SCORED.json")
    if not (isinstance(res, dict) and "reference" in res and res.get("physics") == "gym"):
        raise UserError(f"reselect: {scored} is not a scored v2 run record (physics gym, "
                        f"with reference returns)")
    snap_steps, snaps = read_snapshots(input_file(policies, "reselect POLICIES.npz"),
                                       "reselect POLICIES.npz")
    curve = res["curve"]
    if snap_steps != [r["env_steps"] for r in curve]:
        raise UserError(f"reselect: {policies} holds {len(snap_steps)} snapshots, {scored}'s "
                        f"curve {len(curve)} rows at other env steps (a pruned artefact?)")
    episode_length = int(res["episode_length"])
    env = datasets.make_physics_env(env_name, episode_length, "gym")
    cfg = record_config(res["config"])
    actor = sac.Actor(datasets.obs_action_dims(env_name, "v2")[1], cfg.hidden)
    for k in ("last_actor_reference", "expert_reference_s", "unconstrained_medium_index",
              "unconstrained_medium_ratio"):
        res.pop(k, None)
    res["reselected_on"] = _device()
    key = jax.random.fold_in(jax.random.PRNGKey(int(res["seed"])), 12345)
    want = datasets.recipes.load_recipe("v2")["envs"][env_name]["medium_replay_min"]
    # the key _score_and_save hands on after its scoring split; t_start such that
    # total_wall_s adds this reselection to the run's recorded total
    return select_and_save(env_name, out, env, actor, snaps, snap_steps, curve, cfg, res,
                           res["reference"], episode_length, jax.random.split(key)[0],
                           time.time() - float(res.get("total_wall_s", 0.0)), want)


def record_config(config: dict) -> sac.SACConfig:
    """The SACConfig a run record's ``config`` describes (JSON lists back to tuples; fields
    the record predates take their defaults)."""
    return sac.SACConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in config.items()})


def read_snapshots(path: str, what: str | None = None) -> tuple[list[int], list[dict]]:
    """(env steps, float16 actor dicts) of an ENV_policies.npz; ([], []) if there is none.
    An unreadable file is a UserError naming ``what`` (the flag) and the path."""
    if not os.path.exists(path):
        return [], []
    try:
        z = np.load(path)
        steps = [int(x) for x in z["snap_steps"]]
        return steps, [{k[6:]: z[k][i] for k in z.files if k.startswith("actor/")}
                       for i in range(len(steps))]
    except (OSError, ValueError, KeyError) as e:
        raise UserError(f"{what + ': ' if what else ''}{path} is not a readable .npz "
                        f"({e})") from None


def _union(a: tuple[list, list], b: tuple[list, list]) -> tuple[list[int], list[dict]]:
    by_step = dict(zip(*a)) | dict(zip(*b))
    steps = sorted(by_step)
    return steps, [by_step[t] for t in steps]


def _run_record(env_name: str, run_dir: str) -> dict:
    run = read_json(os.path.join(run_dir, f"{env_name}_curve.json"), "RUN")
    if not isinstance(run, dict) or "curve" not in run:
        raise UserError(f"{run_dir}: no {env_name} run record (ENV_curve.json with a curve)")
    return run


def hold_snapshots(env_name: str, run_dir: str, held: str) -> dict:
    """Move a resumable run's snapshots out of ``run_dir`` into ``held`` (merged with what it
    holds, by env step) and note them in the record: a run whose dense snapshots (10-13 MB)
    stay on the home machine travels to a fresh GPU machine as its light checkpoint and
    record (~3 MB). Training then goes on there; scoring needs them back (``unhold``)."""
    run = _run_record(env_name, run_dir)
    path = os.path.join(run_dir, f"{env_name}_policies.npz")
    steps, snaps = _union(read_snapshots(held), read_snapshots(path))
    if not steps:
        raise UserError(f"hold: {run_dir} and {held} hold no snapshots")
    cfg = record_config(run["config"])
    os.makedirs(os.path.dirname(os.path.abspath(held)), exist_ok=True)
    _write_snapshots(held, steps, snaps, cfg)
    if os.path.exists(path):
        os.remove(path)
    run["snapshots_held_back"] = dict(count=len(steps), last_step=steps[-1])
    write_json(os.path.join(run_dir, f"{env_name}_curve.json"), run, indent=1)
    return run["snapshots_held_back"]


def unhold_snapshots(env_name: str, run_dir: str, held: str) -> int:
    """Inverse of ``hold_snapshots``: ``held``'s snapshots and those taken since (in
    ``run_dir``) back into ``run_dir``, one per curve row as the record has them."""
    run = _run_record(env_name, run_dir)
    if not run.get("snapshots_held_back"):
        raise UserError(f"unhold: {run_dir}'s record holds no held-back snapshots")
    input_file(held, "unhold HELD.npz")
    path = os.path.join(run_dir, f"{env_name}_policies.npz")
    steps, snaps = _union(read_snapshots(held), read_snapshots(path))
    rows = [r["env_steps"] for r in run["curve"]]
    if steps != rows:
        raise UserError(f"unhold: {held} and {run_dir} give snapshots at {len(steps)} env steps, "
                        f"the record's curve has {len(rows)} rows (another run's file?)")
    run.pop("snapshots_held_back")
    cfg = record_config(run["config"])
    _save(run_dir, env_name, snaps, steps, [float("nan")] * len(snaps), -1, cfg, run)
    return len(steps)


def _write_snapshots(path, steps, snaps, cfg, **extra):
    """float16 actor snapshots stacked on a leading axis, their env steps and the run's
    num_envs / warm-up / hidden (the layout ``read_snapshots`` and ``load_behaviour`` read),
    plus ``extra`` arrays (an artefact's scores and medium/expert indices)."""
    arrays = {name: np.stack([s[name] for s in snaps]) for name in snaps[0]}
    with atomic_open(path, "wb") as f:
        np.savez_compressed(f, snap_steps=np.asarray(steps, np.int64), **extra,
                            num_envs=np.int64(cfg.num_envs),
                            warmup_steps=np.int64(cfg.warmup_steps),
                            hidden=np.asarray(cfg.hidden, np.int64),
                            **{f"actor/{k}": v for k, v in arrays.items()})


@cli_main
def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["plot"]:  # python -m experiments.behaviour plot [ASSETS [OUT.png]]
        if len(argv) > 3:
            raise UserError(f"plot [ASSETS [OUT.png]]: too many arguments: {' '.join(argv[1:])}")
        kw = dict(zip(("assets", "out"), argv[1:]))
        if "out" in kw:
            output_file(kw["out"], "plot OUT.png")
        print(plot_curves(**kw))
        return 0
    if argv[:1] in (["hold"], ["unhold"]):  # python -m experiments.behaviour hold ENV RUN HELD
        if len(argv) != 4 or argv[1] not in envs.ENVS:
            raise UserError(f"{argv[0]} ENV RUN_DIR HELD.npz (ENV one of {', '.join(envs.ENVS)})"
                            f", got {' '.join(argv[1:])!r}")
        if argv[0] == "hold":
            print(json.dumps(hold_snapshots(*argv[1:])))
        else:
            print(f"{unhold_snapshots(*argv[1:])} snapshots back in {argv[2]}")
        return 0
    if argv[:1] == ["reselect"]:  # python -m experiments.behaviour reselect ENV NPZ JSON OUT
        if len(argv) != 5 or argv[1] not in envs.ENVS:
            raise UserError(f"reselect ENV POLICIES.npz SCORED.json OUT_DIR (ENV one of "
                            f"{', '.join(envs.ENVS)}), got {' '.join(argv[1:])!r}")
        output_dir(argv[4], "reselect OUT_DIR")
        res = reselect(*argv[1:])
        print(json.dumps({k: res[k] for k in ("expert_env_steps", "reference", "medium_index",
                                               "medium_env_steps", "medium_ratio")}, indent=1))
        return 0
    if argv[:1] == ["references"]:  # python -m experiments.behaviour references [ASSETS [v2]]
        assets = argv[1] if len(argv) > 1 else "src/qgdp_jax/assets"
        rec = argv[2] if len(argv) > 2 else "v1"
        if rec not in ("v1", "v2") or len(argv) > 3:
            raise UserError(f"references [ASSETS [v1|v2]]: the recipe is v1 or v2, got "
                            f"{' '.join(argv[2:])!r}")
        input_file(os.path.join(assets, "reference_scores.json"), "references ASSETS")
        output_dir(assets, "references ASSETS")
        print(json.dumps(write_references(assets, rec)["mjx_v2" if rec == "v2" else "mjx"],
                         indent=1))
        return 0
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("env", choices=envs.ENVS)
    p.add_argument("--out", required=True)
    p.add_argument("--wall-seconds", type=float, default=180)
    p.add_argument("--max-steps", type=int, default=10_000_000)
    p.add_argument("--snapshot-every", type=int, default=6_400)
    p.add_argument("--num-envs", type=int, default=128)
    p.add_argument("--updates-per-iter", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--buffer-size", type=int, default=1_000_000)
    p.add_argument("--warmup-steps", type=int, default=10_240)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--discount", type=float, default=0.99)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--chunk-iters", type=int, default=50)
    p.add_argument("--eval-episodes", type=int, default=32)
    p.add_argument("--ref-episodes", type=int, default=100)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--finalize", action="store_true",
                   help="no training: add reference scores/medium choice to a cut run in --out; "
                        "with --run-dir, score a trained run (see --defer-scoring) into --out")
    p.add_argument("--defer-scoring", action="store_true",
                   help="with --run-dir: stop once trained (exit 4) and leave the scoring of the "
                        "snapshots to a later --finalize --run-dir, e.g. on another machine")
    p.add_argument("--score-seconds", type=float, default=0.0,
                   help="with --run-dir: a run trained with less than this left of "
                        "--wall-seconds is saved trained and scored by the next call (exit 3) "
                        "instead of scored past the call's end")
    p.add_argument("--physics", choices=("brax", "gym"), default="brax",
                   help="brax: brax's MJX envs (v1 datasets); gym: Gymnasium-v5 physics "
                        "(qgdp_jax.envs.gym_mjx, v2 datasets; needs --run-dir)")
    p.add_argument("--run-dir", help="resumable run folder (orbax checkpoints, partial artefacts)")
    p.add_argument("--dense-until", type=int, default=600_000,
                   help="snapshot every --snapshot-every env steps up to here (medium-replay), "
                        "every --eval-every after it")
    p.add_argument("--eval-every", type=int, default=102_400,
                   help="evaluation (plateau criterion) every this many env steps, unless "
                        "--eval-groups; past --dense-until, a snapshot (expert candidate) "
                        "every this many env steps too")
    p.add_argument("--eval-groups", type=int, default=0,
                   help="evaluate in the loop instead: this many groups of --eval-episodes envs "
                        "ride in the training envs' physics step, each rolling a frozen actor "
                        "for --episode-length steps, staggered so one ends every "
                        "episode-length / groups iterations (--eval-every then only spaces "
                        "the snapshots past --dense-until)")
    p.add_argument("--catch-up-every", type=int, default=0,
                   help="with --eval-groups: every this many env steps of training, also score "
                        "the snapshots since the newest evaluation in one batched rollout "
                        "(the groups' results come episode-length iterations late); 0: off")
    p.add_argument("--score-max-envs", type=int, default=2048,
                   help="envs per compiled rollout when the snapshots are scored; each "
                        "rollout's returns are kept in the run record, so a smaller value "
                        "splits a long scoring over calls (the numbers depend on it)")
    p.add_argument("--plateau-frac", type=float, default=0.2)
    p.add_argument("--plateau-tol", type=float, default=0.05)
    p.add_argument("--min-steps", type=int, default=1_000_000,
                   help="no plateau stop before this many env steps")
    p.add_argument("--refill-steps", type=int, default=51_200,
                   help="after a resume from the light checkpoint (no buffer): env steps of the "
                        "current policy collected before updates resume")
    p.add_argument("--full-checkpoint-every", type=float, default=240.0,
                   help="seconds between checkpoints that include the replay buffer")
    a = p.parse_args(argv)
    for flag in ("max_steps", "snapshot_every", "num_envs", "updates_per_iter", "batch_size",
                 "buffer_size", "chunk_iters", "eval_episodes", "ref_episodes", "episode_length",
                 "score_max_envs"):
        at_least(getattr(a, flag), 1, "--" + flag.replace("_", "-"))
    at_least(a.warmup_steps, 0, "--warmup-steps")
    at_least(a.seed, 0, "--seed")
    at_least(a.eval_groups, 0, "--eval-groups")
    if a.eval_groups > a.episode_length:
        raise UserError(f"--eval-groups {a.eval_groups} exceeds --episode-length "
                        f"{a.episode_length} (groups start episode-length / groups steps apart)")
    if a.eval_groups and not a.run_dir:
        raise UserError("--eval-groups needs --run-dir (the resumable trainer)")
    at_least(min(a.hidden), 1, "--hidden")
    for flag in ("wall_seconds", "lr"):
        finite_positive(getattr(a, flag), "--" + flag.replace("_", "-"))
    if not 0.0 <= a.discount <= 1.0:
        raise UserError(f"--discount must lie in [0, 1], got {a.discount}")
    for flag in ("dense_until", "eval_every"):
        at_least(getattr(a, flag), 1, "--" + flag.replace("_", "-"))
    for flag in ("min_steps", "refill_steps", "catch_up_every"):
        at_least(getattr(a, flag), 0, "--" + flag.replace("_", "-"))
    finite_positive(a.full_checkpoint_every, "--full-checkpoint-every")
    if not 0.0 < a.plateau_frac <= 1.0:
        raise UserError(f"--plateau-frac must lie in (0, 1], got {a.plateau_frac}")
    if not (math.isfinite(a.plateau_tol) and a.plateau_tol >= 0):
        raise UserError(f"--plateau-tol must be a finite number >= 0, got {a.plateau_tol}")
    if a.physics != "brax" and not a.run_dir and not a.finalize:
        raise UserError("--physics gym needs --run-dir (the resumable trainer)")
    output_dir(a.out, "--out")
    if a.finalize and a.run_dir:
        score_run(a.env, a.run_dir, a.out, eval_episodes=a.eval_episodes,
                  ref_episodes=a.ref_episodes, max_envs=a.score_max_envs)
        return 0
    if a.finalize:
        finalize(a.env, a.out, a.eval_episodes, a.ref_episodes, a.episode_length, a.seed)
        return 0
    if a.defer_scoring and not a.run_dir:
        raise UserError("--defer-scoring needs --run-dir (the resumable trainer)")
    cfg = sac.SACConfig(num_envs=a.num_envs, updates_per_iter=a.updates_per_iter,
                        batch_size=a.batch_size, buffer_size=a.buffer_size,
                        warmup_steps=a.warmup_steps, discount=a.discount, lr=a.lr,
                        hidden=tuple(a.hidden), eval_groups=a.eval_groups,
                        eval_envs=a.eval_episodes, eval_length=a.episode_length)
    if a.run_dir:
        output_dir(a.run_dir, "--run-dir")
        check_run_dir(a.run_dir, a.env, run_settings(
            a.physics, cfg, seed=a.seed, episode_length=a.episode_length,
            chunk_iters=a.chunk_iters, snapshot_every=a.snapshot_every,
            dense_until=a.dense_until, eval_every=a.eval_every))
        return {"done": 0, "cut": 3, "trained": 4}[_run_resumable(a, cfg)]
    train(a.env, a.out, a.wall_seconds, a.snapshot_every, a.max_steps, cfg, a.chunk_iters,
          a.eval_episodes, a.ref_episodes, a.episode_length, a.seed)
    return 0


def _run_resumable(a, cfg):
    return train_resumable(
            a.env, a.physics, a.run_dir, a.out, a.wall_seconds, cfg,
            snapshot_every=a.snapshot_every,
            dense_until=a.dense_until, eval_every=a.eval_every, max_steps=a.max_steps,
            min_steps=a.min_steps, plateau_frac=a.plateau_frac, plateau_tol=a.plateau_tol,
            chunk_iters=a.chunk_iters, eval_episodes=a.eval_episodes,
            ref_episodes=a.ref_episodes, episode_length=a.episode_length, seed=a.seed,
            refill_steps=a.refill_steps, full_every_s=a.full_checkpoint_every,
            defer_scoring=a.defer_scoring, score_seconds=a.score_seconds,
            catch_up_every=a.catch_up_every, score_max_envs=a.score_max_envs)


if __name__ == "__main__":
    sys.exit(exit_status(main()))
