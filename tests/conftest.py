import contextlib

import jax
import numpy as np
import pytest

from qgdp_jax import QGDPConfig, make_dataset


@pytest.fixture
def small_cfg():
    return QGDPConfig(hidden_dim=32, batch_size=64, critic_steps=20, actor_steps=20,
                      steps_per_dispatch=10, num_quantiles=5)


@pytest.fixture
def tiny_dataset():
    rng = np.random.default_rng(0)
    n, s, a = 256, 3, 2
    obs = rng.normal(size=(n, s))
    act = rng.uniform(-1, 1, size=(n, a))
    return make_dataset(obs, act, act.sum(-1), obs + 0.1, (rng.uniform(size=n) < 0.05).astype(float))


@pytest.fixture
def backend_compiles():
    """``with backend_compiles() as secs:`` collects the seconds of each XLA backend compile run
    inside the block (a jax.monitoring listener), so a test can assert that none happened."""
    @contextlib.contextmanager
    def watch():
        secs = []

        def listen(name, dt, **kw):
            if name == "/jax/core/compile/backend_compile_duration":
                secs.append(dt)

        jax.monitoring.register_event_duration_secs_listener(listen)
        try:
            yield secs
        finally:
            jax.monitoring.unregister_event_duration_listener(listen)
    return watch
