import contextlib
import os
import sys
import time

import jax
import numpy as np
import pytest

from qgdp_jax import QGDPConfig, make_dataset


@pytest.fixture(scope="session")
def small_cfg():
    return QGDPConfig(hidden_dim=32, batch_size=64, critic_steps=20, actor_steps=20,
                      steps_per_dispatch=10, num_quantiles=5)


@pytest.fixture(scope="session")
def tiny_dataset():
    rng = np.random.default_rng(0)
    n, s, a = 256, 3, 2
    obs = rng.normal(size=(n, s))
    act = rng.uniform(-1, 1, size=(n, a))
    return make_dataset(obs, act, act.sum(-1), obs + 0.1,
                        (rng.uniform(size=n) < 0.05).astype(float))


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


# QGDP_COMPILE_STATS=1 pytest ...: per test, its wall time and the number and seconds of XLA
# backend compiles in this process (subprocesses not counted), as each test ends and after the
# run. Compile counts do not depend on how loaded the machine is, so they measure a test-suite
# change.
_COMPILE_STATS = os.environ.get("QGDP_COMPILE_STATS") == "1"
_compiles = {"n": 0, "secs": 0.0}
_per_test = []

if _COMPILE_STATS:
    def _count_compile(name, dt, **kw):
        if name == "/jax/core/compile/backend_compile_duration":
            _compiles["n"] += 1
            _compiles["secs"] += dt

    jax.monitoring.register_event_duration_secs_listener(_count_compile)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    n0, s0, t0 = _compiles["n"], _compiles["secs"], time.perf_counter()
    yield
    if _COMPILE_STATS:
        _per_test.append((time.perf_counter() - t0, _compiles["n"] - n0,
                          _compiles["secs"] - s0, item.nodeid))
        sys.stderr.write("\n[compile stats] %.1f s wall %d compiles %.1f s  %s\n"
                         % (_per_test[-1][:3] + (item.nodeid,)))  # as it ends: a cut run keeps them


def pytest_terminal_summary(terminalreporter):
    if not _COMPILE_STATS:
        return
    w = terminalreporter.write_line
    w(f"compile stats: {sum(r[0] for r in _per_test):.1f} s in {len(_per_test)} tests, "
      f"{_compiles['n']} backend compiles, {_compiles['secs']:.1f} s compiling")
    for wall, n, secs, nodeid in sorted(_per_test, reverse=True):
        w(f"{wall:8.1f} s wall {n:5d} compiles {secs:7.1f} s  {nodeid}")
