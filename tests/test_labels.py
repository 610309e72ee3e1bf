"""Eq. 12 / eq. 13 labels on constructed cases."""

import jax
import jax.numpy as jnp
import numpy as np

from qgdp_jax import labels


def test_eq12_counts_and_quantile_units():
    v = jnp.asarray([[0.0, 1.0, 2.0, 3.0, 4.0]] * 4)  # N = 5, nominal levels 0, .25, .5, .75, 1
    q = jnp.asarray([-1.0, 0.5, 2.0, 9.0])
    k = labels.exceed_counts(q, v)
    np.testing.assert_array_equal(k, [0, 1, 2, 5])  # strict '>' : Q = 2.0 exceeds only 0 and 1
    y = labels.quantile_labels(k, 5)
    np.testing.assert_allclose(y, [-0.25, 0.0, 0.25, 1.0])


def test_eq13_geq_labels_are_uniform_over_exceeded_levels():
    n = 5
    counts = jnp.full((200_000,), 3, jnp.int32)  # exceeds levels 0, .25, .5
    y = np.asarray(labels.geq_labels(jax.random.key(0), counts, n))
    values, freq = np.unique(y, return_counts=True)
    np.testing.assert_allclose(values, [0.0, 0.25, 0.5])
    np.testing.assert_allclose(freq / freq.sum(), [1 / 3] * 3, atol=0.01)


def test_geq_edge_cases_and_consistency_with_q():
    counts = jnp.asarray([0, 1, 5], jnp.int32)
    for seed in range(5):
        y = labels.geq_labels(jax.random.key(seed), counts, 5)
        np.testing.assert_allclose(y[:2], [-0.25, 0.0])  # empty set -> below-lowest label
        assert 0.0 <= float(y[2]) <= 1.0
    # the qGDP-Q label is the largest label in the GeQ set
    many = jnp.full((5000,), 4, jnp.int32)
    y = labels.geq_labels(jax.random.key(1), many, 5)
    assert float(y.max()) == float(labels.quantile_labels(many, 5)[0])


def test_geq_labels_change_with_key():
    counts = jnp.full((1000,), 50, jnp.int32)
    a = labels.geq_labels(jax.random.key(0), counts, 101)
    b = labels.geq_labels(jax.random.key(1), counts, 101)
    assert not np.array_equal(np.asarray(a), np.asarray(b))
