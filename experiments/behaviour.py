"""Train D4RL-protocol behaviour policies (SAC) in the MJX envs and measure reference scores.

    python -m experiments.behaviour ENV --wall-seconds 180 --out DIR [--snapshot-every 40000]

Writes DIR/ENV_policies.npz (float16 actor snapshots stacked on a leading axis, their env steps
and 32-episode returns; medium/expert indices) and DIR/ENV_curve.json (training curve, wall
times, reference scores over 100 episodes, medium ratio). Meant for the GPU machine; with tiny
settings it also runs on CPU (tests/smoke).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from qgdp_jax import envs, sac


def _log(msg):
    print(msg, flush=True)


def train(env_name: str, out: str, wall_seconds: float, snapshot_every: int, max_steps: int,
          cfg: sac.SACConfig, chunk_iters: int, eval_episodes: int, ref_episodes: int,
          episode_length: int, seed: int) -> dict:
    t_start = time.time()
    env = envs.make_env(env_name, episode_length)
    spec = envs.env_spec(env_name)
    init, train_chunk, actor = sac.make_sac(env, spec.obs_dim, spec.action_dim, cfg)
    evaluate = sac.make_evaluator(env, actor, eval_episodes, episode_length)
    key = jax.random.PRNGKey(seed)
    key, k0 = jax.random.split(key)
    ts = init(k0)
    steps_per_chunk = chunk_iters * cfg.num_envs
    snaps, snap_steps, snap_eval, curve = [], [], [], []
    train_ret_sum = train_ret_cnt = 0.0
    t_train = time.time()

    def snapshot(ts, step):
        nonlocal key
        p = sac.round_params(ts.actor)
        key, k = jax.random.split(key)
        r = np.asarray(evaluate(p, k))
        snaps.append(sac.params_to_numpy(p))
        snap_steps.append(int(step))
        snap_eval.append(float(r.mean()))
        return float(r.mean()), float(r.std())

    next_snap = cfg.warmup_steps
    step = 0
    compile_s = None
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
            ev_mean, ev_std = snapshot(ts, step)
            tr = train_ret_sum / max(train_ret_cnt, 1)
            curve.append(dict(env_steps=step, wall_s=round(time.time() - t_train, 2),
                              eval_return=ev_mean, eval_std=ev_std, train_return=tr,
                              train_episodes=int(train_ret_cnt),
                              critic_loss=float(m["critic_loss"]), alpha=float(m["alpha"]),
                              entropy=float(m["entropy"]), q=float(m["q"])))
            _log(f"[{env_name}] step {step} wall {curve[-1]['wall_s']}s eval {ev_mean:.1f} "
                 f"train {tr:.1f} alpha {float(m['alpha']):.3f} q {float(m['q']):.1f}")
            train_ret_sum = train_ret_cnt = 0.0
            next_snap = step + snapshot_every
            _save(out, env_name, snaps, snap_steps, snap_eval, -1, cfg,
                  dict(env=env_name, partial=True, config=cfg._asdict(), env_steps=step,
                       train_wall_s=round(time.time() - t_train, 2), curve=curve))
        if done:
            break
    train_wall = time.time() - t_train

    # reference scores over ref_episodes in the same env: uniform random actions and the expert
    ref_eval = sac.make_evaluator(env, actor, ref_episodes, episode_length)
    key, kr, ke = jax.random.split(key, 3)
    expert = sac.params_from_numpy(snaps[-1])
    exp_ret = np.asarray(ref_eval(expert, ke))
    rand_ret = np.asarray(random_returns(env, spec.action_dim, ref_episodes, episode_length, kr))
    target = exp_ret.mean() / 3.0
    cand = np.asarray(snap_eval[:-1])
    med = int(np.argmin(np.abs(cand - target))) if len(cand) else 0
    result = dict(
        env=env_name, seed=seed, config=cfg._asdict(), chunk_iters=chunk_iters,
        episode_length=episode_length, device=str(jax.devices()[0]),
        compile_and_first_chunk_s=round(compile_s, 2), train_wall_s=round(train_wall, 2),
        total_wall_s=round(time.time() - t_start, 2), env_steps=step, curve=curve,
        reference=dict(random=float(rand_ret.mean()), random_std=float(rand_ret.std()),
                       expert=float(exp_ret.mean()), expert_std=float(exp_ret.std()),
                       episodes=ref_episodes, policy="stochastic tanh-Gaussian (behaviour)"),
        medium_index=med, medium_env_steps=snap_steps[med], medium_eval_return=snap_eval[med],
        medium_ratio=float(snap_eval[med] / exp_ret.mean()), expert_index=len(snaps) - 1,
    )
    _save(out, env_name, snaps, snap_steps, snap_eval, med, cfg, result)
    _log(f"[{env_name}] done: expert {exp_ret.mean():.1f} random {rand_ret.mean():.1f} "
         f"medium idx {med} ({snap_eval[med]:.1f}, ratio {result['medium_ratio']:.3f}) "
         f"train {train_wall:.0f}s steps {step}")
    return result



def _save(out, env_name, snaps, snap_steps, snap_eval, med, cfg, result):
    """Write ENV_policies.npz and ENV_curve.json (called at every snapshot, so a killed run
    still leaves its latest state)."""
    os.makedirs(out, exist_ok=True)
    arrays = {name: np.stack([s[name] for s in snaps]) for name in snaps[0]}
    tmp = os.path.join(out, f".{env_name}_policies.npz")
    np.savez_compressed(tmp, snap_steps=np.asarray(snap_steps, np.int64),
                        snap_eval=np.asarray(snap_eval, np.float64),
                        medium_index=np.int64(med), expert_index=np.int64(len(snaps) - 1),
                        num_envs=np.int64(cfg.num_envs), warmup_steps=np.int64(cfg.warmup_steps),
                        hidden=np.asarray(cfg.hidden, np.int64),
                        **{f"actor/{k}": v for k, v in arrays.items()})
    os.replace(tmp, os.path.join(out, f"{env_name}_policies.npz"))
    with open(os.path.join(out, f"{env_name}_curve.json"), "w") as f:
        json.dump(result, f, indent=1)



def finalize(env_name: str, out: str, ref_episodes: int, episode_length: int, seed: int) -> dict:
    """Complete an artefact whose run was cut before its reference scores (a partial save):
    measure random/expert returns over ``ref_episodes`` and choose the medium snapshot."""
    path = os.path.join(out, f"{env_name}_policies.npz")
    z = dict(np.load(path))
    with open(os.path.join(out, f"{env_name}_curve.json")) as f:
        result = json.load(f)
    env = envs.make_env(env_name, episode_length)
    spec = envs.env_spec(env_name)
    actor = sac.Actor(spec.action_dim, tuple(int(h) for h in z["hidden"]))
    ref_eval = sac.make_evaluator(env, actor, ref_episodes, episode_length)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 12345)
    kr, ke = jax.random.split(key)
    last = len(z["snap_steps"]) - 1
    expert = sac.params_from_numpy({k[6:]: v[last] for k, v in z.items() if k.startswith("actor/")})
    t0 = time.time()
    exp_ret = np.asarray(ref_eval(expert, ke))
    rand_ret = np.asarray(random_returns(env, spec.action_dim, ref_episodes, episode_length, kr))
    cand = np.asarray(z["snap_eval"][:-1])
    med = int(np.argmin(np.abs(cand - exp_ret.mean() / 3.0))) if len(cand) else 0
    z["medium_index"], z["expert_index"] = np.int64(med), np.int64(last)
    np.savez_compressed(path, **z)
    result.pop("partial", None)
    result.update(
        reference=dict(random=float(rand_ret.mean()), random_std=float(rand_ret.std()),
                       expert=float(exp_ret.mean()), expert_std=float(exp_ret.std()),
                       episodes=ref_episodes, policy="stochastic tanh-Gaussian (behaviour)",
                       measured_on=str(jax.devices()[0]), seconds=round(time.time() - t0, 1)),
        medium_index=med, medium_env_steps=int(z["snap_steps"][med]),
        medium_eval_return=float(z["snap_eval"][med]),
        medium_ratio=float(z["snap_eval"][med] / exp_ret.mean()), expert_index=last,
        finalized_separately=True, episode_length=episode_length)
    with open(os.path.join(out, f"{env_name}_curve.json"), "w") as f:
        json.dump(result, f, indent=1)
    _log(f"[{env_name}] finalized: expert {exp_ret.mean():.1f} random {rand_ret.mean():.1f} "
         f"medium idx {med} ratio {result['medium_ratio']:.3f} ({time.time() - t0:.0f}s)")
    return result



def write_references(assets: str = "src/qgdp_jax/assets") -> dict:
    """Copy random/expert reference returns from behaviour/ENV_curve.json into
    reference_scores.json (the table ``envs.normalized_score`` reads)."""
    path = os.path.join(assets, "reference_scores.json")
    with open(path) as f:
        table = json.load(f)
    for env_name in envs.ENVS:
        cpath = os.path.join(assets, "behaviour", f"{env_name}_curve.json")
        if not os.path.exists(cpath):
            continue
        with open(cpath) as f:
            ref = json.load(f).get("reference")
        if ref:
            table["mjx"][env_name] = dict(
                random=ref["random"], expert=ref["expert"], random_std=ref["random_std"],
                expert_std=ref["expert_std"], episodes=ref["episodes"],
                expert_policy=f"behaviour/{env_name}_policies.npz expert snapshot, stochastic",
                measured_on=ref.get("measured_on", "cuda:0 (H200)"))
    with open(path, "w") as f:
        json.dump(table, f, indent=1)
        f.write("\n")
    return table



def plot_curves(assets: str = "src/qgdp_jax/assets/behaviour",
                out: str = "docs/results/behaviour/training_curves.png") -> str:
    """Return vs env steps of every ENV_curve.json (32-episode evals of the float16 snapshots,
    and the mean return of training episodes finished since the previous snapshot)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = [e for e in envs.ENVS if os.path.exists(os.path.join(assets, f"{e}_curve.json"))]
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.4), squeeze=False)
    for ax, e in zip(axes[0], names):
        with open(os.path.join(assets, f"{e}_curve.json")) as f:
            d = json.load(f)
        c = d["curve"]
        x = [r["env_steps"] for r in c]
        ax.plot(x, [r["eval_return"] for r in c], "o-", label="snapshot eval (32 ep)")
        tr = [r["train_return"] if r.get("train_episodes", 1) > 0 else float("nan") for r in c]
        ax.plot(x, tr, "s--", label="training episodes (none finished = gap)")
        if d.get("medium_index") is not None and d["medium_index"] >= 0:
            m = d["medium_index"]
            ax.plot([x[m]], [c[m]["eval_return"]], "r*", ms=14, label="medium snapshot")
        ax.set_title(f"{e}: {d.get('train_wall_s', float('nan')):.0f} s SAC on GPU")
        ax.set_xlabel("env steps")
        ax.set_ylabel("episode return (MJX)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(out), exist_ok=True)
    fig.savefig(out, dpi=110)
    return out


def random_returns(env, action_dim, num_episodes, episode_length, key):
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        s = v_reset(jax.random.split(k0, num_episodes))

        def body(carry, k):
            s, ret, alive = carry
            a = jax.random.uniform(k, (num_episodes, action_dim), minval=-1.0, maxval=1.0)
            s = v_step(s, a)
            return (s, ret + alive * s.reward, alive * (1.0 - s.done)), None

        (s, ret, _), _ = jax.lax.scan(body, (s, jnp.zeros(num_episodes), jnp.ones(num_episodes)),
                                      jax.random.split(k1, episode_length))
        return ret

    return run(key)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["plot"]:  # python -m experiments.behaviour plot
        print(plot_curves())
        return
    if argv[:1] == ["references"]:  # python -m experiments.behaviour references
        print(json.dumps(write_references(*argv[1:2])["mjx"], indent=1))
        return
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("env", choices=envs.ENVS)
    p.add_argument("--out", required=True)
    p.add_argument("--wall-seconds", type=float, default=180)
    p.add_argument("--max-steps", type=int, default=10_000_000)
    p.add_argument("--snapshot-every", type=int, default=40_000)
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
                   help="no training: add reference scores/medium choice to a cut run in --out")
    a = p.parse_args(argv)
    if a.finalize:
        finalize(a.env, a.out, a.ref_episodes, a.episode_length, a.seed)
        return
    cfg = sac.SACConfig(num_envs=a.num_envs, updates_per_iter=a.updates_per_iter,
                        batch_size=a.batch_size, buffer_size=a.buffer_size,
                        warmup_steps=a.warmup_steps, discount=a.discount, lr=a.lr,
                        hidden=tuple(a.hidden))
    train(a.env, a.out, a.wall_seconds, a.snapshot_every, a.max_steps, cfg, a.chunk_iters,
          a.eval_episodes, a.ref_episodes, a.episode_length, a.seed)


if __name__ == "__main__":
    main()
