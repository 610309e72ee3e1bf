"""Seeds folded into the networks' member axis (QGDPConfig.seed_batching="fold"): the same
training as separate one-seed runs, and one batched matmul per layer whatever the seed count."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qgdp_jax import make_agent, make_seeds_train, make_train
from qgdp_jax.networks import eps_members, mlp_members


@pytest.mark.parametrize("kw", [dict(critic_pass="packed"),
                                dict(critic_pass="split", mish_backward="recompute",
                                     variant="geq", num_quantiles=5)])
def test_folded_seeds_equal_separate_runs(small_cfg, tiny_dataset, kw):
    """Critic phase, labels and actor phase of 3 folded seeds = 3 one-seed make_train runs
    (GeQ draws its labels from each seed's keys); the state keeps vmap(init)'s layout."""
    cfg = small_cfg.replace(seed_batching="fold", **kw)
    keys = jax.random.split(jax.random.key(3), 3)
    _, seeds_train = make_seeds_train(cfg, 3, 2)
    batched, bm = jax.jit(seeds_train)(keys, tiny_dataset)
    agent, train = make_train(cfg, 3, 2)
    layout = jax.eval_shape(jax.vmap(agent.init), keys)
    assert jax.tree.structure(batched) == jax.tree.structure(layout)
    assert [x.shape for x in jax.tree.leaves(batched)] == [x.shape for x in jax.tree.leaves(layout)]
    single = jax.jit(train)
    for i in range(3):
        s, m = single(keys[i], tiny_dataset)
        for x, y in zip(jax.tree.leaves(s), jax.tree.leaves(jax.tree.map(lambda z: z[i], batched))):
            np.testing.assert_allclose(x, y, rtol=2e-5, atol=2e-6)
        for phase in ("critic", "actor"):
            for k, v in m[phase].items():
                np.testing.assert_allclose(v, bm[phase][k][i], rtol=2e-5, atol=1e-7, err_msg=k)
    assert bm["critic"]["q_loss"].shape == (3, 2) and bm["actor"]["diffusion_loss"].shape == (3, 2)
    # the seeds did train apart: different keys, different critics
    assert not np.allclose(batched.critic.params["Dense_0"]["kernel"][0],
                           batched.critic.params["Dense_0"]["kernel"][1])


def test_member_forward_passes_equal_the_flax_modules(small_cfg):
    """mlp_members / eps_members are MLP / EpsNet applied per member (the fold's building
    blocks), for 3 members with their own params and inputs."""
    agent = make_agent(small_cfg.replace(mish_backward="recompute"), 3, 2)
    nets, e, b = agent.networks, 3, 16
    k = jax.random.split(jax.random.key(0), 8)
    params = jax.vmap(agent.init)(jax.random.split(k[0], e))
    critic = jax.tree.map(lambda x: x[:, 0], params.critic.params)  # member 0 of each seed
    x = jax.random.normal(k[1], (e, b, 5))
    want = jax.vmap(lambda p, xx: nets.critic.apply({"params": p}, xx))(critic, x)
    np.testing.assert_allclose(mlp_members(critic, x, True), want, rtol=1e-6, atol=1e-6)
    eps_p = params.actor.params
    a_t = jax.random.normal(k[2], (e, b, 2))
    t = jax.random.randint(k[3], (e, b), 0, 5)
    label = jax.random.uniform(k[4], (e, b))
    is_null = jax.random.bernoulli(k[5], 0.3, (e, b))
    s = jax.random.normal(k[6], (e, b, 3))
    want = jax.vmap(lambda p, *xs: nets.eps.apply({"params": p}, *xs))(eps_p, a_t, t, label,
                                                                      is_null, s)
    got = eps_members(eps_p, a_t, t, label, is_null, s, embed_dim=small_cfg.embed_dim,
                      label_scale=small_cfg.label_scale, recompute_mish=True)
    assert bool(is_null.any()) and not bool(is_null.all())  # both branches of the null label
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def _dots(jitted, *args) -> list[str]:
    """The dot ops of the optimized HLO of one compiled program, as their batch-dims strings."""
    text = jitted.lower(*args).compile().as_text()
    return [re.search(r"lhs_batch_dims=\{([\d,]*)\}", line).group(1) if "lhs_batch_dims" in line
            else "" for line in text.splitlines() if re.search(r"\bdot\(", line)]


def test_folded_step_has_the_one_seed_dots_at_any_seed_count(small_cfg, tiny_dataset):
    """The compiled critic and actor scans of 3 and 5 folded seeds hold as many dots as one
    seed's, each batched over one axis (seeds x members), where the seed vmap's packed critic
    dots carry two batch axes (seed, member)."""
    cfg = small_cfg.replace(seed_batching="fold")
    agent = make_agent(cfg, 3, 2)
    one_c = _dots(jax.jit(agent.critic_scan, static_argnums=3), agent.init(jax.random.key(0)),
                  tiny_dataset, jax.random.key(1), 2)
    counts = jnp.zeros((tiny_dataset.observations.shape[0],), jnp.int32)
    one_a = _dots(jax.jit(agent.actor_scan, static_argnums=4), agent.init(jax.random.key(0)),
                  tiny_dataset, counts, jax.random.key(1), 2)
    assert len(one_c) > 0 and len(one_a) > 0
    for n in (3, 5):
        keys = jax.random.split(jax.random.key(0), n)
        state = jax.vmap(agent.init)(keys)
        c = _dots(jax.jit(agent.seeds.critic_scan, static_argnums=3), state, tiny_dataset, keys, 2)
        a = _dots(jax.jit(agent.seeds.actor_scan, static_argnums=4), state, tiny_dataset,
                  jnp.zeros((n,) + counts.shape, jnp.int32), keys, 2)
        assert len(c) == len(one_c) and len(a) == len(one_a), (n, len(c), len(a))
        assert set(c) <= {"0", ""} and set(a) <= {"0", ""}, (set(c), set(a))
    vm = small_cfg.replace(seed_batching="vmap")
    fns = jax.jit(jax.vmap(make_agent(vm, 3, 2).critic_scan, in_axes=(0, None, 0, None)),
                  static_argnums=3)
    assert "0,1" in _dots(fns, state, tiny_dataset, keys, 2)


def test_seed_batching_is_validated(small_cfg):
    with pytest.raises(ValueError, match="seed_batching"):
        small_cfg.replace(seed_batching="loop")
