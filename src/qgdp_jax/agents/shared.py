"""Baselines built from a trained qGDP agent's own parts, evaluated with the same seeds and
episodes as its (q, lambda) grid:

- ``diffusion_bc``: qGDP's diffusion sampled with the null label (eq. 16 at lambda = 0): the
  behaviour model qGDP guides, free from every qGDP checkpoint.
- ``idql_qgdp``: IDQL without training: N candidates from that null-label chain, the one with
  the largest min(Q_1, Q_2) of qGDP's target critic is played (``idql.select_best``).
- ``iql_awr``: IQL's AWR actor (``agents.iql``) trained after qGDP's critic phase on qGDP's
  frozen Q (min of the target Qs) and V: IQL's actor loss reads the critic, never feeds it.

The first two are policies (``Policy``: what ``evaluate_grid`` scores), the third a
``Baseline`` whose state carries the frozen qGDP critic.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from qgdp_jax import sampler
from qgdp_jax.agent import CriticState, make_agent as make_qgdp_agent
from qgdp_jax.agents import idql, iql
from qgdp_jax.agents.common import Baseline, TrainState, make_scan, new_train_state
from qgdp_jax.config import ConfigError, QGDPConfig

SHARED = ("diffusion_bc", "idql_qgdp", "iql_awr")


@dataclasses.dataclass(frozen=True)
class SharedConfig:
    """Names a training-free policy on qGDP's parts and the qGDP config it reads."""

    algo: str
    qgdp: str  # QGDPConfig.to_json()
    max_candidates: int = 256

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class Policy(NamedTuple):
    """What the grid evaluation needs of a policy: config.to_dict(), dims and
    sample(params, states (B, S), knob, lam, key) -> (B, A)."""

    config: SharedConfig
    obs_dim: int
    action_dim: int
    sample: Callable
    knob: str | None
    knob_grid: tuple


def qgdp_sample_null(agent, eps_params, states, key):
    """qGDP's chain with the null label alone (eps(. | s, null) once per step): (B, S) -> (B, A).
    The same chain as ``agent.sample(eps_params, states, q, 0.0, key)`` at half the cost."""
    cfg = agent.config
    return sampler.reverse_chain(
        sampler.null_eps(functools.partial(agent.eps, eps_params), states), agent.schedule, key,
        states.shape[0], agent.action_dim, clip_denoised=cfg.clip_denoised,
        sample_variance=cfg.sample_variance, max_action=cfg.max_action)


@functools.lru_cache(maxsize=8)
def make_policy(name: str, cfg: QGDPConfig, obs_dim: int, action_dim: int,
                max_candidates: int = 256) -> Policy:
    """``diffusion_bc`` (params: qGDP's eps params) or ``idql_qgdp`` (params: {"eps": eps
    params, "target_q": critic.target_q}). Cached, so evaluators keyed on it are reused."""
    agent = make_qgdp_agent(cfg, obs_dim, action_dim)
    scfg = SharedConfig(name, cfg.to_json(), max_candidates)
    if name == "diffusion_bc":
        def sample(eps_params, states, knob=None, lam=None, key=None):
            del knob, lam
            return qgdp_sample_null(agent, eps_params, states, key)
        return Policy(scfg, obs_dim, action_dim, sample, None, (0.0,))
    if name == "idql_qgdp":
        def sample(params, states, n=64.0, lam=None, key=None):
            del lam
            cands = idql.candidates(functools.partial(agent.eps, params["eps"]), agent.schedule,
                                    key, states, max_candidates, action_dim,
                                    clip_denoised=cfg.clip_denoised,
                                    sample_variance=cfg.sample_variance,
                                    max_action=cfg.max_action)
            b, m = cands.shape[:2]
            q = agent.q_value(params["target_q"], jnp.repeat(states, m, axis=0),
                              cands.reshape(b * m, -1))
            return idql.select_best(cands, q.reshape(b, m), n)
        return Policy(scfg, obs_dim, action_dim, sample, "N",
                      tuple(float(n) for n in idql.IDQL_N if n <= max_candidates))
    raise ConfigError(f"unknown shared-parts policy {name!r}; expected diffusion_bc or idql_qgdp")


def policy_params(name: str, state) -> object:
    """The params ``make_policy(name, ...)`` samples with, from a qGDP ``AgentState``."""
    if name == "diffusion_bc":
        return state.actor.params
    return {"eps": state.actor.params, "target_q": state.critic.target_q}


# ----------------------------------------------------------------------------- IQL-AWR

@dataclasses.dataclass(frozen=True)
class IQLAWRConfig(iql.IQLConfig):
    """IQL's actor settings (IQLConfig) plus the qGDP config whose frozen critic it reads."""

    algo = "iql_awr"
    qgdp: str = QGDPConfig().to_json()

    def validate(self) -> None:
        super().validate()
        try:
            QGDPConfig.from_dict(json.loads(self.qgdp))
        except (ValueError, TypeError) as e:
            raise ConfigError(f"iql_awr: qgdp must be a QGDPConfig as JSON ({e})") from None

    @property
    def qgdp_config(self) -> QGDPConfig:
        return QGDPConfig.from_dict(json.loads(self.qgdp))


@struct.dataclass
class IQLAWRState:
    actor: TrainState
    critic: CriticState  # qGDP's, frozen: read, never updated


def make_iql_awr(cfg: IQLAWRConfig, obs_dim: int, action_dim: int) -> Baseline:
    return _make_iql_awr(cfg, int(obs_dim), int(action_dim))


@functools.lru_cache(maxsize=8)
def _make_iql_awr(cfg: IQLAWRConfig, obs_dim: int, action_dim: int) -> Baseline:
    qgdp = make_qgdp_agent(cfg.qgdp_config, obs_dim, action_dim)
    # IQL's own agent for its actor network, update and evaluation (IQLConfig's fields only)
    iql_cfg = iql.IQLConfig(**{f.name: getattr(cfg, f.name)
                               for f in dataclasses.fields(iql.IQLConfig)})
    base = iql.make_agent(iql_cfg, obs_dim, action_dim)
    actor_update = base.extra["actor_update"]

    def init(key, dataset=None):
        """The actor from ``key`` and a placeholder critic of qGDP's shapes; the caller puts the
        trained critic in with ``state.replace(critic=...)`` (``with_critic``)."""
        del dataset
        s = jnp.zeros((1, obs_dim))
        actor = base.extra["actor"].init(key, s)["params"]
        return IQLAWRState(new_train_state(base.extra["actor_tx"], actor),
                           qgdp.init(jax.random.key(0)).critic)

    def frozen_q_v(critic: CriticState, s, a):
        """qGDP's Q (min of its target Qs, as IQL's actor reads) and V: (B,), (B,)."""
        return qgdp.q_value(critic.target_q, s, a), qgdp.value(critic.params, s)

    def train_step(state: IQLAWRState, batch, key=None):
        del key
        s, a = batch.observations, batch.actions
        q, v = frozen_q_v(state.critic, s, a)
        actor, m = actor_update(state.actor, s, a, q, v)
        return state.replace(actor=actor), m

    def policy_params(state: IQLAWRState):
        return state.actor.params

    extra = {"frozen_q_v": frozen_q_v, "iql": base, "qgdp": qgdp}
    return Baseline(cfg, obs_dim, action_dim, init, train_step,
                    make_scan(train_step, cfg.batch_size), policy_params, base.sample, extra)


def with_critic(state: IQLAWRState, critic: CriticState) -> IQLAWRState:
    return state.replace(critic=critic)
