"""The batched snapshot scorer used by experiments.behaviour equals per-snapshot rollouts."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qgdp_jax import sac


class _S(NamedTuple):
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


class _LineEnv:
    """1-D env: obs is the position; reward = first action component; ends after 3 steps."""

    def reset(self, key):
        return _S(jax.random.normal(key, (2,)), jnp.zeros(()), jnp.zeros(()))

    def step(self, s, a):
        obs = s.obs + a[:2]
        return _S(obs, a[0], (jnp.abs(obs[0]) > 1e9).astype(jnp.float32) + (s.done > 0))


def test_snapshot_evaluator_matches_single_rollouts():
    env, actor = _LineEnv(), sac.Actor(2, (8,))
    snaps = [sac.params_to_numpy(actor.init(jax.random.PRNGKey(i), jnp.zeros((1, 2))))
             for i in range(3)]
    flat = {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}
    key = jax.random.PRNGKey(7)
    got = sac.make_snapshot_evaluator(env, actor, 4, 5, group=2)(flat, key)
    assert got.shape == (3, 4)
    single = sac.make_evaluator(env, actor, 4, 5)
    for i in range(3):  # snapshot i sits in group i // 2 at position i % 2 (last group padded)
        k = jax.random.split(jax.random.fold_in(key, 2 * (i // 2)), 2)[i % 2]
        want = single(sac.params_from_numpy(snaps[i]), k)
        np.testing.assert_allclose(got[i], np.asarray(want), rtol=1e-5, atol=1e-5)
    assert not np.allclose(got[0], got[1])  # distinct snapshots really were evaluated apart
