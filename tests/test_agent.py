"""Agent-level properties: purity, determinism, vmap over seeds, critic/quantile learning,
classifier-free guidance algebra and the sampler."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from qgdp_jax import QGDPConfig, make_agent, make_dataset, make_train, sample_batch
from qgdp_jax import sampler
from qgdp_jax import critic as iql
from qgdp_jax.agent import ActorBatch, members
from qgdp_jax.networks import QuantileMLP
from qgdp_jax.quantile import quantile_levels, quantile_regression_loss


def _leaves_equal(a, b):
    return all(bool(jnp.array_equal(x, y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_steps_are_pure_and_deterministic(small_cfg, tiny_dataset):
    agent = make_agent(small_cfg, 3, 2)
    state = agent.init(jax.random.key(0))
    snapshot = jax.tree.map(np.array, state)
    batch = sample_batch(jax.random.key(1), tiny_dataset, 64)
    s1, m1 = jax.jit(agent.critic_step)(state, batch, None)
    s2, m2 = jax.jit(agent.critic_step)(state, batch, None)
    assert _leaves_equal(s1, s2) and _leaves_equal(m1, m2)
    assert _leaves_equal(state, snapshot)  # input untouched
    assert not _leaves_equal(s1.critic.params, state.critic.params)  # it did update
    assert int(s1.critic.step) == 1
    counts = jnp.zeros((64,), jnp.int32)
    ab = ActorBatch(batch.observations, batch.actions, counts)
    a1, _ = jax.jit(agent.actor_step)(s1, ab, jax.random.key(2))
    a2, _ = jax.jit(agent.actor_step)(s1, ab, jax.random.key(2))
    assert _leaves_equal(a1, a2)
    assert _leaves_equal(a1.critic, s1.critic)  # actor step leaves the critic alone
    assert not _leaves_equal(a1.actor.params, s1.actor.params)


def test_target_network_moves_by_ema(small_cfg, tiny_dataset):
    agent = make_agent(small_cfg, 3, 2)
    state = agent.init(jax.random.key(0))
    batch = sample_batch(jax.random.key(1), tiny_dataset, 64)
    new, _ = agent.critic_step(state, batch)
    d = small_cfg.target_ema
    for t_old, t_new, q_new in zip(jax.tree.leaves(state.critic.target_q),
                                   jax.tree.leaves(new.critic.target_q),
                                   jax.tree.leaves(members(new.critic.params, slice(0, 2)))):
        np.testing.assert_allclose(t_new, (1 - d) * t_old + d * q_new, rtol=1e-5, atol=1e-7)


def test_vmap_over_seeds_equals_separate_runs(small_cfg, tiny_dataset):
    _, train = make_train(small_cfg, 3, 2)
    keys = jax.random.split(jax.random.key(3), 2)
    batched, bm = jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, tiny_dataset)
    single = jax.jit(train)
    for i in range(2):
        s, m = single(keys[i], tiny_dataset)
        for x, y in zip(jax.tree.leaves(s), jax.tree.leaves(jax.tree.map(lambda z: z[i], batched))):
            np.testing.assert_allclose(x, y, rtol=2e-5, atol=2e-6)
        np.testing.assert_allclose(m["critic"]["q_loss"], bm["critic"]["q_loss"][i], rtol=2e-5)
    # 20 steps in dispatches of 10 -> 2 metric rows per phase
    assert bm["critic"]["q_loss"].shape == (2, 2) and bm["actor"]["diffusion_loss"].shape == (2, 2)


def test_quantile_network_recovers_gaussian_quantiles():
    """Targets y ~ N(2 s, 1): the learned tau-quantiles at s must be 2 s + Phi^-1(tau)."""
    taus = jnp.asarray([0.1, 0.25, 0.5, 0.75, 0.9])
    z = np.array([-1.2816, -0.6745, 0.0, 0.6745, 1.2816])
    net = QuantileMLP(5, hidden_dim=64, num_layers=2)
    params = net.init(jax.random.key(0), jnp.zeros((1, 1)))
    tx = optax.adam(3e-3)
    opt = tx.init(params)

    def step(carry, key):
        params, opt = carry
        k1, k2 = jax.random.split(key)
        s = jax.random.uniform(k1, (512, 1), minval=-1, maxval=1)
        y = 2 * s[:, 0] + jax.random.normal(k2, (512,))
        loss, g = jax.value_and_grad(
            lambda p: quantile_regression_loss(net.apply(p, s), y, taus))(params)
        up, opt = tx.update(g, opt)
        return (optax.apply_updates(params, up), opt), loss

    (params, _), _ = jax.jit(lambda c, k: jax.lax.scan(step, c, k))(
        (params, opt), jax.random.split(jax.random.key(1), 3000))
    s = jnp.asarray([[-0.5], [0.0], [0.5]])
    got = np.asarray(net.apply(params, s))
    expected = 2 * np.asarray(s) + z[None]
    # Tolerance: 0.15 (the estimate from 1.5M samples through a small net; observed ~0.05)
    np.testing.assert_allclose(got, expected, atol=0.15)


def test_quantiles_never_cross():
    net = QuantileMLP(101, hidden_dim=32, num_layers=2)
    params = net.init(jax.random.key(0), jnp.zeros((1, 4)))
    # big random weights and inputs: ordering must hold by construction
    params = jax.tree.map(lambda p: p * 20.0, params)
    v = net.apply(params, jax.random.normal(jax.random.key(1), (1000, 4)) * 10)
    assert bool(jnp.all(jnp.diff(v, axis=-1) >= 0))


def test_critic_phase_learns_bandit_q_and_behaviour_quantiles():
    """One-step bandit: r = a_0, terminals = 1, a ~ U(-1, 1). Q(s, a) -> a_0 and the quantiles of
    Q under the behaviour policy -> 2 tau - 1."""
    rng = np.random.default_rng(0)
    n = 4096
    obs = np.zeros((n, 1))
    act = rng.uniform(-1, 1, size=(n, 1))
    ds = make_dataset(obs, act, act[:, 0], obs, np.ones(n))
    cfg = QGDPConfig(hidden_dim=64, num_layers=2, batch_size=256, num_quantiles=5,
                     learning_rate=1e-3, target_ema=0.05)
    agent = make_agent(cfg, 1, 1)
    state = agent.init(jax.random.key(0))
    state, m = jax.jit(lambda s, k: agent.critic_scan(s, ds, k, 2000))(state, jax.random.key(1))
    a = jnp.linspace(-0.9, 0.9, 7)[:, None]
    q = agent.q_value(state.critic.target_q, jnp.zeros((7, 1)), a)
    np.testing.assert_allclose(q, a[:, 0], atol=0.08)
    v = agent.quantiles(state.critic.params, jnp.zeros((1, 1)))[0]
    # inner quantiles 0.25, 0.5, 0.75 of U(-1, 1) are -0.5, 0, 0.5
    np.testing.assert_allclose(v[1:4], [-0.5, 0.0, 0.5], atol=0.1)
    counts = agent.label_counts(state, ds, chunk=1000)  # chunking with padding
    assert counts.shape == (n,)
    # the best actions exceed the 0.75 quantile (3 or more of the 5 levels)
    assert float(jnp.mean(counts[act[:, 0] > 0.8] >= 4)) > 0.9


def test_cfg_eps_limits():
    e_c = jnp.asarray([[1.0, 2.0]])
    e_n = jnp.asarray([[-1.0, 0.5]])
    np.testing.assert_allclose(sampler.cfg_eps(e_c, e_n, 0.0), e_n)
    np.testing.assert_allclose(sampler.cfg_eps(e_c, e_n, 1.0), e_c)
    np.testing.assert_allclose(sampler.cfg_eps(e_c, e_n, 3.0), e_n + 3 * (e_c - e_n))


def test_guided_eps_lambda_zero_and_one_match_the_network(small_cfg):
    agent = make_agent(small_cfg, 3, 2)
    p = agent.init(jax.random.key(0)).actor.params
    k = jax.random.split(jax.random.key(1), 2)
    a_t = jax.random.normal(k[0], (6, 2))
    s = jax.random.normal(k[1], (6, 3))
    t = jnp.full((6,), 3)
    fn = lambda *args: agent.eps(p, *args)
    cond = fn(a_t, t, jnp.full((6,), 0.7), jnp.zeros(6, bool), s)
    null = fn(a_t, t, jnp.full((6,), 0.7), jnp.ones(6, bool), s)
    np.testing.assert_allclose(sampler.guided_eps(fn, a_t, t, s, 0.7, 0.0), null, atol=1e-6)
    np.testing.assert_allclose(sampler.guided_eps(fn, a_t, t, s, 0.7, 1.0), cond, atol=1e-6)
    assert not np.allclose(cond, null)  # the null embedding does change the output


def test_eq15_literal_reverse_step():
    from qgdp_jax.diffusion import make_schedule
    sch = make_schedule(5)
    a = jnp.asarray([[0.3, -0.2]])
    eps = jnp.asarray([[0.5, 1.0]])
    noise = jnp.asarray([[1.0, -1.0]])
    i = 2
    beta, alpha, abar = (float(x[i]) for x in (sch.betas, sch.alphas, sch.alphas_cumprod))
    expected = (np.asarray(a) - beta / np.sqrt(1 - abar) * np.asarray(eps)) / np.sqrt(alpha) \
        + np.sqrt(beta) * np.asarray(noise)
    got = sampler.reverse_step(sch, a, i, eps, noise, clip_denoised=False, sample_variance="beta",
                               max_action=1.0)
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # without clipping in effect, the clipped-x0 posterior mean equals eq. 15's mean
    m1 = sampler.reverse_step(sch, a, i, eps * 0.1, noise * 0, clip_denoised=True,
                              sample_variance="beta", max_action=100.0)
    m2 = sampler.reverse_step(sch, a, i, eps * 0.1, noise * 0, clip_denoised=False,
                              sample_variance="beta", max_action=100.0)
    np.testing.assert_allclose(m1, m2, rtol=1e-5, atol=1e-6)


def test_reverse_chain_clip_every_step_clips_each_intermediate_action():
    """IDQL's published sampler: each a^{i-1} clipped, the chain recomputed step by step with
    the same keys; with an eps that pushes past the upper bound and back on the last step,
    clipping only the end gives another action."""
    from qgdp_jax.diffusion import make_schedule
    sch = make_schedule(3)
    eps_at = lambda a, t: jnp.where(jnp.reshape(t, (-1, 1)) > 0, -3.0, 3.0) * jnp.ones_like(a)
    key = jax.random.key(4)
    kw = dict(clip_denoised=False, sample_variance="beta", max_action=1.0)
    got = sampler.reverse_chain(eps_at, sch, key, 5, 2, clip_every_step=True, **kw)
    k_init, k_steps = jax.random.split(key)
    a = jax.random.normal(k_init, (5, 2))
    for i, k in enumerate(jax.random.split(k_steps, 3)):
        t = 2 - i
        a = sampler.reverse_step(sch, a, t, eps_at(a, t), jax.random.normal(k, a.shape), **kw)
        a = jnp.clip(a, -1.0, 1.0)
    np.testing.assert_allclose(got, a, rtol=1e-6)
    end_only = sampler.reverse_chain(eps_at, sch, key, 5, 2, **kw)
    assert not np.allclose(got, end_only, atol=1e-3)


def test_sample_actions_defaults_are_the_configs():
    """A direct library call samples as the agent does by default: eq. 15's variance beta_i."""
    from qgdp_jax.diffusion import make_schedule
    cfg = QGDPConfig()
    sch = make_schedule(cfg.diffusion_steps)
    eps_fn = lambda a, t, y, null, s: 0.3 * a + 0.1 * s[:, :2]
    s = jax.random.normal(jax.random.key(0), (16, 3))
    args = (eps_fn, sch, jax.random.key(1), s, 1.0, 1.0, 2)
    default = sampler.sample_actions(*args)
    explicit = sampler.sample_actions(*args, clip_denoised=cfg.clip_denoised,
                                      sample_variance=cfg.sample_variance,
                                      max_action=cfg.max_action)
    other = sampler.sample_actions(*args, sample_variance="posterior")
    np.testing.assert_array_equal(default, explicit)
    assert cfg.sample_variance == "beta" and not np.allclose(default, other)


def test_sampling_is_keyed_bounded_and_grid_vmappable(small_cfg):
    agent = make_agent(small_cfg.replace(max_action=0.5), 3, 2)
    p = agent.init(jax.random.key(0)).actor.params
    s = jax.random.normal(jax.random.key(1), (8, 3))
    f = jax.jit(agent.sample)
    a1 = f(p, s, 1.0, 1.0, jax.random.key(5))
    a2 = f(p, s, 1.0, 1.0, jax.random.key(5))
    a3 = f(p, s, 1.0, 1.0, jax.random.key(6))
    np.testing.assert_array_equal(a1, a2)
    assert not np.allclose(a1, a3)
    assert a1.shape == (8, 2) and float(jnp.abs(a1).max()) <= 0.5
    qs = jnp.asarray([0.5, 1.0, 1.5])
    lams = jnp.asarray([0.3, 1.0, 3.0])
    keys = jax.random.split(jax.random.key(7), 3)
    grid = jax.jit(jax.vmap(agent.sample, in_axes=(None, None, 0, 0, 0)))(p, s, qs, lams, keys)
    assert grid.shape == (3, 8, 2)
    for i in range(3):
        np.testing.assert_allclose(grid[i], f(p, s, qs[i], lams[i], keys[i]), atol=1e-5)


def test_packed_critic_step_equals_the_paper_losses_on_separate_networks(small_cfg, tiny_dataset):
    """The packed 7-member forward pass computes exactly eqs. 7, 9, 10 on the four networks."""
    agent = make_agent(small_cfg, 3, 2)
    state = agent.init(jax.random.key(0))
    # make the target differ from the online Q nets
    state = state.replace(critic=state.critic.replace(
        target_q=jax.tree.map(lambda x: x * 0.9, state.critic.target_q)))
    b = sample_batch(jax.random.key(1), tiny_dataset, 64)
    c = state.critic
    q_t = agent.q_value(c.target_q, b.observations, b.actions)
    q_on = jnp.stack([agent.q_value(members(c.params, slice(i, i + 1)), b.observations, b.actions)
                      for i in range(2)])
    v = agent.value(c.params, b.observations)
    v_next = agent.value(c.params, b.next_observations)
    target = b.rewards + small_cfg.discount * (1 - b.terminals) * v_next
    taus = jnp.asarray(quantile_levels(small_cfg.num_quantiles))
    expected = {
        "q_loss": float(iql.q_loss(q_on, target)),
        "v_loss": float(iql.value_loss(v, q_t, small_cfg.expectile)),
        "quantile_loss": float(quantile_regression_loss(agent.quantiles(c.params, b.observations),
                                                        q_t, taus)),
    }
    _, m = agent.critic_step(state, b)
    for k, val in expected.items():
        assert float(m[k]) == pytest.approx(val, rel=1e-4), k


def test_state_nets_ignore_the_action_slots(small_cfg, tiny_dataset):
    """V and the quantile net read s only: their first-layer action weights never change."""
    agent = make_agent(small_cfg, 3, 2)
    state = agent.init(jax.random.key(0))
    new, _ = jax.jit(lambda s, k: agent.critic_scan(s, tiny_dataset, k, 5))(
        state, jax.random.key(1))
    k0 = state.critic.params["Dense_0"]["kernel"]  # (members, obs + act, hidden)
    k1 = new.critic.params["Dense_0"]["kernel"]
    np.testing.assert_array_equal(k1[2:, 3:], k0[2:, 3:])  # V, quantile: action rows frozen
    assert not np.allclose(k1[2:, :3], k0[2:, :3])  # their state rows do learn
    assert not np.allclose(k1[:2, 3:], k0[:2, 3:])  # the Q nets use the action


def test_split_critic_pass_gives_the_packed_pass_updates(small_cfg, tiny_dataset):
    """critic_pass="split" (frozen members forward-only) trains the same critic as "packed"."""
    def run(critic_pass):
        agent = make_agent(small_cfg.replace(critic_pass=critic_pass), 3, 2)
        state = agent.init(jax.random.key(0))
        return jax.jit(lambda s, k: agent.critic_scan(s, tiny_dataset, k, 20))(
            state, jax.random.key(1))
    (a, ma), (b, mb) = run("packed"), run("split")
    assert int(b.critic.step) == 20
    for x, y in zip(jax.tree.leaves((a.critic, ma)), jax.tree.leaves((b.critic, mb))):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    assert not _leaves_equal(a.critic.params, make_agent(small_cfg, 3, 2).init(
        jax.random.key(0)).critic.params)  # the steps did move the params
    with pytest.raises(ValueError, match="critic_pass"):
        small_cfg.replace(critic_pass="fused")


def test_mish_recompute_has_mish_value_and_gradient():
    """The custom-VJP Mish (mish_backward="recompute") is Mish with Mish's derivative:
    at 0, mish(0) = 0 and mish'(0) = tanh(softplus(0)) = tanh(ln 2) = 0.6 exactly; elsewhere
    its gradient equals autodiff's, including far out in both tails."""
    from qgdp_jax.networks import mish, mish_recompute
    assert float(mish_recompute(jnp.float32(0.0))) == 0.0
    assert float(jax.grad(mish_recompute)(jnp.float32(0.0))) == pytest.approx(0.6, abs=1e-7)
    x = jnp.concatenate([jnp.linspace(-30.0, 30.0, 601), jnp.array([-80.0, 80.0])])
    np.testing.assert_array_equal(np.asarray(mish_recompute(x)), np.asarray(mish(x)))
    g_auto = jax.vmap(jax.grad(mish))(x)
    g_re = jax.vmap(jax.grad(mish_recompute))(x)
    assert np.all(np.isfinite(np.asarray(g_re)))
    np.testing.assert_allclose(np.asarray(g_re), np.asarray(g_auto), rtol=1e-5, atol=1e-6)
    assert float(g_re[-1]) == pytest.approx(1.0) and abs(float(g_re[0])) < 1e-6  # the tails


def test_recompute_mish_backward_gives_the_autodiff_updates(small_cfg, tiny_dataset):
    """mish_backward="recompute" trains the same critic and policy as "autodiff" (both
    critic passes), and a bad value is refused in one line."""
    def run(**kw):
        agent = make_agent(small_cfg.replace(**kw), 3, 2)
        state = agent.init(jax.random.key(0))
        state, _ = jax.jit(lambda s, k: agent.critic_scan(s, tiny_dataset, k, 20))(
            state, jax.random.key(1))
        counts = agent.label_counts(state, tiny_dataset)
        state, _ = jax.jit(lambda s, k: agent.actor_scan(s, tiny_dataset, counts, k, 20))(
            state, jax.random.key(2))
        return state
    ref = run()
    for kw in ({"mish_backward": "recompute"},
               {"mish_backward": "recompute", "critic_pass": "split"}):
        got = run(**kw)
        assert int(got.actor.step) == 20
        for x, y in zip(jax.tree.leaves(ref), jax.tree.leaves(got)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-4, atol=1e-6)
    assert not _leaves_equal(ref.actor.params, make_agent(small_cfg, 3, 2).init(
        jax.random.key(0)).actor.params)
    with pytest.raises(ValueError, match="mish_backward"):
        small_cfg.replace(mish_backward="checkpoint")
