"""The batched snapshot scorer used by experiments.behaviour equals per-snapshot rollouts; the
behaviour artefact it saves round-trips."""

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qgdp_jax.data import behaviour_sac as sac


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


def test_references_ride_in_the_snapshot_rollout():
    """score_with_references: the snapshot rows are the plain snapshot evaluation; the expert
    rows are rollouts of the last snapshot; the random rows do not depend on the params
    (uniform actions) and equal a hand-rolled uniform rollout with the same keys."""
    env, actor = _LineEnv(), sac.Actor(2, (8,))
    snaps = [sac.params_to_numpy(actor.init(jax.random.PRNGKey(i), jnp.zeros((1, 2))))
             for i in range(3)]
    flat = {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}
    key = jax.random.PRNGKey(3)
    # 3 snapshot rows + 2 expert + 2 random rows of 4 envs, one group of 7 (max_envs 28)
    got, expert, rand = sac.score_with_references(env, actor, flat, key, 4, 6, 3, max_envs=28)
    assert got.shape == (3, 4) and expert.shape == (6,) and rand.shape == (6,)
    keys = jax.random.split(jax.random.fold_in(key, 0), 7)
    single = sac.make_evaluator(env, actor, 4, 3)
    for i in range(3):
        np.testing.assert_allclose(got[i], single(sac.params_from_numpy(snaps[i]), keys[i]),
                                   rtol=1e-5, atol=1e-5)
    last = sac.params_from_numpy(snaps[-1])
    want_expert = np.concatenate([single(last, keys[3]), single(last, keys[4])])[:6]
    np.testing.assert_allclose(expert, want_expert, rtol=1e-5, atol=1e-5)
    first = sac.params_from_numpy(snaps[0])
    for r, k in ((0, keys[5]), (1, keys[6])):
        np.testing.assert_allclose(rand[4 * r:4 * r + 4][: 6 - 4 * r],
                                   np.asarray(single(first, k, True))[: 6 - 4 * r], atol=1e-6)
    # by hand: reward = the first action component, uniform in [-1, 1], 3 steps
    k0, k1 = jax.random.split(keys[5])
    by_hand = sum(jax.random.uniform(jax.random.split(k)[1], (4, 2), jnp.float32, -1.0, 1.0)[:, 0]
                  for k in jax.random.split(k1, 3))
    np.testing.assert_allclose(rand[:4], by_hand, rtol=1e-5, atol=1e-6)
    assert not np.allclose(expert[:4], rand[:4])


def test_behaviour_save_round_trips_and_a_failed_save_keeps_the_earlier_artefact(tmp_path,
                                                                                  monkeypatch):
    # experiments.behaviour._save writes ENV_policies.npz through atomic_open at every snapshot:
    # load_behaviour reads back what was saved, and a save that fails leaves the earlier file
    from types import SimpleNamespace

    from experiments import behaviour
    from qgdp_jax.data.generated import load_behaviour
    cfg = SimpleNamespace(num_envs=4, warmup_steps=10, hidden=(8, 8))
    snaps = [{"w": np.full((2, 3), float(i), np.float32)} for i in range(2)]
    out = tmp_path / "new"  # a folder that does not exist yet
    behaviour._save(str(out), "toy", snaps, [100, 200], [1.5, 2.5], 0, cfg, {"ok": 1})
    assert sorted(os.listdir(out)) == ["toy_curve.json", "toy_policies.npz"]
    got = load_behaviour("toy", str(out))
    np.testing.assert_array_equal(got["actor"]["w"], np.stack([s["w"] for s in snaps]))
    assert list(got["snap_steps"]) == [100, 200] and got["expert_index"] == 1
    assert got["hidden"] == (8, 8) and got["num_envs"] == 4
    before = (out / "toy_policies.npz").read_bytes()

    def fail(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", fail)
    with pytest.raises(OSError):
        behaviour._save(str(out), "toy", snaps + snaps, [1, 2, 3, 4], [0.0] * 4, 0, cfg, {})
    assert (out / "toy_policies.npz").read_bytes() == before
    assert sorted(os.listdir(out)) == ["toy_curve.json", "toy_policies.npz"]


def test_scoring_group_is_the_fewest_equal_rollouts_within_max_envs():
    """ant's 88 snapshots + 7 expert + 7 random rows of 16 episodes (1,632 envs) at most 1,024
    envs a rollout: two rollouts of 51 rows (816 envs), not 64 + 38 padded to 64."""
    assert sac.scoring_rows(88, 16, 100) == 102
    assert sac.scoring_group(102, 16, 1024) == 51
    assert sac.scoring_group(102, 16, 1632) == 102      # one rollout
    assert sac.scoring_group(102, 16, 10 ** 6) == 102   # never more rows than there are
    assert sac.scoring_group(7, 4, 8) == 2              # 4 rollouts of 2 rows (8 envs)
    assert sac.scoring_group(7, 4, 3) == 1              # fewer envs than episodes: a row each
    for rows, eps, cap in ((102, 16, 1024), (75, 16, 700), (7, 4, 12), (1, 3, 3)):
        g = sac.scoring_group(rows, eps, cap)
        n = -(-rows // g)
        assert g * eps <= cap and n == -(-rows // (cap // eps))   # within the cap, fewest
