"""Eq. 12 / eq. 13 labels on constructed cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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


def _sum_head(raw):
    """monotone_quantiles' sum without the running max: base + cumsum(softplus(gaps))."""
    base, gaps = raw[..., :1], jax.nn.softplus(raw[..., 1:])
    return jnp.concatenate([base, base + jnp.cumsum(gaps, axis=-1)], axis=-1)


def test_monotone_quantiles_tie_in_float32_but_never_decrease():
    from qgdp_jax.networks import monotone_quantiles
    # a gap below half an ulp of the base vanishes; softplus of a very negative gap is 0
    v = np.asarray(monotone_quantiles(jnp.asarray([5.0, -17.0, 0.0, -200.0])))
    assert v[0] == v[1] and v[1] < v[2] and v[2] == v[3]
    rng = np.random.default_rng(0)
    raw = np.concatenate([rng.normal(size=(500, 101)) * 10.0 ** rng.uniform(-1, 2.5, (500, 1)),
                          rng.normal(size=(500, 101)) - 30.0], 0).astype(np.float32)
    raw[500:, 0] = rng.normal(size=500) * 1e3  # large bases, gaps that mostly vanish
    v = np.asarray(jax.jit(monotone_quantiles)(jnp.asarray(raw)))
    assert (np.diff(v, axis=-1) >= 0).all()
    assert (np.diff(v, axis=-1) == 0).any()  # strict order does not hold in float32


def test_monotone_quantiles_keep_the_sums_values_and_gradients():
    """The running max changes nothing of a sum that is already non-decreasing, and its
    derivative is the identity: values and gradients are those of the plain sum (the head every
    recorded run used), bit for bit."""
    from qgdp_jax.networks import monotone_quantiles
    raw = jax.random.normal(jax.random.key(0), (64, 11)) * 3.0
    np.testing.assert_array_equal(monotone_quantiles(raw), _sum_head(raw))
    w = jnp.arange(11.0)
    grads = [jax.jit(jax.grad(lambda r, f=f: (f(r) ** 2 * w).sum()))(raw)
             for f in (monotone_quantiles, _sum_head)]
    np.testing.assert_array_equal(grads[0], grads[1])


def test_running_max_lifts_a_sum_that_came_out_one_ulp_low():
    from qgdp_jax.networks import _running_max
    one_up = np.nextafter(np.float32(1), np.float32(2))
    v = jnp.asarray([0.5, one_up, 1.0, 2.0], jnp.float32)  # v_3 an ulp below v_2
    np.testing.assert_array_equal(_running_max(v), [0.5, one_up, one_up, 2.0])
    np.testing.assert_array_equal(jax.grad(lambda x: (_running_max(x) * jnp.arange(4.0)).sum())(v),
                                  [0.0, 1.0, 2.0, 3.0])


def test_labels_on_tied_quantiles():
    """With tied quantiles (V = 0, 1, 1, 1, 2) eq. 12 counts each one strictly below Q: a Q equal
    to the tie exceeds none of its copies, a Q above it all of them, so the exceeded set is
    always the prefix {0..k-1} that eq. 13 draws from."""
    v = jnp.asarray([[0.0, 1.0, 1.0, 1.0, 2.0]] * 4)
    q = jnp.asarray([0.5, 1.0, 1.5, 3.0])
    k = labels.exceed_counts(q, v)
    np.testing.assert_array_equal(k, [1, 1, 4, 5])
    np.testing.assert_allclose(labels.quantile_labels(k, 5), [0.0, 0.0, 0.75, 1.0])
    for row in range(4):
        exceeded = {i for i in range(5) if float(q[row]) > float(v[row, i])}
        assert exceeded == set(range(int(k[row])))
    y = np.asarray(labels.geq_labels(jax.random.key(0), jnp.full((4000,), 4, jnp.int32), 5))
    np.testing.assert_allclose(np.unique(y), [0.0, 0.25, 0.5, 0.75])  # the 4 exceeded levels
    # the same on ties made by the head itself in float32
    from qgdp_jax.networks import monotone_quantiles
    vq = monotone_quantiles(jnp.asarray([[5.0, -17.0, -17.0, 0.0, -200.0]] * 3))
    qv = jnp.asarray([5.0, 5.5, 7.0])
    kq = labels.exceed_counts(qv, vq)
    for row in range(3):
        exceeded = {i for i in range(5) if float(qv[row]) > float(vq[row, i])}
        assert exceeded == set(range(int(kq[row])))
    np.testing.assert_array_equal(kq, [0, 3, 5])


def test_upper_unit_q_labels_by_hand():
    # N = 5: levels 0, .25, .5, .75, 1. Upper end of the interval a sample lies in: k / (N - 1).
    k = jnp.asarray([0, 1, 2, 4, 5], jnp.int32)
    np.testing.assert_allclose(labels.quantile_labels(k, 5, "upper"), [0.0, 0.25, 0.5, 1.0, 1.25])
    np.testing.assert_allclose(labels.quantile_labels(k, 5, "lower"), [-0.25, 0.0, 0.25, 0.75, 1.0])
    # N = 11: a sample between the 0.9 and 0.9999 quantiles (k = 10) carries 1.0 ("upper"),
    # 0.9 ("lower")
    ten = jnp.asarray([10], jnp.int32)
    np.testing.assert_allclose(labels.quantile_labels(ten, 11, "upper"), [1.0])
    np.testing.assert_allclose(labels.quantile_labels(ten, 11, "lower"), [0.9], rtol=1e-6)


def test_upper_unit_geq_labels_by_hand():
    # exceeds levels 0, .25, .5 -> upper ends .25, .5, .75
    counts = jnp.full((200_000,), 3, jnp.int32)
    y = np.asarray(labels.geq_labels(jax.random.key(0), counts, 5, "upper"))
    values, freq = np.unique(y, return_counts=True)
    np.testing.assert_allclose(values, [0.25, 0.5, 0.75])
    np.testing.assert_allclose(freq / freq.sum(), [1 / 3] * 3, atol=0.01)
    # the same key draws the same index: "upper" is "lower" moved up one step, per sample
    lower = np.asarray(labels.geq_labels(jax.random.key(0), counts, 5, "lower"))
    np.testing.assert_allclose(y, lower + 0.25)
    edge = labels.geq_labels(jax.random.key(2), jnp.asarray([0, 1], jnp.int32), 5, "upper")
    np.testing.assert_allclose(edge, [0.0, 0.25])  # empty set -> 0, one level -> its upper end
    many = jnp.full((5000,), 4, jnp.int32)
    g = labels.geq_labels(jax.random.key(1), many, 5, "upper")
    assert float(g.max()) == float(labels.quantile_labels(many, 5, "upper")[0]) == 1.0


def test_label_unit_dispatch_and_config():
    from qgdp_jax.config import ConfigError, QGDPConfig
    k = jnp.asarray([0, 3], jnp.int32)
    np.testing.assert_allclose(labels.labels_for_batch("q", jax.random.key(0), k, 5, "upper"),
                               [0.0, 0.75])
    with pytest.raises(ValueError, match="label_unit"):
        labels.quantile_labels(k, 5, "middle")
    assert QGDPConfig().label_unit == "lower"
    assert QGDPConfig(label_unit="upper").label_unit == "upper"
    with pytest.raises(ConfigError, match="label_unit"):
        QGDPConfig(label_unit="top")


def test_agent_labels_follow_the_configured_unit():
    from qgdp_jax.agent import make_agent
    from qgdp_jax.config import QGDPConfig
    k = jnp.asarray([0, 10, 11], jnp.int32)
    for unit, want in (("lower", [-0.1, 0.9, 1.0]), ("upper", [0.0, 1.0, 1.1])):
        agent = make_agent(QGDPConfig(variant="q", label_unit=unit, hidden_dim=8), 1, 2)
        np.testing.assert_allclose(agent.labels_for(jax.random.key(0), k), want, rtol=1e-6)
