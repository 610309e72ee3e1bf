"""Quantile labels of dataset actions: qGDP-Q (eq. 12) and qGDP-GeQ (eq. 13), in quantile units.

With quantiles V^0 < ... < V^{N-1} (non-crossing by construction) and nominal levels
i / (N - 1), a sample whose Q exceeds k of them gets

* qGDP-Q:   y = (k - 1) / (N - 1)  -- the level of the highest quantile exceeded, eq. 12's count
                                     k shifted to quantile units. k = N (above all) gives y = 1.0,
                                     "top of the behaviour distribution"; k = 0 gives -1/(N-1).
* qGDP-GeQ: y ~ U{ i / (N - 1) : i < k } -- one exceeded level drawn per sample per batch (eq. 13's
                                     set {i | Q > V^i} is exactly {0..k-1} when quantiles do not
                                     cross). k = 0 (empty set) gives -1/(N-1), as for qGDP-Q.

So in both variants q = 1.0 asks for "better than the behaviour's 99.99% quantile", and q > 1
extrapolates along the label axis (paper section 4 (c)).

``label_unit="upper"`` (``QGDPConfig.label_unit``) labels a sample with the upper end of its
interval instead, k / (N - 1): every label above moves up by one step 1 / (N - 1), in both variants.
qGDP-Q: a sample between the 0.9 and 0.9999 quantiles (k = N - 1) carries 1.0, one above all
quantiles (k = N) N / (N - 1), k = 0 gives 0. qGDP-GeQ: one level drawn from
{(i + 1) / (N - 1) : Q > V^i} = {1/(N-1), ..., k/(N-1)}; k = 0 gives 0. The qGDP-Q label stays
the largest GeQ label.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def exceed_counts(q_values: jax.Array, v_quantiles: jax.Array) -> jax.Array:
    """Eq. 12's sum_i 1(Q(s, a) > V^i(s)). q_values (B,), v_quantiles (B, N) -> (B,) int32."""
    return jnp.sum(q_values[:, None] > v_quantiles, axis=-1).astype(jnp.int32)


LABEL_UNITS = ("lower", "upper")


def _unit_offset(label_unit: str) -> int:
    """Steps of 1/(N-1) added to the "lower" label: 0 for "lower", 1 for "upper"."""
    if label_unit not in LABEL_UNITS:
        raise ValueError(f"unknown label_unit {label_unit!r}; expected one of {LABEL_UNITS}")
    return LABEL_UNITS.index(label_unit)


def quantile_labels(counts: jax.Array, num_quantiles: int, label_unit: str = "lower") -> jax.Array:
    """qGDP-Q labels in quantile units: (k - 1) / (N - 1) ("lower") or k / (N - 1) ("upper").

    counts (B,) int -> (B,) float32.
    """
    shift = 1 - _unit_offset(label_unit)
    return (counts.astype(jnp.float32) - shift) / (num_quantiles - 1)


def geq_labels(key: jax.Array, counts: jax.Array, num_quantiles: int,
               label_unit: str = "lower") -> jax.Array:
    """qGDP-GeQ labels: for each sample one level drawn uniformly from {i/(N-1) : i < k}
    ("lower") or {(i + 1)/(N-1) : i < k} ("upper").

    counts (B,) int -> (B,) float32; k = 0 maps to -1/(N-1) ("lower") or 0 ("upper"). A fresh key
    per batch draws a fresh label per sample, as Algorithm 1 samples the label set anew each step.
    """
    u = jax.random.uniform(key, counts.shape)
    idx = jnp.floor(u * counts.astype(jnp.float32)).astype(jnp.int32)  # uniform in {0..k-1}
    idx = jnp.minimum(idx, counts - 1)  # guards u * k rounding up to k; k = 0 -> -1
    return (idx + _unit_offset(label_unit)).astype(jnp.float32) / (num_quantiles - 1)


def labels_for_batch(variant: str, key: jax.Array, counts: jax.Array, num_quantiles: int,
                     label_unit: str = "lower") -> jax.Array:
    """Dispatch on the variant ("q" or "geq") -> (B,) float32 labels."""
    if variant == "q":
        return quantile_labels(counts, num_quantiles, label_unit)
    if variant == "geq":
        return geq_labels(key, counts, num_quantiles, label_unit)
    raise ValueError(f"unknown variant {variant!r}")
