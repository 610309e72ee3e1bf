import numpy as np
import pytest

from qgdp_jax.data import d4rl_io
from qgdp_jax.data import episode_returns


def _episodes(rng, lengths, ends, obs_dim=3, act_dim=2):
    """Episodes as (obs (T+1,S), act (T,A), rew (T,), term (T,), trunc (T,))."""
    eps = []
    for T, end in zip(lengths, ends):
        o = rng.normal(size=(T + 1, obs_dim)).astype(np.float32)
        a = rng.uniform(-1, 1, size=(T, act_dim)).astype(np.float32)
        r = rng.normal(size=T).astype(np.float32)
        te = np.zeros(T, bool)
        tr = np.zeros(T, bool)
        if end == "terminal":
            te[-1] = True
        elif end == "timeout":
            tr[-1] = True
        eps.append((o, a, r, te, tr))
    return eps


def _flat(eps):
    cat = lambda i: np.concatenate([e[i] for e in eps])
    return dict(observations=np.concatenate([e[0][:-1] for e in eps]), actions=cat(1),
                rewards=cat(2), next_observations=np.concatenate([e[0][1:] for e in eps]),
                terminals=cat(3), timeouts=cat(4))


def test_d4rl_hdf5_roundtrip_exact(tmp_path):
    eps = _episodes(np.random.default_rng(0), [5, 4, 3], ["terminal", "timeout", "none"])
    raw = _flat(eps)
    path = str(tmp_path / "hopper_medium-v2.hdf5")
    d4rl_io.write_d4rl_hdf5(path, raw)
    ds, ends = d4rl_io.load_d4rl(path, obs_dim=3, action_dim=2)
    assert ds.size == 12
    for k in ("observations", "actions", "rewards", "next_observations"):
        np.testing.assert_array_equal(np.asarray(getattr(ds, k)), raw[k])
    # the timeout (index 8) is not a terminal; only the true terminal (index 4) is
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(ds.terminals)), [4])
    np.testing.assert_array_equal(np.flatnonzero(ends), [4, 8, 11])
    np.testing.assert_allclose(episode_returns(np.asarray(ds.rewards), ends),
                               [e[2].sum() for e in eps], rtol=1e-6)


def test_d4rl_without_next_observations(tmp_path):
    eps = _episodes(np.random.default_rng(1), [3, 2, 2], ["timeout", "terminal", "timeout"])
    raw = _flat(eps)
    del raw["next_observations"]
    path = str(tmp_path / "x.hdf5")
    d4rl_io.write_d4rl_hdf5(path, raw)
    ds, ends = d4rl_io.load_d4rl(path)
    # timeout rows (2 and 6) have no stored successor and are dropped, as d4rl.qlearning_dataset
    keep = [0, 1, 3, 4, 5]
    np.testing.assert_array_equal(np.asarray(ds.observations), raw["observations"][keep])
    np.testing.assert_array_equal(np.asarray(ds.next_observations)[:2], raw["observations"][1:3])
    np.testing.assert_array_equal(np.asarray(ds.terminals), [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(ends, [False, True, False, True, True])


def test_d4rl_missing_file_message(tmp_path, monkeypatch):
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path))
    assert d4rl_io.d4rl_filename("hopper-medium-replay-v2") == "hopper_medium_replay-v2.hdf5"
    with pytest.raises(d4rl_io.DatasetNotFoundError) as e:
        d4rl_io.load_d4rl("hopper-medium-replay-v2")
    msg = str(e.value)
    assert "\n" not in msg and str(tmp_path / "hopper_medium_replay-v2.hdf5") in msg
    assert ("http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/"
            "hopper_medium_replay-v2.hdf5") in msg


def test_minari_roundtrip_exact(tmp_path, monkeypatch):
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    eps = _episodes(np.random.default_rng(2), [4, 3, 5], ["terminal", "timeout", "timeout"])
    buffers = [EpisodeBuffer(id=i, observations=o, actions=a, rewards=r, terminations=te,
                             truncations=tr, infos={})
               for i, (o, a, r, te, tr) in enumerate(eps)]
    minari.create_dataset_from_buffers(
        "qgdp/test/roundtrip-v0", buffers, algorithm_name="test",
        observation_space=gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
        action_space=gym.spaces.Box(-1, 1, (2,), np.float32))
    ds, ends = d4rl_io.load_minari("qgdp/test/roundtrip-v0", obs_dim=3, action_dim=2)
    raw = _flat(eps)
    for k in ("observations", "actions", "rewards", "next_observations"):
        np.testing.assert_array_equal(np.asarray(getattr(ds, k)), raw[k])
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(ds.terminals)), [3])
    np.testing.assert_array_equal(np.flatnonzero(ends), [3, 6, 11])


def test_minari_missing_message(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(d4rl_io.DatasetNotFoundError) as e:
        d4rl_io.load_minari("mujoco/hopper/medium-v0")
    msg = str(e.value)
    assert "\n" not in msg and "minari download mujoco/hopper/medium-v0" in msg
    assert str(tmp_path) in msg
