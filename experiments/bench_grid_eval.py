"""Benchmark: the paper's 70-pair grid x 10 episodes x 1000 steps on walker2d in one compiled call.

    python -m experiments.bench_grid_eval [--env walker2d --pairs 70 --episodes 10 --steps 1000
                                          --repeats 2 --seeds 1,3 --out DIR]

Untrained agent with paper-size networks (QGDPConfig defaults: 3 x 256 Mish, T = 5, N = 11). The
cost of a rollout does not depend on the policy's quality: done envs keep being stepped (masked),
so every env runs all ``--steps`` steps. Measured, compile and run apart (AOT ``lower().compile()``,
then ``--repeats`` timed runs, each ``block_until_ready``):

  grid      the full evaluator: guided diffusion sampling + env step, P*E envs
  grid_seedsS  (``--seeds`` S > 1) S seeds' params stacked, S*P*E envs in one rollout, as
            ``experiments.grid_eval`` scores a run's seeds
  env_only  the same batched, masked, sharded rollout with uniform random actions (physics floor)
  sampling  the sampler alone: ``--steps`` guided reverse chains for P*E fixed states in a scan

Writes ``bench_grid_eval.json`` to ``--out`` (default docs/results).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time

from experiments.common import (ArgumentParser, at_least, cli_main, exit_status, int_list,
                                output_dir, write_json)


def _time(fn, args, repeats):
    import jax
    t0 = time.perf_counter()
    exe = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    runs = []
    out = None
    for _ in range(repeats):
        t1 = time.perf_counter()
        out = exe(*args)
        jax.block_until_ready(out)
        runs.append(time.perf_counter() - t1)
    return compile_s, runs, out


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="walker2d")
    p.add_argument("--pairs", type=int, default=70)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--hidden-dim", type=int, default=256)
    p.add_argument("--skip-sampling", action="store_true")
    p.add_argument("--skip-env-only", action="store_true")
    p.add_argument("--seeds", default="1",
                   help="comma-separated seed counts; S > 1 times S stacked seeds in one rollout")
    p.add_argument("--out", default=os.path.join("docs", "results"))
    a = p.parse_args(argv)
    for flag in ("pairs", "episodes", "steps", "repeats", "hidden_dim"):
        at_least(getattr(a, flag), 1, "--" + flag.replace("_", "-"))
    seed_counts = int_list(a.seeds, "--seeds", minimum=1)
    output_dir(a.out, "--out")

    t_start = time.perf_counter()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from qgdp_jax import QGDPConfig, envs, make_agent
    from qgdp_jax import evaluation as ev

    spec = envs.env_spec(a.env)
    cfg = QGDPConfig(hidden_dim=a.hidden_dim)
    agent = make_agent(cfg, spec.obs_dim, spec.action_dim)
    params = agent.init(jax.random.key(0)).actor.params
    env = envs.make_env(a.env, episode_length=a.steps)

    qs_all, lams_all = ev.grid_pairs(ev.PAPER_Q, ev.PAPER_GUIDANCE)
    reps = -(-a.pairs // len(qs_all))
    qs = np.tile(qs_all, reps)[:a.pairs]
    lams = np.tile(lams_all, reps)[:a.pairs]
    keys = ev.episode_keys(jax.random.key(1), a.pairs, a.episodes)
    n_env = a.pairs * a.episodes
    env_steps = n_env * a.steps
    print(f"[bench] {a.env}: {a.pairs} pairs x {a.episodes} episodes x {a.steps} steps = "
          f"{n_env} envs on {jax.devices()}", flush=True)
    result = {
        "date_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "env": a.env, "pairs": a.pairs, "episodes": a.episodes, "steps": a.steps,
        "batch_envs": n_env, "env_steps": env_steps, "repeats": a.repeats,
        "config": {"hidden_dim": cfg.hidden_dim, "num_layers": cfg.num_layers,
                   "diffusion_steps": cfg.diffusion_steps, "num_quantiles": cfg.num_quantiles},
        "devices": [str(d) for d in jax.devices()],
        "device_kind": jax.devices()[0].device_kind, "jax": jax.__version__,
        "python": platform.python_version(),
    }

    def record(name, compile_s, runs, extra=None, seeds=1):
        best = min(runs)
        result[name] = {"compile_s": compile_s, "run_s": runs, "best_run_s": best,
                        "env_steps_per_s": seeds * env_steps / best, **(extra or {})}
        print(f"[bench] {name}: compile {compile_s:.1f} s, runs {[round(r, 3) for r in runs]} s "
              f"({seeds * env_steps / best:,.0f} env-steps/s)", flush=True)

    # full evaluator
    grid = ev.make_grid_evaluator(agent, env, a.steps)
    g_args = grid.prepare(params, qs, lams, keys)
    c, runs, out = _time(grid.rollout, tuple(g_args[:4]), a.repeats)
    res = grid.finish(out, g_args)
    record("grid", c, runs, {"mean_return": float(res.returns.mean()),
                             "mean_length": float(res.lengths.mean()),
                             "all_finite": bool(np.isfinite(res.returns).all())})

    # several seeds' params stacked: S x P x E envs in one rollout
    stacked = ev.make_grid_evaluator(agent, env, a.steps, stacked_params=True)
    for n in (n for n in seed_counts if n > 1):
        many = ev.stack_seed_params([agent.init(jax.random.key(k)).actor.params
                                     for k in range(n)])
        s_args = stacked.prepare(many, qs, lams, keys)
        c, runs, out = _time(stacked.rollout, tuple(s_args[:4]), a.repeats)
        res_n = stacked.finish(out, s_args)
        record(f"grid_seeds{n}", c, runs, {
            "seeds": n, "batch_envs": n * n_env, "per_seed_s": min(runs) / n,
            "vs_grid_one_seed_x_seeds": min(runs) / (n * result["grid"]["best_run_s"]),
            # seed 0 is the one-seed grid's agent: its returns should match (same keys)
            "seed0_max_abs_return_diff": float(np.abs(res_n.returns[0] - res.returns).max()),
            "all_finite": bool(np.isfinite(res_n.returns).all())}, seeds=n)

    # physics floor: same rollout, random actions
    if not a.skip_env_only:
        floor = ev.make_env_rollout(env, spec.action_dim, a.steps)
        f_args = floor.prepare(None, qs, lams, keys)
        c, runs, out = _time(floor.rollout, tuple(f_args[:4]), a.repeats)
        record("env_only", c, runs)

    # sampler alone: the same per-env vmapped sampling, on fixed states, steps times
    if not a.skip_sampling:
        act = ev.policy_action(agent)
        obs = jax.random.normal(jax.random.key(2), (n_env, spec.obs_dim))

        @jax.jit
        def sampling(params, obs, q, lam, keys):
            def body(acc, t):
                k = jax.vmap(lambda kk: jax.random.fold_in(kk, t))(keys)
                act_t = jax.vmap(act, in_axes=(None, 0, 0, 0, 0))(params, obs, q, lam, k)
                return acc + act_t.sum(), None
            return jax.lax.scan(body, jnp.zeros(()), jnp.arange(a.steps))[0]

        s_args = (params, obs, jnp.repeat(jnp.asarray(qs), a.episodes),
                  jnp.repeat(jnp.asarray(lams), a.episodes), keys.reshape(-1))
        c, runs, _ = _time(sampling, s_args, a.repeats)
        record("sampling", c, runs)

    g = result["grid"]["best_run_s"]
    result["targets"] = {"run_s_le_15": g <= 15.0, "paper_sampling_s": 700.0}
    if "env_only" in result:
        f = result["env_only"]["best_run_s"]
        result["grid_over_env_only"] = g / f
        result["targets"]["grid_over_env_only_le_1.5"] = g / f <= 1.5
        print(f"[bench] grid/env_only = {g / f:.2f}", flush=True)
    result["total_wall_s"] = time.perf_counter() - t_start
    print(f"[bench] total {result['total_wall_s']:.0f} s", flush=True)
    write_json(os.path.join(a.out, "bench_grid_eval.json"), result, indent=1)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(exit_status(main()))
