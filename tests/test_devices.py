"""Sharding a leading (seed) axis over devices: same results as one device. The forced host
device count must be set before jax starts, so the check runs in a subprocess."""

import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np

from qgdp_jax.util import devices

SCRIPT = r"""
import jax, jax.numpy as jnp, numpy as np
from qgdp_jax import QGDPConfig, make_agent, make_dataset
from qgdp_jax.util.devices import batch_mesh, pad_leading, replicate, shard_leading
assert len(jax.devices()) == 2, jax.devices()
rng = np.random.default_rng(0)
obs = rng.normal(size=(128, 3)); act = rng.uniform(-1, 1, (128, 2))
ds = make_dataset(obs, act, act.sum(-1), obs, np.zeros(128))
agent = make_agent(QGDPConfig(hidden_dim=16, batch_size=32, num_quantiles=3), 3, 2)
keys = jax.random.split(jax.random.key(0), 4)
run = jax.jit(jax.vmap(agent.critic_scan, in_axes=(0, None, 0, None)), static_argnums=3)
states = jax.vmap(agent.init)(keys)
ref, m_ref = run(states, ds, keys, 5)
mesh = batch_mesh()
sh_states, sh_keys = shard_leading((states, keys), mesh)
out, m = run(sh_states, replicate(ds, mesh), sh_keys, 5)
leaf = jax.tree.leaves(out.critic.params)[0]
assert len(leaf.sharding.device_set) == 2, leaf.sharding
for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(out)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
np.testing.assert_allclose(m_ref["q_loss"], m["q_loss"], rtol=1e-5)
try:
    shard_leading(jnp.zeros(3), mesh)
    raise SystemExit("no error for an indivisible axis")
except ValueError as e:
    assert "divisible" in str(e)
print("OK")
"""


def test_sharded_seeds_equal_single_device_run():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]


def test_pad_leading_repeats_the_last_row():
    x = jnp.arange(6.0).reshape(3, 2)
    p = devices.pad_leading({"x": x}, 5)["x"]
    np.testing.assert_array_equal(p, [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
    assert devices.padded_size(5, 2) == 6 and devices.padded_size(4, 2) == 4
