"""Baselines (qgdp_jax.agents): losses against hand-computed values, each method learning a
one-step task with a known best action, the shared-parts forms against their standalone forms on
a fixed qGDP state, and a checkpoint round trip with resume."""

import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qgdp_jax import QGDPConfig, agents, make_agent, make_dataset
from qgdp_jax.runs import checkpoint
from qgdp_jax.runs import training
from qgdp_jax.agents import bc, dql, idql, iql, shared, td3bc
from qgdp_jax.agents.common import gaussian_log_prob, knob_mask
from qgdp_jax.config import ConfigError
from qgdp_jax.data import sample_batch

LOG_2PI = math.log(2 * math.pi)


# ----------------------------------------------------------------------------- losses by hand

def test_bc_nll_hand_value():
    a = jnp.asarray([[0.1, -0.2], [0.0, 0.3]])
    mu = jnp.asarray([[0.0, 0.0], [0.1, 0.1]])
    apply_fn = lambda v, s: v["params"]  # the "network" returns its params as the mean
    loss, m = bc.nll_loss(mu, apply_fn, make_batch(a), 0.1)
    # per row: sum (a - mu)^2 / (2 * 0.01) - 2 log 0.1 ... as -log N: + 2 log 0.1 + log 2 pi
    sq = np.array([0.01 + 0.04, 0.01 + 0.04])
    expected = np.mean(sq / 0.02 + 2 * math.log(0.1) + LOG_2PI)
    assert float(loss) == pytest.approx(expected, rel=1e-5)
    assert float(m["mse"]) == pytest.approx(0.1 / 4, rel=1e-5)


def test_gaussian_log_prob_hand_value():
    got = gaussian_log_prob(jnp.asarray([[1.0]]), jnp.asarray([[0.0]]),
                            jnp.asarray([math.log(2.0)]))
    assert float(got[0]) == pytest.approx(-0.5 * 0.25 - math.log(2.0) - 0.5 * LOG_2PI, rel=1e-6)


def test_iql_awr_loss_weights_are_capped_and_detached():
    q = jnp.asarray([1.0, 0.0, 5.0])
    v = jnp.asarray([0.0, 0.0, 0.0])
    acts = jnp.asarray([[0.5], [0.0], [-0.5]])
    mean0 = jnp.zeros((3, 1))
    apply = lambda p, s: (p["params"], jnp.zeros((1,)))  # mean = params, log_std 0
    loss, m = iql.awr_loss(mean0, apply, jnp.zeros((3, 1)), acts, q, v, 3.0, 100.0)
    w = np.minimum(np.exp(3.0 * np.array([1.0, 0.0, 5.0])), 100.0)  # e^3, 1, 100 (capped)
    logp = -0.5 * np.array([0.25, 0.0, 0.25]) - 0.5 * LOG_2PI
    assert float(loss) == pytest.approx(-np.mean(w * logp), rel=1e-5)
    assert float(m["adv_weight"]) == pytest.approx(w.mean(), rel=1e-5)
    # the weights are constants: d loss / d q = 0
    g = jax.grad(lambda q_: iql.awr_loss(mean0, apply, jnp.zeros((3, 1)), acts, q_, v, 3.0,
                                         100.0)[0])(q)
    assert np.all(np.asarray(g) == 0)


def test_iql_value_and_q_losses_hand_values():
    v_apply = lambda p, s: jnp.full((s.shape[0], 1), p["params"])
    loss, _ = iql.value_loss(jnp.asarray(1.5), v_apply, jnp.zeros((3, 1)),
                             jnp.asarray([1.0, 2.0, 3.0]), 0.7)
    # Q - V = [-0.5, 0.5, 1.5]: weights 0.3, 0.7, 0.7
    assert float(loss) == pytest.approx(np.mean([0.3 * 0.25, 0.7 * 0.25, 0.7 * 2.25]), rel=1e-6)


def test_td3bc_actor_loss_hand_value_and_fixed_lambda():
    pi0 = jnp.asarray([[0.5, 0.0], [0.0, -1.0]])
    a = jnp.asarray([[0.0, 0.0], [0.0, 0.0]])
    actor_fn = lambda p, s: p
    q1 = lambda s, act: 2.0 * act.sum(-1)  # Q = [1, -2]
    loss, m = td3bc.actor_loss(pi0, actor_fn, q1, jnp.zeros((2, 1)), a, 2.5)
    lam = 2.5 / 1.5  # alpha / mean |Q|
    bc_mse = (0.25 + 1.0) / 4
    assert float(m["lambda"]) == pytest.approx(lam, rel=1e-6)
    assert float(loss) == pytest.approx(-lam * (-0.5) + bc_mse, rel=1e-6)
    # lambda is held fixed: the gradient is -lam dQ/dpi / B + 2 (pi - a) / (B A)
    g = jax.grad(lambda p: td3bc.actor_loss(p, actor_fn, q1, jnp.zeros((2, 1)), a, 2.5)[0])(pi0)
    np.testing.assert_allclose(g, -lam * 2.0 / 2 + 2 * (pi0 - a) / 4, rtol=1e-5)


def test_dql_actor_loss_hand_value():
    a0 = jnp.asarray([[0.5, 0.5], [1.0, -2.0]])
    bc_fn = lambda p, k, a, s: (jnp.asarray(0.25), {})
    sample_fn = lambda p, s, k: p
    q_fn = lambda s, act: jnp.stack([act.sum(-1), 3.0 * act.sum(-1)])  # Q1 = [1, -1], Q2 = 3 Q1
    key = jax.random.key(4)
    loss, m = dql.actor_loss(a0, bc_fn, sample_fn, q_fn, jnp.zeros((2, 1)), a0, key, 2.0)
    first = bool(jax.random.bernoulli(jax.random.split(key, 3)[2]))
    assert float(loss) == pytest.approx(0.25, abs=1e-6)  # mean Q_i = 0 on this batch
    a1 = jnp.asarray([[0.5, 0.5], [1.0, 1.0]])  # Q1 = [1, 2], Q2 = [3, 6]
    loss, m = dql.actor_loss(a1, bc_fn, sample_fn, q_fn, jnp.zeros((2, 1)), a1, key, 2.0)
    lq = -1.5 / 4.5 if first else -4.5 / 1.5
    assert float(m["q_loss"]) == pytest.approx(lq, rel=1e-6)
    assert float(loss) == pytest.approx(0.25 + 2.0 * lq, rel=1e-6)


def test_idql_select_best_uses_the_first_n_candidates():
    cands = jnp.arange(2 * 4 * 1, dtype=jnp.float32).reshape(2, 4, 1)
    q = jnp.asarray([[0.0, 3.0, 1.0, 9.0], [5.0, 0.0, 7.0, 1.0]])
    np.testing.assert_array_equal(idql.select_best(cands, q, 1)[:, 0], [0.0, 4.0])
    np.testing.assert_array_equal(idql.select_best(cands, q, 2)[:, 0], [1.0, 4.0])
    np.testing.assert_array_equal(idql.select_best(cands, q, 4.0)[:, 0], [3.0, 6.0])
    np.testing.assert_array_equal(knob_mask(4, 2.0), [True, True, False, False])


def test_ln_resnet_score_net_has_the_published_shape_and_dropout_only_in_training():
    """Parameter count by hand (A 2, S 3, hidden 8, 2 blocks, Fourier 6, cond 4); the label
    inputs are ignored; eval mode is deterministic, training mode drops units per key."""
    from qgdp_jax.networks import LNResNetEps
    net = LNResNetEps(2, hidden_dim=8, num_blocks=2, time_dim=6, cond_dim=4, dropout_rate=0.5)
    a, t, s = jnp.ones((5, 2)), jnp.arange(5) % 3, jnp.ones((5, 3))
    y, null = jnp.zeros((5,)), jnp.ones((5,), bool)
    params = net.init(jax.random.key(0), a, t, y, null, s)["params"]
    h, c, d = 8, 4, 6
    want = (d // 2 + (d * c + c) + (c * c + c) + ((2 + 3 + c) * h + h)
            + 2 * (2 * h + (h * 4 * h + 4 * h) + (4 * h * h + h)) + (h * 2 + 2))
    assert sum(x.size for x in jax.tree.leaves(params)) == want
    f = lambda *args, **kw: net.apply({"params": params}, *args, **kw)
    out = f(a, t, y, null, s)
    assert out.shape == (5, 2)
    np.testing.assert_array_equal(out, f(a, t, jnp.full((5,), 0.7), ~null, s))
    k1, k2 = jax.random.key(1), jax.random.key(2)
    d1 = f(a, t, y, null, s, training=True, rngs={"dropout": k1})
    np.testing.assert_array_equal(d1, f(a, t, y, null, s, training=True, rngs={"dropout": k1}))
    assert not np.allclose(d1, f(a, t, y, null, s, training=True, rngs={"dropout": k2}))
    assert not np.allclose(d1, out)


def test_idql_pub_keeps_an_ema_of_the_score_net_and_samples_from_it():
    """Two steps at actor_ema 0.5: ema = 0.5 p2 + 0.25 p1 + 0.25 p0, leaf by leaf; the
    policy's eps params are the EMA; plain idql's are the live params."""
    data = bandit(n=256)
    cfg = agents.make_config("idql_pub", profile="tiny", actor_ema=0.5)
    assert (cfg.score_net, cfg.batch_size) == ("ln_resnet", 64)
    assert agents.make_config("idql_pub").batch_size == 512
    assert agents.make_config("idql_pub", profile="paper").num_steps == 3_000_000
    agent = agents.make_baseline(cfg, 1, 2)
    st0 = agent.init(jax.random.key(0))
    batch = sample_batch(jax.random.key(1), data, 64)
    step = jax.jit(agent.train_step)
    st1, _ = step(st0, batch, jax.random.key(2))
    st2, _ = step(st1, batch, jax.random.key(3))
    want = jax.tree.map(lambda p0, p1, p2: 0.5 * p2 + 0.25 * p1 + 0.25 * p0,
                        st0.eps.params, st1.eps.params, st2.eps.params)
    for w, g in zip(jax.tree.leaves(want), jax.tree.leaves(st2.eps_ema)):
        np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-7)
    assert not np.allclose(jax.tree.leaves(st2.eps_ema)[0], jax.tree.leaves(st2.eps.params)[0])
    assert agent.policy_params(st2)["eps"] is st2.eps_ema
    plain = agents.make_baseline(agents.make_config("idql", profile="tiny"), 1, 2)
    ps = plain.init(jax.random.key(0))
    assert plain.policy_params(ps)["eps"] is ps.eps.params


# ----------------------------------------------------------------------------- configs

def test_configs_validate_in_one_line_and_round_trip():
    for algo in agents.CONFIGS:
        cfg = agents.make_config(algo, profile="tiny")
        assert agents.config_from_dict(algo, cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="batch_size"):
        agents.make_config("iql", batch_size=0)
    with pytest.raises(ConfigError, match="expectile"):
        agents.make_config("idql", expectile=1.0)
    for bad, msg in ((dict(score_net="unet"), "score_net must be one of mlp, ln_resnet"),
                     (dict(dropout_rate=1.0), "dropout_rate must be in"),
                     (dict(time_dim=7), "time_dim must be an even integer")):
        with pytest.raises(ConfigError, match=msg):
            agents.make_config("idql_pub", **bad)
    with pytest.raises(ConfigError, match="unknown dql config keys"):
        agents.make_config("dql", nonsense=1)
    with pytest.raises(ConfigError, match="unknown algorithm"):
        agents.make_config("sac")
    assert agents.make_config("dql", task="walker2d-medium").max_grad_norm == 1.0
    assert agents.make_config("dql", task="hopper-medium-replay").max_grad_norm == 4.0
    assert agents.make_config("dql", profile="paper").batch_size == 2560
    # DQL's paper profile takes qGDP's paper-profile Mish backward; IDQL's keep autodiff
    assert agents.make_config("dql", profile="paper").mish_backward == "recompute"
    for algo in ("dql", "idql", "idql_pub"):
        assert agents.make_config(algo).mish_backward == "autodiff"
    assert agents.make_config("idql", profile="paper").mish_backward == "autodiff"
    ant = agents.make_config("iql", task="antmaze-umaze")
    assert (ant.expectile, ant.beta) == (0.9, 10.0)
    # DQL's AntMaze eta and gradient-norm clip per task (umaze 0.5 / 2, large-play 4.5 / 10)
    for task, eta, clip in (("antmaze-umaze", 0.5, 2.0), ("antmaze-large-play-v0", 4.5, 10.0),
                            ("antmaze-medium-diverse", 3.0, 1.0)):
        c = agents.make_config("dql", task=task)
        assert (c.eta, c.max_grad_norm) == (eta, clip), task
    assert agents.make_config("dql", task="hopper-medium").eta == 1.0
    # DQL's max-Q backup on AntMaze but umaze, never on locomotion
    assert [agents.make_config("dql", task=t).max_q_backup
            for t in ("antmaze-umaze", "antmaze-umaze-diverse", "antmaze-large-diverse",
                      "hopper-medium")] == [False, True, True, False]
    for algo in ("dql", "idql", "idql_pub"):
        with pytest.raises(ConfigError, match="mish_backward must be one of autodiff"):
            agents.make_config(algo, mish_backward="checkpoint")


@pytest.mark.parametrize("algo", ["dql", "idql", "idql_pub"])
def test_recompute_mish_backward_gives_the_autodiff_updates_of_the_mish_baselines(algo):
    """DQL's and IDQL's mish_backward="recompute" (qGDP's custom-VJP Mish in their eps-nets
    and DQL's critics) trains the same networks as "autodiff": every leaf of the state after
    15 updates agrees to float rounding, and the updates did move the parameters."""
    data = bandit(n=256)

    def run(**kw):
        cfg = agents.make_config(algo, profile="tiny", num_steps=15, steps_per_dispatch=15,
                                 learning_rate=3e-3, **kw)
        agent = agents.make_baseline(cfg, 1, 2)
        return agent.init(jax.random.key(0)), jax.jit(agents.make_train(agent))(
            jax.random.key(0), data)[0]

    init, ref = run()
    _, got = run(mish_backward="recompute")
    params = {"dql": lambda s: s.actor.params, "idql": lambda s: s.eps.params,
              "idql_pub": lambda s: s.eps.params}[algo]
    moved = [float(np.abs(np.asarray(x) - np.asarray(y)).max())
             for x, y in zip(jax.tree.leaves(params(init)), jax.tree.leaves(params(ref)))]
    assert max(moved) > 1e-3
    for x, y in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------- learning

A_STAR = np.array([0.5, -0.5], np.float32)


def make_batch(actions, obs=None):
    n = actions.shape[0]
    obs = jnp.zeros((n, 1)) if obs is None else obs
    return make_dataset(obs, actions, jnp.zeros(n), obs, jnp.ones(n))


def bandit(seed=0, n=512, expert=False):
    """One-step task (every transition terminal): obs 1-d noise, reward -||a - a*||^2 with
    a* = (0.5, -0.5). expert: actions a* + N(0, 0.1^2), else uniform in [-1, 1]^2."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 1)).astype(np.float32)
    if expert:
        act = np.clip(A_STAR + 0.1 * rng.normal(size=(n, 2)), -1, 1)
    else:
        act = rng.uniform(-1, 1, size=(n, 2))
    rew = -np.sum(np.square(act - A_STAR), -1)
    return make_dataset(obs, act, rew, obs, np.ones(n))


LEARN = {
    "bc": dict(num_steps=300),
    "iql": dict(num_steps=400, beta=10.0),
    "td3bc": dict(num_steps=400),
    "dql": dict(num_steps=300, num_candidates=16),
    "idql": dict(num_steps=300, critic_hidden_dim=64, max_candidates=16),
    "idql_pub": dict(num_steps=300, critic_hidden_dim=64, max_candidates=16, num_blocks=2,
                     cond_dim=32, time_dim=16, actor_ema=0.05),
}


@pytest.mark.long
@pytest.mark.parametrize("algo", sorted(LEARN))
def test_each_method_learns_the_best_action(algo):
    data = bandit(expert=algo == "bc")
    over = dict(hidden_dim=64, batch_size=128, learning_rate=3e-3, **LEARN[algo])
    over["steps_per_dispatch"] = over["num_steps"]
    cfg = agents.make_config(algo, **over)
    agent = agents.make_baseline(cfg, 1, 2)
    state, metrics = jax.jit(agents.make_train(agent))(jax.random.key(0), data)
    assert all(np.all(np.isfinite(v)) for v in jax.tree.leaves(metrics))
    s = jnp.asarray(np.linspace(-1, 1, 32, dtype=np.float32)[:, None])
    knob = {"dql": 1e-3, "idql": 16.0, "idql_pub": 16.0}.get(algo, 0.0)  # DQL ~argmax; IDQL all
    acts = np.asarray(agent.sample(agent.policy_params(state), s, knob, 0.0, jax.random.key(1)))
    dist = np.linalg.norm(acts - A_STAR, axis=-1).mean()
    # cloning uniform actions gives their mean (0, 0), 0.71 from a*; TD3+BC's BC term keeps it
    # short of a* by design (at alpha 2.5 its optimum here is ~2/3 a*, 0.24 away)
    assert dist < 0.4, (algo, dist, acts[:3])


# ----------------------------------------------------------------------------- shared parts

@pytest.fixture(scope="module")
def qgdp_state():
    """A fixed qGDP state: 20 + 20 steps of a small agent on a one-step task."""
    cfg = QGDPConfig(hidden_dim=32, batch_size=64, critic_steps=20, actor_steps=20,
                     steps_per_dispatch=20, num_quantiles=5)
    from qgdp_jax import make_train
    agent, train = make_train(cfg, 1, 2)
    state, _ = jax.jit(train)(jax.random.key(0), bandit(n=256))
    return cfg, agent, state


def test_diffusion_bc_is_qgdps_chain_at_lambda_zero(qgdp_state):
    cfg, agent, state = qgdp_state
    pol = shared.make_policy("diffusion_bc", cfg, 1, 2)
    s = jnp.linspace(-1, 1, 8)[:, None]
    key = jax.random.key(3)
    got = pol.sample(shared.policy_params("diffusion_bc", state), s, 0.0, 0.0, key)
    want = agent.sample(state.actor.params, s, 1.3, 0.0, key)  # any q: lambda 0 ignores it
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert not np.allclose(want, agent.sample(state.actor.params, s, 1.3, 1.0, key), atol=1e-3)


def test_idql_on_qgdp_parts_is_argmax_of_qgdps_critic(qgdp_state):
    cfg, agent, state = qgdp_state
    pol = shared.make_policy("idql_qgdp", cfg, 1, 2, max_candidates=8)
    params = shared.policy_params("idql_qgdp", state)
    s = jnp.linspace(-1, 1, 4)[:, None]
    key = jax.random.key(5)
    # the standalone form: 8 draws of qGDP's lambda-0 chain per state, qGDP's min(Q1, Q2)
    rep = jnp.repeat(s, 8, axis=0)
    cands = np.asarray(agent.sample(state.actor.params, rep, 1.0, 0.0, key)).reshape(4, 8, 2)
    q = np.asarray(agent.q_value(state.critic.target_q, rep, cands.reshape(32, 2))).reshape(4, 8)
    for n in (1, 3, 8):
        best = cands[np.arange(4), np.argmax(q[:, :n], axis=1)]
        np.testing.assert_allclose(pol.sample(params, s, float(n), 0.0, key), best, atol=1e-5)


def test_iql_awr_reads_qgdps_frozen_critic(qgdp_state):
    qcfg, agent, state = qgdp_state
    cfg = agents.make_config("iql_awr", hidden_dim=32, batch_size=64, num_steps=5,
                             steps_per_dispatch=5, qgdp=qcfg.to_json())
    awr = agents.make_baseline(cfg, 1, 2)
    st = shared.with_critic(awr.init(jax.random.key(1)), state.critic)
    batch = sample_batch(jax.random.key(2), bandit(n=256), 64)
    q, v = awr.extra["frozen_q_v"](st.critic, batch.observations, batch.actions)
    np.testing.assert_array_equal(q, agent.q_value(state.critic.target_q, batch.observations,
                                                   batch.actions))
    np.testing.assert_array_equal(v, agent.value(state.critic.params, batch.observations))
    new, m = awr.train_step(st, batch)
    # IQL's actor loss on those Q and V, by its standalone function
    base = awr.extra["iql"]
    want, _ = iql.awr_loss(st.actor.params, base.extra["actor"].apply, batch.observations,
                           batch.actions, q, v, cfg.beta, cfg.max_weight)
    assert float(m["actor_loss"]) == pytest.approx(float(want), rel=1e-6)
    for x, y in zip(jax.tree.leaves(new.critic), jax.tree.leaves(state.critic)):
        np.testing.assert_array_equal(x, y)  # the critic is read, never updated
    assert not np.allclose(jax.tree.leaves(new.actor.params)[0],
                           jax.tree.leaves(st.actor.params)[0])


# ----------------------------------------------------------------------------- checkpoints

def test_baseline_checkpoint_round_trip_and_resume(tmp_path):
    cfg = agents.make_config("td3bc", hidden_dim=16, batch_size=32, num_steps=40,
                             steps_per_dispatch=10)
    data = bandit(n=128)
    kw = dict(num_seeds=2, seed=7, checkpoint_every=2, progress=False)
    full, part = str(tmp_path / "full"), str(tmp_path / "part")
    rf = training.train_baseline_seeds(cfg, data, checkpoint_dir=full,
                                       metrics_path=str(tmp_path / "full.jsonl"), **kw)
    training.train_baseline_seeds(cfg, data, checkpoint_dir=part,
                                  metrics_path=str(tmp_path / "part.jsonl"), stop_after=3, **kw)
    assert checkpoint.latest_step(part) == 2
    rp = training.train_baseline_seeds(cfg, data, checkpoint_dir=part,
                                       metrics_path=str(tmp_path / "part.jsonl"), **kw)
    assert rp.resumed_from == 2
    assert [r["per_seed"] for r in rf.metrics_rows] == [r["per_seed"] for r in rp.metrics_rows]
    restored, rcfg, meta = checkpoint.restore(part)
    assert rcfg == cfg and meta["algo"] == "td3bc" and meta["num_seeds"] == 2
    assert type(restored) is td3bc.TD3BCState
    for x, y, z in zip(jax.tree.leaves(restored), jax.tree.leaves(rf.state),
                       jax.tree.leaves(rp.state)):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(y, z)
    # the driver's schedule is make_train's
    keys = jax.random.split(jax.random.key(7), 2)
    st, _ = jax.jit(jax.vmap(agents.make_train(agents.make_baseline(cfg, 1, 2)),
                             in_axes=(0, None)))(keys, data)
    for x, y in zip(jax.tree.leaves(st), jax.tree.leaves(rf.state)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    # another algorithm's checkpoint is refused
    with pytest.raises(training.TrainingError, match="td3bc"):
        training.check_resumable(part, agents.make_config("bc"), 2, 7)


@pytest.mark.long
def test_idql_pub_checkpoint_restores_leaf_by_leaf_ema_included(tmp_path):
    cfg = agents.make_config("idql_pub", profile="tiny", num_steps=20, steps_per_dispatch=10)
    r = training.train_baseline_seeds(cfg, bandit(n=128), num_seeds=2, seed=3,
                                      checkpoint_dir=str(tmp_path / "ck"), checkpoint_every=1,
                                      metrics_path=str(tmp_path / "m.jsonl"), progress=False)
    restored, rcfg, meta = checkpoint.restore(str(tmp_path / "ck"))
    assert rcfg == cfg and meta["algo"] == "idql_pub" and type(restored) is idql.IDQLState
    for x, y in zip(jax.tree.leaves(restored), jax.tree.leaves(r.state)):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(jax.tree.leaves(restored.eps_ema)[0],
                           jax.tree.leaves(restored.eps.params)[0])


def test_qgdp_checkpoint_meta_has_no_algo_key(tmp_path):
    cfg = QGDPConfig(hidden_dim=8, num_quantiles=3)
    state = make_agent(cfg, 1, 2).init(jax.random.key(0))
    checkpoint.save(str(tmp_path), 1, state, cfg, obs_dim=1, action_dim=2)
    meta = checkpoint.read_meta(str(tmp_path))
    assert "algo" not in meta
    restored, rcfg, _ = checkpoint.restore(str(tmp_path))
    assert rcfg == cfg and type(restored).__name__ == "AgentState"


# ----------------------------------------------------------------------------- CLI

@pytest.mark.parametrize("argv, needle", [
    (["--algo", "sac"], "--algo"),
    (["--algo", "iql", "--shared", "diffusion_bc"], "--shared"),
    (["--shared", "diffusion_bc,bogus"], "--shared"),
    (["--algo", "iql", "--override", "beta=-1"], "beta"),
    (["--algo", "iql", "--override", "algo=bc"], "algo"),
    (["--shared", "iql_awr", "--no-eval"], "--no-eval"),
    (["--defer-eval"], "--defer-eval"),
    (["--algo", "iql", "--defer-eval", "--no-eval"], "--defer-eval"),
    (["--algo", "iql", "--joint-with", "x"], "--joint-with"),
    (["--joint-with", "no/such/run"], "--joint-with"),
])
def test_train_cli_rejects_bad_algo_input(argv, needle, capsys, tmp_path):
    from experiments import train as train_cli
    rc = train_cli.main(["--task", "hopper-medium", "--profile", "tiny", "--no-progress",
                         "--run-dir", str(tmp_path / "r")] + argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and needle in err and len(err.splitlines()) == 1
    assert not os.path.exists(tmp_path / "r" / "config.json")


def test_suite_rejects_an_unknown_algo(capsys):
    from experiments import suite
    assert suite.main(["run", "--tasks", "hopper-medium", "--algos", "qgdp,sac"]) == 2
    assert "--algos" in capsys.readouterr().err


def test_methods_table_pools_seeds_and_names_the_settings(tmp_path):
    import json

    from qgdp_jax.runs import report

    def grid(oracles, helds, pairs):
        return {"selection": {"full_grid": {"num_pairs": pairs}},
                "per_seed": [{"full_grid": {"oracle": {"mean": o}, "held_out": {"mean": h}}}
                             for o, h in zip(oracles, helds)]}
    data = {"dataset_recipe": {"recipe": "v2", "seed": 0}, "dataset_sha256": "6296462a" + "0" * 56}
    qgdp = {"task": "hopper-medium", "variant": "q", "profile": "paper", **data,
            "grid": grid([50.0, 60.0], [40.0, 50.0], 70),
            "shared": {"idql_qgdp": {"grid": grid([30.0, 34.0], [28.0, 30.0], 3)}}}
    iql = {"task": "hopper-medium", "algo": "iql", "variant": "iql", "profile": "paper", **data,
           "grid": grid([45.0], [44.0], 1), "dispatch_seconds": {"train": 300.4},
           "device_kind": "1x H100"}
    for name, s in (("a", qgdp), ("b", iql)):
        os.makedirs(tmp_path / name)
        json.dump(s, open(tmp_path / name / "summary.json", "w"))
    rows = report.method_rows(str(tmp_path))
    paper = {"columns": ["DQL", "IDQL", "qGDP-Q", "qGDP-GeQ"], "hopper-medium-v2": [90.5, 63.1,
                                                                                    98.6, 97.2]}
    table = report.methods_table(rows, paper).splitlines()
    assert ("| hopper-medium | qgdp-q | 70 | 2 | 55.0 ± 5.0 | 45.0 ± 5.0 | – | – | "
            "`6296462a` | 98.6 |") in table
    # the paper has no per-task column for IQL or the shared-parts forms (which read qGDP's data)
    assert ("| hopper-medium | idql_qgdp | 3 | 2 | 32.0 ± 2.0 | 29.0 ± 1.0 | – | – | "
            "`6296462a` | – |") in table
    assert ("| hopper-medium | iql | 1 | 1 | 45.0 | 44.0 | 300 | 1x H100 | `6296462a` | "
            "– |") in table
    # qGDP-Q against each: held-out gap 45 - 44 = +1.0 inside the spread 5.0 + 0.0; against
    # idql_qgdp +16.0 outside 5.0 + 1.0
    v = report.verdicts_table(rows).splitlines()
    assert ("| hopper-medium | qgdp-q (2 vs 1) | iql | +10.0 (5.0) | +1.0 (5.0) | "
            "within the spread |") in v
    assert ("| hopper-medium | qgdp-q (2 vs 2) | idql_qgdp | +23.0 (7.0) | +16.0 (6.0) | "
            "ahead |") in v
    assert len(v) == 4
    assert report.verdict((-3.0, 2.0)) == "behind" and report.verdict(None) == "–"
    d = report.plot_methods(rows, str(tmp_path / "m.png"))
    assert (tmp_path / "m.png").read_bytes()[:4] == b"\x89PNG"
    assert d["tasks"] == ["hopper-medium"] and d["methods"] == ["qgdp-q", "idql_qgdp", "iql"]
    np.testing.assert_allclose(d["mean"], [[55.0, 32.0, 45.0]])
    np.testing.assert_allclose(d["std"], [[5.0, 2.0, 0.0]])
    np.testing.assert_allclose(d["held_out"], [[45.0, 29.0, 44.0]])
    # a baseline trained on data of another recipe (v1) is not compared with qGDP on v2
    bc = dict(iql, algo="bc", dataset_recipe={"recipe": "v1", "seed": 0})
    os.makedirs(tmp_path / "c")
    json.dump(bc, open(tmp_path / "c" / "summary.json", "w"))
    rows = report.method_rows(str(tmp_path))
    for table_of in (report.methods_table, report.verdicts_table):
        with pytest.raises(ValueError, match="hopper-medium trained on datasets of different"):
            table_of(rows)


def test_suite_hands_shared_parts_to_the_first_variants_runs_only(tmp_path, monkeypatch):
    """suite run --variants q,geq --shared ...: the shared-parts baselines come from the qGDP-Q
    run alone (one set per task); the GeQ run and the baselines get no --shared."""
    from experiments import suite
    seen = {}
    monkeypatch.setattr(suite, "run", lambda a: seen.setdefault("a", a) and 0)
    suite.main(["run", "--tasks", "hopper-medium", "--variants", "q,geq", "--algos",
                "qgdp,iql", "--shared", "diffusion_bc,iql_awr", "--seeds", "2",
                "--profile", "tiny", "--root", str(tmp_path / "root")])
    shared = {os.path.basename(os.path.dirname(r.run_dir)):
              r.argv[r.argv.index("--shared") + 1] if "--shared" in r.argv else None
              for r in suite._plan(seen["a"])}
    assert shared == {"q": "diffusion_bc,iql_awr", "geq": None, "iql": None}


def test_dql_max_q_backup_takes_each_critics_max_over_its_states_samples():
    """DQL's max-Q backup: V(s') = min_i max_k Q_target_i(s', a'_k), a'_k the EMA actor's k
    samples for that state (computed here state by state); with one sample it is the plain
    backup min_i Q_target_i(s', a') exactly."""
    s_next = jnp.asarray(np.random.default_rng(0).normal(size=(4, 3)), jnp.float32)
    key = jax.random.key(7)

    def make(**kw):
        agent = agents.make_baseline(agents.make_config("dql", profile="tiny", **kw), 3, 2)
        st = agent.init(jax.random.key(0))
        return agent.extra, st.ema_actor, st.target_critic

    ex, ema_p, tgt = make(max_q_backup=True, backup_samples=5)
    got = np.asarray(ex["next_value"](ema_p, tgt, s_next, key))
    rep = jnp.repeat(s_next, 5, axis=0)
    acts = ex["sample_fn"](ema_p, rep, key)
    for j in range(4):
        q = ex["q_all"](tgt, rep[5 * j:5 * j + 5], acts[5 * j:5 * j + 5])  # (2, 5)
        assert got[j] == pytest.approx(float(q.max(-1).min()), rel=1e-6)
        assert got[j] >= float(q.mean(-1).min())
    one = make(max_q_backup=True, backup_samples=1)
    plain = make()
    np.testing.assert_array_equal(np.asarray(one[0]["next_value"](one[1], one[2], s_next, key)),
                                  np.asarray(plain[0]["next_value"](plain[1], plain[2], s_next,
                                                                    key)))
    with pytest.raises(ConfigError, match="backup_samples"):
        agents.make_config("dql", backup_samples=0)
