"""What every baseline shares: the frozen-config base, the train state, one gradient update,
the Gaussian actor, observation statistics, the one-phase ``make_train`` and the policy
interface the grid evaluation calls.

A baseline agent is a ``Baseline`` of pure functions:

    agent = make_baseline(cfg, obs_dim, action_dim)          # qgdp_jax.agents
    state = agent.init(key, dataset)                         # flax.struct state, immutable
    state, metrics = agent.train_scan(state, dataset, key, 1000)  # 1000 steps, one dispatch
    actions = agent.sample(agent.policy_params(state), states, knob, 0.0, key)

``sample`` has qGDP's ``agent.sample`` signature (params, states (B, S), q, lambda, key), with
the method's test-time knob (IDQL's N, DQL's temperature; ignored by knob-less methods) in the
q slot, so ``evaluation.make_grid_evaluator`` and ``experiments.grid_eval.evaluate_grid`` score
a baseline exactly as they score qGDP: a knob grid is a q grid with one lambda.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any, Callable, ClassVar, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from qgdp_jax.agent import dispatch_key
from qgdp_jax.config import ConfigError, QGDPConfig
from qgdp_jax.data import Dataset
from qgdp_jax.networks import MLP

TRAIN_PHASE = 0  # the one phase of a baseline, in ``agent.dispatch_key``'s schedule


# ----------------------------------------------------------------------------- configs

@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """Base of the baselines' frozen configs: validation on construction (one-line
    ``ConfigError``), JSON round trip, unknown keys rejected. Subclasses set ``algo``, the
    knob's name and default grid, and extend ``validate``."""

    algo: ClassVar[str] = ""
    knob: ClassVar[str | None] = None          # name of the test-time knob, None if there is none
    knob_grid: ClassVar[tuple] = (0.0,)        # settings selected from (paper protocol)

    batch_size: int = 256
    num_steps: int = 1_000_000
    steps_per_dispatch: int = 1000
    discount: float = 0.99
    max_action: float = 1.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        positive_int("batch_size", self.batch_size)
        positive_int("num_steps", self.num_steps)
        positive_int("steps_per_dispatch", self.steps_per_dispatch)
        in_range("discount", self.discount, 0.0, 1.0, closed=True)
        positive("max_action", self.max_action)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown {cls.algo} config keys: {sorted(unknown)}")
        return cls(**d)

    def replace(self, **changes: Any):
        return dataclasses.replace(self, **changes)


def positive(name: str, value) -> None:
    if not (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")


def positive_int(name: str, value) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
        raise ConfigError(f"{name} must be an integer > 0, got {value!r}")


# the settings of qGDP's own field (QGDPConfig.mish_backward), so the two cannot drift apart
MISH_BACKWARDS = typing.get_args(typing.get_type_hints(QGDPConfig)["mish_backward"])


def check_mish_backward(cfg) -> None:
    """``mish_backward`` of a baseline with Mish networks (DQL, IDQL), as qGDP's
    (``QGDPConfig.mish_backward``): "recompute" is the same updates to float rounding with
    fewer activation bytes per step; ConfigError in one line."""
    if cfg.mish_backward not in MISH_BACKWARDS:
        raise ConfigError(f"mish_backward must be one of {', '.join(MISH_BACKWARDS)}, got "
                          f"{cfg.mish_backward!r}")


def check_chain(cfg) -> None:
    """A diffusion baseline's VP chain fields (``beta_min``, ``beta_max``, ``sample_variance``);
    ConfigError in one line."""
    if not 0.0 < cfg.beta_min < cfg.beta_max:
        raise ConfigError(f"need 0 < beta_min < beta_max, got {cfg.beta_min!r}, "
                          f"{cfg.beta_max!r}")
    if cfg.sample_variance not in ("posterior", "beta"):
        raise ConfigError(f"sample_variance must be 'posterior' or 'beta', got "
                          f"{cfg.sample_variance!r}")


def in_range(name: str, value, lo: float, hi: float, closed: bool = False) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and (
        lo <= value <= hi if closed else lo < value < hi)
    if not ok:
        raise ConfigError(f"{name} must lie in {'[' if closed else '('}{lo:g}, {hi:g}"
                          f"{']' if closed else ')'}, got {value!r}")


# ----------------------------------------------------------------------------- states

@struct.dataclass
class TrainState:
    """One network's params, its optimizer state and its update count."""

    params: Any
    opt_state: Any
    step: jax.Array


def new_train_state(tx: optax.GradientTransformation, params) -> TrainState:
    return TrainState(params, tx.init(params), jnp.zeros((), jnp.int32))


def apply_gradients(tx: optax.GradientTransformation, ts: TrainState, grads) -> TrainState:
    """One optimizer update of ``ts`` (the step shared by every network of every baseline)."""
    updates, opt_state = tx.update(grads, ts.opt_state, ts.params)
    return TrainState(optax.apply_updates(ts.params, updates), opt_state, ts.step + 1)


def adam(learning_rate: float, decay_steps: int | None = None, max_grad_norm: float = 0.0,
         weight_decay: float = 0.0) -> optax.GradientTransformation:
    """Adam (AdamW if ``weight_decay``), with cosine decay of the rate to 0 over ``decay_steps``
    if given, and global-norm gradient clipping first if ``max_grad_norm`` > 0."""
    lr = optax.cosine_decay_schedule(learning_rate, decay_steps) if decay_steps else learning_rate
    opt = optax.adamw(lr, weight_decay=weight_decay) if weight_decay else optax.adam(lr)
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), opt) if max_grad_norm > 0 else opt


@struct.dataclass
class ObsStats:
    """Per-dimension observation mean and std (S,) over the dataset (TD3+BC normalizes by
    them; kept in the state so a checkpoint is self-contained)."""

    mean: jax.Array
    std: jax.Array


def obs_stats(dataset: Dataset) -> ObsStats:
    return ObsStats(dataset.observations.mean(0), dataset.observations.std(0))


def placeholder_dataset(obs_dim: int, action_dim: int) -> Dataset:
    """A one-row zero dataset: what ``init`` reads under ``jax.eval_shape`` (shapes only)."""
    z = lambda *shape: jnp.zeros(shape, jnp.float32)
    return Dataset(z(1, obs_dim), z(1, action_dim), z(1), z(1, obs_dim), z(1))


# ----------------------------------------------------------------------------- networks

def relu_mlp(out_dim: int, hidden_dim: int = 256, num_layers: int = 2) -> MLP:
    """The baselines' 2 x 256 ReLU MLP (``networks.MLP`` with ReLU)."""
    return MLP(hidden_dim, num_layers, out_dim, activation="relu")


class GaussianActor(nn.Module):
    """IQL's policy: mean tanh(MLP(s)) (A,), state-independent log-std clipped to
    [log_std_min, log_std_max]. Returns (mean (B, A), log_std (A,))."""

    action_dim: int
    hidden_dim: int = 256
    num_layers: int = 2
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, s):
        mean = jnp.tanh(relu_mlp(self.action_dim, self.hidden_dim, self.num_layers)(s))
        log_std = self.param("log_std", nn.initializers.zeros, (self.action_dim,))
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def gaussian_log_prob(a: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log N(a; mean, diag(exp(log_std)^2)) summed over the action axis: (B, A) -> (B,)."""
    z = (a - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)


def ema(target, online, rate):
    """target <- (1 - rate) target + rate online, leaf by leaf (rate may be traced)."""
    return jax.tree.map(lambda t, o: (1.0 - rate) * t + rate * o, target, online)


def select_tree(pred, on_true, on_false):
    """``on_true`` where the scalar ``pred`` holds, else ``on_false``, leaf by leaf."""
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), on_true, on_false)


# ----------------------------------------------------------------------------- the agent

class Baseline(NamedTuple):
    """Pure functions of one baseline, bound to its config and (obs_dim, action_dim).

    init(key, dataset) -> state; train_step(state, batch: Dataset, key) -> (state, metrics);
    train_scan(state, dataset, key, n) -> (state, chunk-mean metrics); policy_params(state) ->
    what ``sample`` reads; sample(params, states (B, S), knob, lam, key) -> (B, A)."""

    config: Any
    obs_dim: int
    action_dim: int
    init: Callable
    train_step: Callable
    train_scan: Callable
    policy_params: Callable
    sample: Callable
    extra: dict  # method-specific pure functions (losses, nets), for tests and reuse


def make_scan(train_step: Callable, batch_size: int, unroll: int = 1) -> Callable:
    """``train_scan(state, dataset, key, num_steps)``: ``num_steps`` steps in one lax.scan, each
    on a uniform batch drawn inside (``data.sample_batch``'s draw); metrics averaged."""
    from qgdp_jax.data import sample_indices, take

    def train_scan(state, dataset: Dataset, key: jax.Array, num_steps: int):
        n = dataset.observations.shape[0]

        def body(st, k):
            k_idx, k_step = jax.random.split(k)
            return train_step(st, take(dataset, sample_indices(k_idx, n, batch_size)), k_step)

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, num_steps),
                                      unroll=min(unroll, num_steps))
        return state, jax.tree.map(jnp.mean, metrics)

    return train_scan


def make_train(agent: Baseline):
    """purejaxrl-style ``train(key, dataset) -> (state, metrics (C, ...))``: the whole run as
    one jittable function, dispatch c of the one phase keyed by ``dispatch_key(key, 0, c)``
    (the chunked driver's schedule, so both give the same result for the same key).
    Seeds: ``jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, dataset)``."""
    cfg = agent.config
    spd = cfg.steps_per_dispatch
    full, rest = divmod(cfg.num_steps, spd)

    def train(key, dataset):
        state = agent.init(key, dataset)
        metrics = []
        if full:
            state, m = jax.lax.scan(
                lambda st, c: agent.train_scan(st, dataset, dispatch_key(key, TRAIN_PHASE, c),
                                               spd), state, jnp.arange(full))
            metrics.append(m)
        if rest:
            state, m = agent.train_scan(state, dataset, dispatch_key(key, TRAIN_PHASE, full), rest)
            metrics.append(jax.tree.map(lambda x: x[None], m))
        return state, jax.tree.map(lambda *xs: jnp.concatenate(xs), *metrics)

    return train


def knob_mask(num_max: int, n) -> jax.Array:
    """(num_max,) bool: the first ``n`` of ``num_max`` i.i.d. candidates (n may be traced), so
    one compiled program scores every N of a grid up to ``num_max``."""
    return jnp.arange(num_max) < jnp.asarray(n).astype(jnp.int32)
