"""Baselines on qGDP's data, evaluation and checkpoints (issue: Table 1's other columns).

    from qgdp_jax import agents
    cfg = agents.make_config("iql", task="hopper-medium-replay", num_steps=1000)
    agent = agents.make_baseline(cfg, obs_dim, action_dim)
    train = agents.make_train(agent)                          # or training.train_baseline_seeds
    state, metrics = jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, dataset)

Trained here: bc, iql, td3bc, dql, idql (each a module with its config, losses and agent) and
idql_pub (IDQL with its published score network, ``agents.idql``).
From a qGDP run's parts (``agents.shared``): diffusion_bc, idql_qgdp (no training), iql_awr.
Settings, sources and how to run them: docs/baselines.md.
"""

from __future__ import annotations

from qgdp_jax.agents import bc, dql, idql, iql, shared, td3bc
from qgdp_jax.agents.common import Baseline, BaselineConfig, make_train
from qgdp_jax.config import ConfigError

CONFIGS = {"bc": bc.BCConfig, "iql": iql.IQLConfig, "td3bc": td3bc.TD3BCConfig,
           "dql": dql.DQLConfig, "idql": idql.IDQLConfig, "idql_pub": idql.IDQLPublishedConfig,
           "iql_awr": shared.IQLAWRConfig}
_MAKERS = {"bc": bc.make_agent, "iql": iql.make_agent, "td3bc": td3bc.make_agent,
           "dql": dql.make_agent, "idql": idql.make_agent, "idql_pub": idql.make_agent,
           "iql_awr": shared.make_iql_awr}
# trained on their own by ``experiments.train --algo``; iql_awr needs a qGDP critic
BASELINES = ("bc", "iql", "td3bc", "dql", "idql", "idql_pub")
ALGOS = ("qgdp",) + BASELINES
SHARED = shared.SHARED

# DQL's per-task gradient-norm clip (its hyperparameter table; eta = 1 on all nine)
DQL_GRAD_NORM = {"halfcheetah-medium": 9.0, "hopper-medium": 9.0, "walker2d-medium": 1.0,
                 "halfcheetah-medium-replay": 2.0, "hopper-medium-replay": 4.0,
                 "walker2d-medium-replay": 4.0, "halfcheetah-medium-expert": 7.0,
                 "hopper-medium-expert": 5.0, "walker2d-medium-expert": 5.0}

# Steps and batch per profile. paper: each method's published budget, except DQL's 2M steps
# at batch 256, run as the same number of samples at batch 2560 (2e5 steps), with Mish's
# backward from its input as in qGDP's paper profile (the same updates to float rounding; XLA
# counts 32% fewer bytes per DQL step, 4-6% per IDQL step: docs/results/bench_baselines.md).
PROFILES = {
    "paper": {"bc": dict(num_steps=1_000_000), "iql": dict(num_steps=1_000_000),
              "td3bc": dict(num_steps=1_000_000),
              "dql": dict(num_steps=200_000, batch_size=2560, mish_backward="recompute"),
              "idql": dict(num_steps=1_000_000), "idql_pub": dict(num_steps=3_000_000),
              "iql_awr": dict(num_steps=1_000_000)},
    "cpu": {a: dict(num_steps=6000, steps_per_dispatch=500) for a in CONFIGS},
    "tiny": {a: dict(num_steps=40, steps_per_dispatch=10, batch_size=64) for a in CONFIGS},
}
_TINY_NETS = {"bc": dict(hidden_dim=32), "iql": dict(hidden_dim=32), "td3bc": dict(hidden_dim=32),
              "dql": dict(hidden_dim=32, num_candidates=8),
              "idql": dict(hidden_dim=32, critic_hidden_dim=32, max_candidates=16),
              "idql_pub": dict(hidden_dim=32, critic_hidden_dim=32, max_candidates=16,
                               cond_dim=16, time_dim=8),
              "iql_awr": dict(hidden_dim=32)}
for _a, _o in _TINY_NETS.items():
    PROFILES["tiny"][_a].update(_o)


def task_defaults(algo: str, task: str | None) -> dict:
    """Per-task settings of the published code: antmaze's expectile 0.9 / beta 10 (IQL, IDQL),
    DQL's gradient-norm clip (and on AntMaze its eta and max-Q backup,
    ``envs.antmaze.TASKS``)."""
    if task is None:
        return {}
    out = {}
    if task.startswith("antmaze"):
        if algo in ("iql", "iql_awr"):
            out.update(expectile=0.9, beta=10.0)
        if algo in ("idql", "idql_pub"):
            out.update(expectile=0.9)
    if algo == "dql" and task in DQL_GRAD_NORM:
        out.update(max_grad_norm=DQL_GRAD_NORM[task])
    if algo == "dql" and task.startswith("antmaze"):
        from qgdp_jax.envs import antmaze
        t = antmaze.get_task(task)
        out.update(eta=t.dql_eta, max_grad_norm=t.dql_grad_norm,
                   max_q_backup=t.dql_max_q_backup)
    return out


def make_config(algo: str, task: str | None = None, profile: str | None = None, **overrides):
    """The config of ``algo``: its defaults, then the profile's steps, the task's settings and
    ``overrides``. One-line ConfigError for an unknown algorithm or field."""
    if algo not in CONFIGS:
        raise ConfigError(f"unknown algorithm {algo!r}; expected one of {sorted(CONFIGS)}")
    d = {}
    if profile is not None:
        if profile not in PROFILES:
            raise ConfigError(f"unknown profile {profile!r}; expected one of {sorted(PROFILES)}")
        d.update(PROFILES[profile][algo])
    d.update(task_defaults(algo, task))
    d.update(overrides)
    return CONFIGS[algo].from_dict(d)


def config_from_dict(algo: str, d: dict):
    if algo not in CONFIGS:
        raise ConfigError(f"unknown algorithm {algo!r}; expected one of {sorted(CONFIGS)}")
    return CONFIGS[algo].from_dict(d)


def make_baseline(cfg: BaselineConfig, obs_dim: int, action_dim: int) -> Baseline:
    """The pure functions of ``cfg.algo`` (cached per config and dims)."""
    return _MAKERS[cfg.algo](cfg, obs_dim, action_dim)


__all__ = ["ALGOS", "BASELINES", "Baseline", "BaselineConfig", "CONFIGS", "PROFILES", "SHARED",
           "config_from_dict", "make_baseline", "make_config", "make_train", "task_defaults"]
