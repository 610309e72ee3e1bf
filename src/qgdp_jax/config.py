"""Frozen configuration with the paper's defaults (Table 5, appendix C)."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Literal

VARIANTS = ("q", "geq")
# Paper Table 5: N = 11 for qGDP-Q, 101 for qGDP-GeQ.
DEFAULT_NUM_QUANTILES = {"q": 11, "geq": 101}


class ConfigError(ValueError):
    """A configuration value is out of its valid range."""


@dataclasses.dataclass(frozen=True)
class QGDPConfig:
    """All hyperparameters of qGDP. Defaults are the paper's (Table 5) unless noted.

    ``num_quantiles=None`` picks the paper's N for the variant (11 for ``"q"``, 101 for ``"geq"``).
    """

    variant: Literal["q", "geq"] = "q"
    num_quantiles: int | None = None
    # Label of a sample whose Q exceeds k quantiles: "lower" (k - 1)/(N - 1), the level of the
    # highest quantile it beats (eq. 12 in quantile units); "upper" k/(N - 1), one step higher
    # (labels.py; docs/method.md says which the toy study supports).
    label_unit: Literal["lower", "upper"] = "lower"
    # IQL critic (eq. 7-9); expectile 0.7 locomotion, 0.9 antmaze.
    expectile: float = 0.7
    discount: float = 0.99
    target_ema: float = 0.005
    # Optimisation (Adam, one learning rate for all networks).
    learning_rate: float = 3e-4
    batch_size: int = 2560
    critic_steps: int = 400_000
    actor_steps: int = 400_000
    # Steps fused into one jitted dispatch with lax.scan, and how many of them are unrolled
    # into one loop iteration (a GPU while-loop iteration has a fixed cost; see docs/results/bench.md).
    steps_per_dispatch: int = 1000
    scan_unroll: int = 1
    # How a critic step runs its seven forward passes (2 Q, V(s), quantiles(s) with gradients;
    # 2 target Q, V(s') frozen). "packed": one batched matmul per layer over all seven (fewest
    # kernels; the setting every recorded run used). "split": the four trainable members in one
    # pass with gradients, the three frozen ones forward-only (28% fewer FLOPs by XLA's count;
    # the same gradients).
    critic_pass: Literal["packed", "split"] = "packed"
    # Mish's backward pass. "autodiff": jax differentiates x * tanh(softplus(x)) and keeps its
    # intermediates (the setting every recorded run used). "recompute": a custom VJP that keeps
    # only the layer's input and recomputes the rest (the same gradient up to float rounding;
    # fewer activation bytes per step, which is what bounds the multi-seed steps).
    mish_backward: Literal["autodiff", "recompute"] = "autodiff"
    # Networks: 3 hidden layers x 256, Mish (C.1).
    hidden_dim: int = 256
    num_layers: int = 3
    embed_dim: int = 16
    # Diffusion: T = 5, variance-preserving schedule (Song et al. 2020) with DQL's b_min/b_max.
    diffusion_steps: int = 5
    beta_min: float = 0.1
    beta_max: float = 10.0
    # Classifier-free training: probability that a label is replaced by the null label.
    # Not stated in the paper; 0.1 is within Ho & Salimans' recommended 0.1-0.2.
    label_dropout: float = 0.1
    # Sinusoidal embedding of the label is taken of label * label_scale (one 0.1-quantile
    # step is one unit of the embedding's fastest frequency).
    label_scale: float = 10.0
    # Sampler: eq. 15's variance beta_i (the posterior variance under-disperses at T = 5: the toy
    # study's behaviour samples had mean radius 2.0 vs the data's 2.77 with it, 2.62 with beta_i),
    # with x0 clipped to the action bounds as in DQL's code; clip_denoised=False is eq. 15 exactly.
    clip_denoised: bool = True
    sample_variance: Literal["posterior", "beta"] = "beta"
    max_action: float = 1.0

    def __post_init__(self) -> None:
        if self.num_quantiles is None:
            if self.variant not in VARIANTS:
                raise ConfigError(f"unknown variant {self.variant!r}; expected one of {VARIANTS}")
            object.__setattr__(self, "num_quantiles", DEFAULT_NUM_QUANTILES[self.variant])
        validate_config(self)

    # --- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "QGDPConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown config keys: {sorted(unknown)}")
        return cls(**d)

    def replace(self, **changes: Any) -> "QGDPConfig":
        return dataclasses.replace(self, **changes)


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ConfigError(f"{name} must be a finite number > 0, got {value!r}")


def _positive_int(name: str, value: int) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value > 0):
        raise ConfigError(f"{name} must be an integer > 0, got {value!r}")


def _either(name: str, value: Any, first: str, second: str) -> None:
    if value not in (first, second):
        raise ConfigError(f"{name} must be {first!r} or {second!r}, got {value!r}")


def validate_config(c: QGDPConfig) -> None:
    """Raise ``ConfigError`` with a one-line message for any out-of-range value."""
    if c.variant not in VARIANTS:
        raise ConfigError(f"unknown variant {c.variant!r}; expected one of {VARIANTS}")
    if not isinstance(c.num_quantiles, int) or c.num_quantiles < 2:
        raise ConfigError(f"num_quantiles must be an integer >= 2, got {c.num_quantiles!r}")
    if not isinstance(c.diffusion_steps, int) or c.diffusion_steps < 1:
        raise ConfigError(f"diffusion_steps (T) must be an integer >= 1, got {c.diffusion_steps!r}")
    _positive("learning_rate", c.learning_rate)
    _positive_int("batch_size", c.batch_size)
    _positive_int("steps_per_dispatch", c.steps_per_dispatch)
    _positive_int("scan_unroll", c.scan_unroll)
    _positive_int("hidden_dim", c.hidden_dim)
    _positive_int("num_layers", c.num_layers)
    _positive_int("embed_dim", c.embed_dim)
    if c.embed_dim % 2:
        raise ConfigError(f"embed_dim must be even (sin/cos halves), got {c.embed_dim}")
    for name in ("critic_steps", "actor_steps"):
        v = getattr(c, name)
        if not (isinstance(v, int) and v >= 0):
            raise ConfigError(f"{name} must be an integer >= 0, got {v!r}")
    for name in ("expectile", "target_ema"):
        v = getattr(c, name)
        if not (0.0 < v < 1.0 or (name == "target_ema" and v == 1.0)):
            raise ConfigError(f"{name} must lie in (0, 1), got {v!r}")
    if not 0.0 <= c.discount <= 1.0:
        raise ConfigError(f"discount must lie in [0, 1], got {c.discount!r}")
    if not 0.0 <= c.label_dropout < 1.0:
        raise ConfigError(f"label_dropout must lie in [0, 1), got {c.label_dropout!r}")
    if not 0.0 < c.beta_min < c.beta_max:
        raise ConfigError(f"need 0 < beta_min < beta_max, got {c.beta_min!r}, {c.beta_max!r}")
    _positive("label_scale", c.label_scale)
    _positive("max_action", c.max_action)
    _either("critic_pass", c.critic_pass, "packed", "split")
    _either("mish_backward", c.mish_backward, "autodiff", "recompute")
    _either("sample_variance", c.sample_variance, "posterior", "beta")
    _either("label_unit", c.label_unit, "lower", "upper")
