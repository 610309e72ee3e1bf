"""Checkpoints written on another machine's devices restore here: a GPU run's checkpoint read
on a CPU (grid evaluation, a behaviour run resumed elsewhere). Stand-in: the state is saved
from the second of two forced host devices in a subprocess and restored in this one-device
process, where orbax, left to the saved sharding, refuses ("Topology mismatch")."""
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np

from qgdp_jax import QGDPConfig, make_agent
from qgdp_jax.data import behaviour_sac as sac
from qgdp_jax.runs import checkpoint

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _save_on_second_device(code: str, out: str) -> None:
    script = textwrap.dedent('''
        import os, sys
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax, jax.numpy as jnp
        out = sys.argv[1]
        dev = jax.devices()[1]
        ''') + textwrap.dedent(code)
    env = dict(os.environ, PYTHONPATH=os.path.join(ROOT, "src"), JAX_PLATFORMS="cpu")
    p = subprocess.run([sys.executable, "-c", script, out], env=env, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]


def _light_state(scale: float):
    """A SAC TrainState of small arrays (the light checkpoint's fields and the rest)."""
    f = lambda *shape: scale * jnp.arange(np.prod(shape), dtype=jnp.float32).reshape(shape)
    return sac.TrainState(actor={"w": f(3, 2)}, critic={"w": f(4)}, target={"w": f(4)},
                          log_alpha=f(), actor_opt={"m": f(3, 2)}, critic_opt={"m": f(4)},
                          alpha_opt={"m": f()}, env_state={"q": f(5)}, ep_return=f(5),
                          buffer={"obs": f(7, 2)}, key=jnp.zeros((2,), jnp.uint32),
                          env_steps=jnp.asarray(128, jnp.int32),
                          learn_from=jnp.asarray(0, jnp.int32))


def test_qgdp_checkpoint_from_another_device_restores_leaf_by_leaf(tmp_path):
    assert len(jax.devices()) == 1
    out = str(tmp_path / "ck")
    _save_on_second_device('''
        from qgdp_jax import QGDPConfig, make_agent
        from qgdp_jax.runs import checkpoint
        cfg = QGDPConfig(hidden_dim=8, num_quantiles=3)
        state = jax.device_put(make_agent(cfg, 1, 2).init(jax.random.key(5)), dev)
        checkpoint.save(out, 1, state, cfg, obs_dim=1, action_dim=2)
        ''', out)
    restored, cfg, _ = checkpoint.restore(out)
    want = make_agent(QGDPConfig(hidden_dim=8, num_quantiles=3), 1, 2).init(jax.random.key(5))
    for x, y in zip(jax.tree.leaves(restored), jax.tree.leaves(want)):
        assert x.devices() == {jax.devices()[0]}
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(x, y)


def test_behaviour_light_checkpoint_from_another_device_restores(tmp_path):
    out = str(tmp_path / "light")
    _save_on_second_device(f'''
        sys.path.insert(0, {os.path.join(ROOT, "tests")!r})
        from test_checkpoint_portability import _light_state
        from qgdp_jax.data import behaviour_sac as sac
        sac.save_train_state(out, jax.device_put(_light_state(2.0), dev), 128, with_buffer=False)
        ''', out)
    like = _light_state(0.0)
    ts = sac.restore_train_state(out, like, with_buffer=False, refill_steps=64)
    saved = _light_state(2.0)
    for name in sac._LIGHT:
        for x, y in zip(jax.tree.leaves(getattr(ts, name)), jax.tree.leaves(getattr(saved, name))):
            np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(ts.buffer["obs"], like.buffer["obs"])   # not in a light one
    assert int(ts.learn_from) == 128 + 64
