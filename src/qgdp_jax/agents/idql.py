"""IDQL (Hansen-Estruch et al. 2023): an IQL critic plus an unweighted behaviour diffusion
policy; at test time N candidates from the diffusion, the one with the largest
min(Q_1, Q_2) is played. N is the test-time knob (16, 64, 256; 64 the published default).

``idql`` uses the project's parts: IQL's critic (``agents.iql``, 2 x 256 ReLU, expectile 0.7)
and qGDP's eps-net (3 x 256 Mish) with every label null, T = 5, VP schedule, qGDP's sampler.
``idql_pub`` is the published form (the authors' offline launcher): the same critic, the
LN-ResNet score network (``networks.LNResNetEps``: 3 residual blocks of Dense 1024, LayerNorm,
dropout 0.1), an EMA of the score network (rate 0.001) that the candidates are sampled from,
batch 512, 3M steps in the paper profile. The training-free form on a qGDP checkpoint is
``agents.shared`` (same ``select_best``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import optax
from flax import struct

from qgdp_jax import diffusion, sampler
from qgdp_jax.agents import iql
from qgdp_jax.config import ConfigError
from qgdp_jax.agents.common import (Baseline, BaselineConfig, TrainState, adam, apply_gradients,
                                    check_chain, check_mish_backward, in_range, knob_mask,
                                    make_scan, new_train_state, positive, positive_int,
                                    relu_mlp)
from qgdp_jax.networks import EpsNet, LNResNetEps, apply_ensemble, critic_input, init_ensemble

IDQL_N = (16, 64, 256)
SCORE_NETS = ("mlp", "ln_resnet")


@dataclasses.dataclass(frozen=True)
class IDQLConfig(BaselineConfig):
    algo = "idql"
    knob = "N"
    knob_grid = tuple(float(n) for n in IDQL_N)

    learning_rate: float = 3e-4
    target_ema: float = 0.005
    expectile: float = 0.7
    critic_hidden_dim: int = 256
    critic_layers: int = 2
    hidden_dim: int = 256
    num_layers: int = 3
    embed_dim: int = 16
    diffusion_steps: int = 5
    beta_min: float = 0.1
    beta_max: float = 10.0
    max_candidates: int = 256   # candidates drawn per state; a knob N uses the first N
    clip_denoised: bool = True
    sample_variance: str = "beta"
    # score network: "mlp" (qGDP's eps-net: hidden_dim, num_layers, embed_dim) or "ln_resnet"
    # (the published one: hidden_dim, num_blocks, time_dim, cond_dim, dropout_rate)
    score_net: str = "mlp"
    num_blocks: int = 3
    time_dim: int = 64
    cond_dim: int = 128
    dropout_rate: float = 0.1
    actor_ema: float = 0.0      # > 0: candidates come from an EMA of the score network
    clip_every_step: bool = False   # clip each a^{i-1} to the bounds (the published sampler)
    mish_backward: str = "autodiff"  # the score net's Mish backward, as DQLConfig's

    def validate(self) -> None:
        super().validate()
        positive("learning_rate", self.learning_rate)
        in_range("target_ema", self.target_ema, 0.0, 1.0, closed=True)
        in_range("expectile", self.expectile, 0.0, 1.0)
        for name in ("critic_hidden_dim", "critic_layers", "hidden_dim", "num_layers",
                     "embed_dim", "diffusion_steps", "max_candidates", "num_blocks", "cond_dim"):
            positive_int(name, getattr(self, name))
        if self.score_net not in SCORE_NETS:
            raise ConfigError(f"score_net must be one of {', '.join(SCORE_NETS)}, "
                              f"got {self.score_net!r}")
        if self.time_dim < 2 or self.time_dim % 2:
            raise ConfigError(f"time_dim must be an even integer >= 2, got {self.time_dim!r}")
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ConfigError(f"dropout_rate must be in [0, 1), got {self.dropout_rate!r}")
        in_range("actor_ema", self.actor_ema, 0.0, 1.0, closed=True)
        check_chain(self)
        check_mish_backward(self)


@dataclasses.dataclass(frozen=True)
class IDQLPublishedConfig(IDQLConfig):
    """IDQL with the score network and settings of the authors' offline launcher."""
    algo = "idql_pub"

    score_net: str = "ln_resnet"
    actor_ema: float = 0.001
    batch_size: int = 512
    # the published DDPM sampler: eq. 15's mean from the raw eps, each a^{i-1} clipped
    clip_denoised: bool = False
    clip_every_step: bool = True


@struct.dataclass
class IDQLState:
    eps: TrainState
    eps_ema: object         # EMA of eps.params at rate actor_ema (equal to the init if 0)
    q: TrainState
    target_q: object
    value: TrainState


def candidates(eps_fn, sched, key, states, num: int, action_dim: int, **sampler_kw):
    """``num`` i.i.d. actions per state from the null-label chain: (B, S) -> (B, num, A)."""
    b = states.shape[0]
    rep = jnp.repeat(states, num, axis=0)
    a = sampler.reverse_chain(sampler.null_eps(eps_fn, rep), sched, key, b * num, action_dim,
                              **sampler_kw)
    return a.reshape(b, num, action_dim)


def select_best(cands: jax.Array, q: jax.Array, n) -> jax.Array:
    """IDQL's greedy choice: argmax over the first n candidates of q. cands (B, M, A), q (B, M),
    n <= M scalar (may be traced) -> (B, A)."""
    q = jnp.where(knob_mask(q.shape[-1], n)[None], q, -jnp.inf)
    return cands[jnp.arange(cands.shape[0]), jnp.argmax(q, axis=-1)]


def make_agent(cfg: IDQLConfig, obs_dim: int, action_dim: int) -> Baseline:
    return _make_agent(cfg, int(obs_dim), int(action_dim))


@functools.lru_cache(maxsize=8)
def _make_agent(cfg: IDQLConfig, obs_dim: int, action_dim: int) -> Baseline:
    rm = cfg.mish_backward == "recompute"
    if cfg.score_net == "ln_resnet":
        eps_net = LNResNetEps(action_dim, cfg.hidden_dim, cfg.num_blocks, cfg.time_dim,
                              cfg.cond_dim, cfg.dropout_rate, recompute_mish=rm)
    else:
        eps_net = EpsNet(action_dim, cfg.hidden_dim, cfg.num_layers, cfg.embed_dim,
                         recompute_mish=rm)
    dropout = cfg.score_net == "ln_resnet" and cfg.dropout_rate > 0
    qnet = relu_mlp(1, cfg.critic_hidden_dim, cfg.critic_layers)
    vnet = relu_mlp(1, cfg.critic_hidden_dim, cfg.critic_layers)
    sched = diffusion.make_schedule(cfg.diffusion_steps, cfg.beta_min, cfg.beta_max)
    eps_tx = adam(cfg.learning_rate, cfg.num_steps)
    q_tx, v_tx = adam(cfg.learning_rate), adam(cfg.learning_rate)
    critic_update = iql.make_critic_update(qnet, vnet, q_tx, v_tx, cfg.expectile, cfg.discount,
                                           cfg.target_ema)
    sampler_kw = dict(clip_denoised=cfg.clip_denoised, clip_every_step=cfg.clip_every_step,
                      sample_variance=cfg.sample_variance,
                      max_action=cfg.max_action)

    def eps(params, *args):
        return eps_net.apply({"params": params}, *args)

    def bc_loss(params, key, a, s):
        """The unweighted eps-loss mean ||eps - eps_theta(a_t, t | s)||^2, labels null (the
        published code sums over action dims: A times this, which Adam's step does not see)."""
        if dropout:    # the score net in training mode, its own dropout key
            key, k_drop = jax.random.split(key)
            fn = lambda *args: eps_net.apply({"params": params}, *args, training=True,
                                             rngs={"dropout": k_drop})
        else:
            fn = functools.partial(eps, params)
        return diffusion.cfg_loss(fn, sched, key, a, s, jnp.zeros((a.shape[0],)), 1.0)

    def init(key, dataset=None):
        del dataset
        k_e, k_q, k_v = jax.random.split(key, 3)
        s, a = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
        ep = eps_net.init(k_e, a, jnp.zeros((1,), jnp.int32), jnp.zeros((1,)),
                          jnp.ones((1,), bool), s)["params"]
        qp = init_ensemble(qnet, k_q, iql.NUM_Q, critic_input(s, a))
        return IDQLState(new_train_state(eps_tx, ep), ep, new_train_state(q_tx, qp), qp,
                         new_train_state(v_tx, vnet.init(k_v, s)["params"]))

    def train_step(state: IDQLState, batch, key):
        g, m_e = jax.grad(bc_loss, has_aux=True)(state.eps.params, key, batch.actions,
                                                 batch.observations)
        q_ts, target, v_ts, m_c = critic_update(state.q, state.target_q, state.value, batch)
        eps_ts = apply_gradients(eps_tx, state.eps, g)
        eps_ema = state.eps_ema
        if cfg.actor_ema > 0:
            eps_ema = optax.incremental_update(eps_ts.params, eps_ema, cfg.actor_ema)
        return IDQLState(eps_ts, eps_ema, q_ts, target, v_ts), {**m_e, **m_c}

    def policy_params(state: IDQLState):
        eps_params = state.eps_ema if cfg.actor_ema > 0 else state.eps.params
        return {"eps": eps_params, "target_q": state.target_q}

    def sample(params, states, n=64.0, lam=None, key=None):
        """max_candidates actions per state, the best of the first n by min_i Q_target_i."""
        del lam
        cands = candidates(functools.partial(eps, params["eps"]), sched, key, states,
                           cfg.max_candidates, action_dim, **sampler_kw)
        b, m = cands.shape[:2]
        q = apply_ensemble(qnet, params["target_q"], critic_input(
            jnp.repeat(states, m, axis=0), cands.reshape(b * m, -1)))[..., 0].min(0)
        return select_best(cands, q.reshape(b, m), n)

    extra = {"eps_net": eps_net, "schedule": sched, "bc_loss": bc_loss, "qnet": qnet}
    return Baseline(cfg, obs_dim, action_dim, init, train_step,
                    make_scan(train_step, cfg.batch_size), policy_params, sample, extra)
