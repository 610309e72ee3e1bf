"""Train the AntMaze goal-reaching ant (SAC on the directional task) and score the BFS controller.

    python -m experiments.antmaze_expert train --out DIR [--wall-seconds 500] [--resume]
    python -m experiments.antmaze_expert evaluate --out DIR [--mazes umaze medium large]
        [--episodes 100] [--noise 0.0] [--assets DIR]

``train`` runs ``sac.make_sac`` on ``antmaze.AntDirectionEnv`` for ``--wall-seconds`` (counted
from the start of training: env build, init and compiles included; it stops before a chunk
that would end past it, by the last chunk's time; a final 1000-step evaluation of the
deterministic policy follows unless ``--eval-episodes 0``; ``--eval-groups K`` evaluates in
the loop instead, at almost no cost, as the v2 behaviour runs do) and writes
DIR/ant_expert.npz (float16 actor, the artefact ``antmaze.load_expert`` reads),
DIR/ant_expert.json (curve, settings, device, timings) and DIR/ant_expert_state.npz (networks,
optimizers, temperature, env-step count: ``--resume`` continues from it; the replay buffer is
not saved, so a resumed run refills it with its current policy). Saves every
``--save-every-s`` seconds, so a cut run leaves its latest state.

``evaluate`` rolls the controller (BFS waypoints + the expert's mean action, plus N(0, noise^2)
clipped when ``--noise`` > 0) on each maze's evaluation task (start at the origin, the task's
goal with D4RL's noise per episode, 700/1000 steps) and writes DIR/controller_success.json
after each maze (mazes already in it are skipped unless ``--force``). Errors: one line, exit 2.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from experiments.common import (ArgumentParser, UserError, at_least, atomic_open, cli_main,
                                exit_status, finite_positive, input_file, output_dir, write_json)

MAZE_TASK = {"umaze": "antmaze-umaze", "medium": "antmaze-medium-play",
             "large": "antmaze-large-play"}


def _device() -> str:
    import jax
    d = jax.devices()[0]
    return f"{d} ({d.device_kind})"


def _save_state(path: str, ts, extra: dict) -> None:
    import jax
    leaves = jax.tree_util.tree_leaves((ts.actor, ts.critic, ts.target, ts.log_alpha,
                                        ts.actor_opt, ts.critic_opt, ts.alpha_opt,
                                        ts.env_steps))
    with atomic_open(path, "wb") as f:
        np.savez(f, meta=json.dumps(extra), **{f"leaf_{i:04d}": np.asarray(x)
                                                for i, x in enumerate(leaves)})


def _load_state(path: str, ts):
    import jax
    import jax.numpy as jnp
    z = np.load(path)
    part = (ts.actor, ts.critic, ts.target, ts.log_alpha, ts.actor_opt, ts.critic_opt,
            ts.alpha_opt, ts.env_steps)
    treedef = jax.tree_util.tree_structure(part)
    n = treedef.num_leaves
    names = sorted(k for k in z.files if k.startswith("leaf_"))
    if len(names) != n:
        from qgdp_jax.data import DataError
        raise DataError(f"{path} holds {len(names)} arrays, this run needs {n} "
                        f"(other --hidden?)")
    p = jax.tree_util.tree_unflatten(treedef, [jnp.asarray(z[k]) for k in names])
    ts = ts._replace(actor=p[0], critic=p[1], target=p[2], log_alpha=p[3], actor_opt=p[4],
                     critic_opt=p[5], alpha_opt=p[6], env_steps=p[7])
    return ts, json.loads(str(z["meta"]))


def _save_artefact(out: str, ts, hidden, result: dict) -> None:
    from qgdp_jax.data import behaviour_sac as sac
    flat = sac.params_to_numpy(sac.round_params(ts.actor))
    with atomic_open(os.path.join(out, "ant_expert.npz"), "wb") as f:
        np.savez_compressed(f, hidden=np.asarray(hidden, np.int64),
                            env_steps=np.int64(int(ts.env_steps)),
                            **{f"actor/{k}": v for k, v in flat.items()})
    write_json(os.path.join(out, "ant_expert.json"), result, indent=1)


def train(a) -> dict:
    t_start = time.time()   # --wall-seconds counts from here: env build, init, compiles
    import jax
    from qgdp_jax.envs import antmaze
    from qgdp_jax.data import behaviour_sac as sac
    from qgdp_jax.data import DataError
    state_path = os.path.join(a.out, "ant_expert_state.npz")
    if a.resume and not os.path.exists(state_path):
        raise DataError(f"--resume but no {state_path}")
    os.makedirs(a.out, exist_ok=True)
    dcfg = antmaze.DirectionConfig(resample_every=a.resample_every,
                                   ctrl_cost_weight=a.ctrl_cost, healthy_reward=a.healthy_reward,
                                   episode_length=a.episode_length)
    env = antmaze.make_direction_env(dcfg)
    cfg = sac.SACConfig(num_envs=a.num_envs, updates_per_iter=a.updates_per_iter,
                        batch_size=a.batch_size, buffer_size=a.buffer_size,
                        warmup_steps=a.warmup_steps, lr=a.lr, hidden=tuple(a.hidden),
                        eval_groups=a.eval_groups, eval_envs=a.eval_group_envs,
                        eval_length=dcfg.episode_length)
    init, train_chunk, actor = sac.make_sac(env, antmaze.OBS_DIM, antmaze.ACTION_DIM, cfg)
    key = jax.random.PRNGKey(a.seed)
    curve, evals, wall_before = [], [], 0.0
    ts = init(jax.random.fold_in(key, 0))
    if a.resume:
        ts, meta = _load_state(state_path, ts)
        curve, wall_before = meta["curve"], meta["train_wall_s"]
        evals = meta.get("evals", [])
        # a fresh key stream per resume (the buffer restarts empty anyway)
        ts = ts._replace(key=jax.random.fold_in(key, len(curve) + 1))
        print(f"resumed at {int(ts.env_steps)} env steps", flush=True)
    result = dict(direction_task=dcfg._asdict(), sac=cfg._asdict(), seed=a.seed,
                  device=_device())
    t0 = time.time()
    last_save = t0
    ret_sum = ret_cnt = 0.0
    while True:
        t_chunk = time.time()
        ts, m = train_chunk(ts, a.chunk_iters)
        m = jax.device_get(m)
        chunk_s = time.time() - t_chunk   # the next chunk's estimate (the first compiles too)
        ret_sum += float(m["ret_sum"])
        ret_cnt += float(m["ret_cnt"])
        wall = time.time() - t0
        for frozen_at, r in sac.finished_evals(m):  # in-loop evaluations (--eval-groups)
            evals.append(dict(env_steps=frozen_at, wall_s=round(wall_before + wall, 1),
                              eval_return=float(r.mean()), eval_std=float(r.std())))
            print(f"eval of step {frozen_at}: return {r.mean():.1f} +- {r.std():.1f} "
                  f"({len(r)} episodes, stochastic)", flush=True)
        # stop before a chunk that would end past --wall-seconds: a run killed mid-chunk
        # loses everything since its last save
        done = (time.time() - t_start + chunk_s > a.wall_seconds
                or int(ts.env_steps) >= a.max_steps)
        if time.time() - last_save > a.save_every_s or done:
            curve.append(dict(env_steps=int(ts.env_steps), wall_s=round(wall_before + wall, 1),
                              train_return=ret_sum / max(ret_cnt, 1.0),
                              train_episodes=int(ret_cnt), alpha=float(m["alpha"]),
                              q=float(m["q"]), critic_loss=float(m["critic_loss"]),
                              num_envs=cfg.num_envs, updates_per_iter=cfg.updates_per_iter))
            ret_sum = ret_cnt = 0.0
            print(f"step {curve[-1]['env_steps']} wall {curve[-1]['wall_s']}s return "
                  f"{curve[-1]['train_return']:.1f} alpha {curve[-1]['alpha']:.3f}", flush=True)
            meta = dict(curve=curve, evals=evals, train_wall_s=wall_before + wall)
            _save_state(state_path, ts, meta)
            result.update(curve=curve, evals=evals, train_wall_s=round(wall_before + wall, 1),
                          env_steps=int(ts.env_steps))
            _save_artefact(a.out, ts, cfg.hidden, result)
            last_save = time.time()
        if done:
            break
    if a.eval_episodes == 0:  # no separate rollout (a 1000-step one costs ~3 min on a GPU)
        print(f"done: {int(ts.env_steps)} env steps", flush=True)
        return result
    ev = sac.make_evaluator(env, actor, a.eval_episodes, dcfg.episode_length,
                            deterministic=True)
    rets = np.asarray(ev(sac.round_params(ts.actor), jax.random.fold_in(key, 99)))
    result.update(eval_return_deterministic=float(rets.mean()),
                  eval_return_std=float(rets.std()), eval_episodes=a.eval_episodes)
    _save_artefact(a.out, ts, cfg.hidden, result)
    print(f"done: {int(ts.env_steps)} env steps, deterministic return {rets.mean():.1f} "
          f"+- {rets.std():.1f} over {a.eval_episodes} episodes", flush=True)
    return result


def controller_success(maze: str, episodes: int, noise: float, seed: int,
                       assets: str | None = None) -> dict:
    """Success rate (x 100) of the controller on ``maze``'s evaluation task."""
    import jax
    import jax.numpy as jnp
    from qgdp_jax.envs import antmaze
    task = MAZE_TASK[maze]
    expert = antmaze.load_expert(assets)
    env = antmaze.make_antmaze_env(task)
    act = antmaze.make_controller(maze, expert["hidden"], deterministic=True)
    n_steps = env.episode_length

    @jax.jit
    def run(params, key):
        keys = jax.random.split(key, episodes)
        s = jax.vmap(env.reset)(keys)

        def body(carry, t):
            s, alive, ret = carry
            k = jax.vmap(lambda kk: jax.random.fold_in(kk, t))(keys)
            ka, kn = jnp.split(jax.vmap(jax.random.split)(k), 2, axis=1)
            a = jax.vmap(act, in_axes=(None, 0, 0, 0))(params, s.obs, s.info["goal"], ka[:, 0])
            a = jnp.clip(a + noise * jax.vmap(lambda q: jax.random.normal(q, (8,)))(kn[:, 0]),
                         -1, 1)
            s = jax.vmap(env.step)(s, a)
            ret = ret + alive * s.reward
            alive = alive * (1 - s.done)
            return (s, alive, ret), None

        init = (s, jnp.ones(episodes), jnp.zeros(episodes))
        (s, alive, ret), _ = jax.lax.scan(body, init, jnp.arange(n_steps))
        return ret, s.metrics["distance"]

    t0 = time.time()
    ret, dist = jax.device_get(run(expert["params"], jax.random.PRNGKey(seed)))
    return dict(task=task, episodes=episodes, action_noise=noise, seed=seed,
                success=float(100.0 * np.mean(ret > 0)),
                final_distance_mean=float(np.mean(dist)), seconds=round(time.time() - t0, 1),
                expert_sha256=expert["sha256"], device=_device())


def evaluate(a) -> dict:
    path = os.path.join(a.out, "controller_success.json")
    table = {}
    if os.path.exists(path) and not a.force:
        with open(path) as f:
            table = json.load(f)
    for maze in a.mazes:
        key = f"{maze}-noise{a.noise:g}"
        if key in table:
            print(f"{key}: already in {path}", flush=True)
            continue
        table[key] = controller_success(maze, a.episodes, a.noise, a.seed, a.assets)
        print(json.dumps({key: table[key]}), flush=True)
        write_json(path, table, indent=1)
    return table


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--out", required=True)
    t.add_argument("--resume", action="store_true")
    t.add_argument("--wall-seconds", type=float, default=500,
                   help="the budget from the start of training (env build, init and compiles "
                        "included): no chunk starts that would end past it (by the last chunk)")
    t.add_argument("--max-steps", type=int, default=100_000_000)
    t.add_argument("--save-every-s", type=float, default=60)
    t.add_argument("--num-envs", type=int, default=256)
    t.add_argument("--updates-per-iter", type=int, default=32)
    t.add_argument("--batch-size", type=int, default=512)
    t.add_argument("--buffer-size", type=int, default=1_000_000)
    t.add_argument("--warmup-steps", type=int, default=20_480)
    t.add_argument("--lr", type=float, default=3e-4)
    t.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    t.add_argument("--chunk-iters", type=int, default=50)
    t.add_argument("--resample-every", type=int, default=100)
    t.add_argument("--ctrl-cost", type=float, default=0.1)
    t.add_argument("--healthy-reward", type=float, default=1.0)
    t.add_argument("--eval-episodes", type=int, default=32,
                   help="episodes of the final deterministic evaluation (0: none)")
    t.add_argument("--eval-groups", type=int, default=0,
                   help="in-loop evaluation: groups of --eval-group-envs envs riding in the "
                        "training physics step, one result every episode-length / groups "
                        "iterations (sac.EvalState)")
    t.add_argument("--eval-group-envs", type=int, default=16)
    t.add_argument("--episode-length", type=int, default=1000)
    t.add_argument("--seed", type=int, default=0)
    e = sub.add_parser("evaluate")
    e.add_argument("--out", required=True)
    e.add_argument("--mazes", nargs="+", default=list(MAZE_TASK), choices=list(MAZE_TASK))
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--noise", type=float, default=0.0)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--assets", default=None, help="folder with ant_expert.npz (default: the "
                   "committed artefact)")
    e.add_argument("--force", action="store_true")
    a = p.parse_args(argv)
    # every flag checked before anything is built, compiled or written
    for name in ("wall_seconds", "save_every_s", "lr"):
        if getattr(a, name, None) is not None:
            finite_positive(getattr(a, name), "--" + name.replace("_", "-"))
    for name in ("ctrl_cost", "healthy_reward", "noise"):
        v = getattr(a, name, None)
        if v is not None and not 0.0 <= v < float("inf"):
            raise UserError(f"--{name.replace('_', '-')} must be a finite number >= 0, got {v}")
    for name in ("max_steps", "num_envs", "updates_per_iter", "batch_size", "buffer_size",
                 "chunk_iters", "resample_every", "episodes", "eval_group_envs",
                 "episode_length"):
        if getattr(a, name, None) is not None:
            at_least(getattr(a, name), 1, "--" + name.replace("_", "-"))
    at_least(a.seed, 0, "--seed")
    if a.cmd == "train":
        at_least(a.warmup_steps, 0, "--warmup-steps")
        at_least(a.eval_episodes, 0, "--eval-episodes")
        at_least(a.eval_groups, 0, "--eval-groups")
        if a.eval_groups > a.episode_length:
            raise UserError(f"--eval-groups {a.eval_groups} exceeds --episode-length "
                            f"{a.episode_length} (groups start episode-length / groups apart)")
        if min(a.hidden) < 1:
            raise UserError(f"--hidden wants layer widths >= 1, got {a.hidden}")
    elif a.assets is not None:
        input_file(os.path.join(a.assets, "ant_expert.npz"), "--assets")
    output_dir(a.out, "--out")
    if a.cmd == "train":
        train(a)
    else:
        evaluate(a)
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
