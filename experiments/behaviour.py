"""Train D4RL-protocol behaviour policies (SAC) in the MJX envs and measure reference scores.

    python -m experiments.behaviour ENV --wall-seconds 180 --out DIR [--snapshot-every 6400]

Snapshots are scored after training, in batched rollouts. Writes DIR/ENV_policies.npz (float16
actor snapshots 0..medium plus the expert, stacked on a leading axis, their env steps and
32-episode returns; medium/expert indices) and DIR/ENV_curve.json (training curve with every
snapshot's score, wall times, reference scores over 100 episodes, medium ratio). Meant for a
GPU; with tiny settings it also runs on CPU (tests/smoke).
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

from experiments.common import atomic_open, write_json
from qgdp_jax import envs
from qgdp_jax.data import behaviour_sac as sac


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
    return _score_and_save(env_name, out, env, actor, spec, snaps, snap_steps, curve, cfg,
                           dict(env=env_name, seed=seed, config=cfg._asdict(),
                                chunk_iters=chunk_iters, episode_length=episode_length, **timing),
                           eval_episodes, ref_episodes, episode_length, key, t_start)


def _score_and_save(env_name, out, env, actor, spec, snaps, snap_steps, curve, cfg, result,
                    eval_episodes, ref_episodes, episode_length, key, t_start):
    """Score all snapshots, measure reference returns, pick medium, prune, write artefacts.

    Kept in the artefact: snapshots 0..medium (medium-replay regenerates from them) and the
    expert; the curve JSON keeps every snapshot's score."""
    t0 = time.time()
    flat = {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}
    key, ks, kr, ke = jax.random.split(key, 4)
    ev = sac.make_snapshot_evaluator(env, actor, eval_episodes, episode_length)(flat, ks)
    for row, r in zip(curve, ev):
        row["eval_return"], row["eval_std"] = float(r.mean()), float(r.std())
    snap_eval = ev.mean(1)
    eval_s = time.time() - t0
    ref_eval = sac.make_evaluator(env, actor, ref_episodes, episode_length)
    exp_ret = np.asarray(ref_eval(sac.params_from_numpy(snaps[-1]), ke))
    rand_ret = np.asarray(random_returns(env, spec.action_dim, ref_episodes, episode_length, kr))
    cand = snap_eval[:-1]
    med = int(np.argmin(np.abs(cand - exp_ret.mean() / 3.0))) if len(cand) else 0
    keep = list(range(med + 1)) + [len(snaps) - 1]
    result.update(
        curve=curve, snapshot_eval_s=round(eval_s, 2), eval_episodes=eval_episodes,
        total_wall_s=round(time.time() - t_start, 2),
        reference=dict(random=float(rand_ret.mean()), random_std=float(rand_ret.std()),
                       expert=float(exp_ret.mean()), expert_std=float(exp_ret.std()),
                       episodes=ref_episodes, policy="stochastic tanh-Gaussian (behaviour)",
                       measured_on=_device()),
        medium_index=med, medium_env_steps=snap_steps[med],
        medium_eval_return=float(snap_eval[med]),
        medium_ratio=float(snap_eval[med] / exp_ret.mean()), expert_index=len(keep) - 1,
        snapshots_total=len(snaps), snapshots_kept=keep)
    _save(out, env_name, [snaps[i] for i in keep], [snap_steps[i] for i in keep],
          [float(snap_eval[i]) for i in keep], med, cfg, result)
    _log(f"[{env_name}] done: expert {exp_ret.mean():.1f} random {rand_ret.mean():.1f} "
         f"medium idx {med} ({snap_eval[med]:.1f}, ratio {result['medium_ratio']:.3f}) "
         f"steps {result.get('env_steps')} snapshots {len(snaps)} eval {eval_s:.0f}s")
    return result



def _save(out, env_name, snaps, snap_steps, snap_eval, med, cfg, result):
    """Write ENV_policies.npz and ENV_curve.json (called at every snapshot, so a killed run
    still leaves its latest state). Both writes create ``out``."""
    arrays = {name: np.stack([s[name] for s in snaps]) for name in snaps[0]}
    with atomic_open(os.path.join(out, f"{env_name}_policies.npz"), "wb") as f:
        np.savez_compressed(f, snap_steps=np.asarray(snap_steps, np.int64),
                            snap_eval=np.asarray(snap_eval, np.float64),
                            medium_index=np.int64(med), expert_index=np.int64(len(snaps) - 1),
                            num_envs=np.int64(cfg.num_envs),
                            warmup_steps=np.int64(cfg.warmup_steps),
                            hidden=np.asarray(cfg.hidden, np.int64),
                            **{f"actor/{k}": v for k, v in arrays.items()})
    write_json(os.path.join(out, f"{env_name}_curve.json"), result, indent=1)



def finalize(env_name: str, out: str, eval_episodes: int, ref_episodes: int,
             episode_length: int, seed: int) -> dict:
    """Complete an artefact whose run was cut before scoring (a partial save): score every
    snapshot, measure random/expert returns, choose medium and prune, as a full run does."""
    path = os.path.join(out, f"{env_name}_policies.npz")
    z = dict(np.load(path))
    with open(os.path.join(out, f"{env_name}_curve.json")) as f:
        result = json.load(f)
    if not result.get("partial"):
        raise SystemExit(f"{path} is already complete (not a partial save)")
    env = envs.make_env(env_name, episode_length)
    spec = envs.env_spec(env_name)
    cfg = sac.SACConfig(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in result["config"].items()})
    actor = sac.Actor(spec.action_dim, cfg.hidden)
    n = len(z["snap_steps"])
    snaps = [{k[6:]: v[i] for k, v in z.items() if k.startswith("actor/")} for i in range(n)]
    result.pop("partial")
    result.update(finalized_separately=True, finalized_on=_device())
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 12345)
    return _score_and_save(env_name, out, env, actor, spec, snaps,
                           [int(s) for s in z["snap_steps"]], result["curve"], cfg, result,
                           eval_episodes, ref_episodes, episode_length, key, time.time())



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
                measured_on=ref.get("measured_on", "unknown"))
    write_json(path, table, indent=1)
    return table



def plot_curves(assets: str = "src/qgdp_jax/assets/behaviour",
                out: str = "docs/results/behaviour/training_curves.png") -> str:
    """Return vs env steps of every ENV_curve.json (batched evals of the float16 snapshots,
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
        ax.plot(x, [r["eval_return"] for r in c], "o-",
                label=f"snapshot eval ({d.get('eval_episodes', 32)} ep)")
        tr = [r["train_return"] if r.get("train_episodes", 1) > 0 else float("nan") for r in c]
        ax.plot(x, tr, "s--", label="training episodes (none finished = gap)")
        if d.get("medium_index") is not None and d["medium_index"] >= 0:
            m = d["medium_index"]
            ax.plot([x[m]], [c[m]["eval_return"]], "r*", ms=14, label="medium snapshot")
        ax.set_title(f"{e}: {d.get('train_wall_s', float('nan')):.0f} s SAC on "
                     f"{d.get('device', 'an unrecorded device')}")
        ax.set_xlabel("env steps")
        ax.set_ylabel("episode return (MJX)")
        ax.grid(alpha=0.3)
    for ax in axes[0]:
        ax.legend(fontsize=7)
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
                   help="no training: add reference scores/medium choice to a cut run in --out")
    a = p.parse_args(argv)
    if a.finalize:
        finalize(a.env, a.out, a.eval_episodes, a.ref_episodes, a.episode_length, a.seed)
        return
    cfg = sac.SACConfig(num_envs=a.num_envs, updates_per_iter=a.updates_per_iter,
                        batch_size=a.batch_size, buffer_size=a.buffer_size,
                        warmup_steps=a.warmup_steps, discount=a.discount, lr=a.lr,
                        hidden=tuple(a.hidden))
    train(a.env, a.out, a.wall_seconds, a.snapshot_every, a.max_steps, cfg, a.chunk_iters,
          a.eval_episodes, a.ref_episodes, a.episode_length, a.seed)


if __name__ == "__main__":
    main()
