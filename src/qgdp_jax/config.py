"""Frozen configuration with the paper's defaults (Table 5, appendix C)."""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import typing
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
    # into one loop iteration (a GPU while-loop iteration has a fixed cost; see
    # docs/results/bench.md).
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
    # How several seeds trained together share one program (one seed is unaffected). "vmap":
    # jax.vmap of the one-seed step (the setting every recorded run used); the packed critic's
    # matmuls then carry a seed and a member batch axis. "fold": the seed axis folded into the
    # member axis (agent.SeedSteps), one batched matmul over seeds x members per layer. The
    # same updates up to float rounding.
    seed_batching: Literal["vmap", "fold"] = "vmap"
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
            _check_type("variant", self.variant)
            object.__setattr__(self, "num_quantiles", DEFAULT_NUM_QUANTILES[self.variant])
        validate_config(self)

    # --- serialisation -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "QGDPConfig":
        if not isinstance(d, dict):
            raise ConfigError(f"a config must be a mapping of field names to values, got {d!r}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown config keys: {sorted(map(str, unknown))}; expected "
                              f"some of {sorted(known)}")
        return cls(**d)

    def replace(self, **changes: Any) -> "QGDPConfig":
        return dataclasses.replace(self, **changes)


def _kind(name: str) -> str:
    """A field's type as validated: "bool", "int", "int?" (int or None), "float" or "literal"."""
    hint = _HINTS[name]
    if typing.get_origin(hint) is Literal:
        return "literal"
    if hint is bool:
        return "bool"
    if hint is int:
        return "int"
    if hint is float:
        return "float"
    if set(typing.get_args(hint)) == {int, type(None)}:
        return "int?"
    raise TypeError(f"QGDPConfig.{name}: no validation for type {hint!r}")  # a new field's type


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _check_type(name: str, v: Any) -> None:
    kind = _kind(name)
    if kind == "literal":
        allowed = typing.get_args(_HINTS[name])
        if not (isinstance(v, str) and v in allowed):
            raise ConfigError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {v!r}")
    elif kind == "bool" and not isinstance(v, bool):
        raise ConfigError(f"{name} must be true or false, got {v!r}")
    elif kind in ("int", "int?") and not _is_int(v) and not (kind == "int?" and v is None):
        raise ConfigError(f"{name} must be an integer{_want(name)}, got {v!r}")
    elif kind == "float" and not (_is_number(v) and math.isfinite(v)):
        raise ConfigError(f"{name} must be a finite number{_want(name)}, got {v!r}")


# Each numeric field's range: (low, low_included, high, high_included); None = unbounded.
_RANGES: dict[str, tuple] = {
    "num_quantiles": (2, True, None, False),
    "expectile": (0.0, False, 1.0, False),
    "discount": (0.0, True, 1.0, True),
    "target_ema": (0.0, False, 1.0, True),
    "learning_rate": (0.0, False, None, False),
    "batch_size": (1, True, None, False),
    "critic_steps": (0, True, None, False),
    "actor_steps": (0, True, None, False),
    "steps_per_dispatch": (1, True, None, False),
    "scan_unroll": (1, True, None, False),
    "hidden_dim": (1, True, None, False),
    "num_layers": (1, True, None, False),
    "embed_dim": (2, True, None, False),
    "diffusion_steps": (1, True, None, False),
    "beta_min": (0.0, False, None, False),
    "beta_max": (0.0, False, None, False),
    "label_dropout": (0.0, True, 1.0, False),
    "label_scale": (0.0, False, None, False),
    "max_action": (0.0, False, None, False),
}


def _want(name: str) -> str:
    """" >= 1", " in (0.0, 1.0)", ...: the range ``name`` accepts ("" if any value)."""
    if name not in _RANGES:
        return ""
    lo, lo_in, hi, hi_in = _RANGES[name]
    if hi is None:
        return f" {'>=' if lo_in else '>'} {lo}"
    return f" in {'[' if lo_in else '('}{lo}, {hi}{']' if hi_in else ')'}"


def _check_range(name: str, v: Any) -> None:
    lo, lo_in, hi, hi_in = _RANGES[name]
    if not ((lo is None or (v >= lo if lo_in else v > lo))
            and (hi is None or (v <= hi if hi_in else v < hi))):
        raise ConfigError(f"{name} must be{_want(name)}, got {v!r}")


def validate_config(c: QGDPConfig) -> None:
    """Raise ``ConfigError`` with a one-line message naming the first field whose type (bools
    are bools, counts are ints, literals one of their values, floats finite numbers) or range
    is wrong, and what it accepts."""
    for f in dataclasses.fields(c):
        v = getattr(c, f.name)
        _check_type(f.name, v)
        if f.name in _RANGES and v is not None:
            _check_range(f.name, v)
    if c.embed_dim % 2:
        raise ConfigError(f"embed_dim must be even (sin/cos halves), got {c.embed_dim}")
    if not c.beta_min < c.beta_max:
        raise ConfigError(f"need 0 < beta_min < beta_max, got {c.beta_min!r}, {c.beta_max!r}")


_HINTS = typing.get_type_hints(QGDPConfig)
