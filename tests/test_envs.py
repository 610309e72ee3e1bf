import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from qgdp_jax import envs


def test_parse_task_and_errors():
    assert envs.parse_task("walker2d-medium-replay") == ("walker2d", "medium-replay")
    assert envs.parse_task("hopper-medium-expert-v2") == ("hopper", "medium-expert")
    assert envs.parse_task("halfcheetah-random") == ("halfcheetah", "random")
    for bad in ("humanoid-medium", "hopper-mediocre", "hopper", ""):
        with pytest.raises(envs.EnvError) as e:
            envs.parse_task(bad)
        assert "\n" not in str(e.value)
    with pytest.raises(envs.EnvError):
        envs.make_env("humanoid")
    with pytest.raises(envs.EnvError):
        envs.env_spec("pendulum")


def test_env_spec_cheap():
    assert envs.env_spec("hopper") == (11, 3)
    assert envs.env_spec("walker2d").action_dim == 6


def test_normalized_score_d4rl_constants():
    lo, hi = envs.reference_scores("hopper", "d4rl")
    assert envs.normalized_score("hopper", lo, "d4rl") == pytest.approx(0.0)
    assert envs.normalized_score("hopper", hi, "d4rl") == pytest.approx(100.0)
    out = envs.normalized_score("hopper", [lo, (lo + hi) / 2], "d4rl")
    np.testing.assert_allclose(out, [0.0, 50.0])
    with pytest.raises(envs.EnvError):
        envs.normalized_score("hopper", 1.0, "gym")


def test_normalized_score_mjx_reference():
    for name in ("hopper", "walker2d", "halfcheetah"):
        try:
            lo, hi = envs.reference_scores(name)
        except envs.EnvError:
            continue  # not measured yet: the error must be a clear EnvError
        assert hi > lo
        assert envs.normalized_score(name, hi) == pytest.approx(100.0)


class _FakeEnv:
    """Terminates (truly) when the step counter reaches `die_at`."""

    def __init__(self, die_at):
        self.die_at = die_at

    def reset(self, rng):
        return State(pipeline_state=None, obs=jnp.zeros(2), reward=jnp.zeros(()),
                     done=jnp.zeros(()), metrics={}, info={"t": jnp.zeros(())})

    def step(self, state, action):
        t = state.info["t"] + 1
        state.info["t"] = t
        return state.replace(reward=jnp.ones(()), done=(t >= self.die_at).astype(jnp.float32))


def _run(env, n):
    s = env.reset(jax.random.PRNGKey(0))
    out = []
    for _ in range(n):
        s = env.step(s, jnp.zeros(1))
        out.append((float(s.done), float(s.info["terminal"]), float(s.info["truncation"])))
    return out


def test_timelimit_truncation_not_terminal():
    out = _run(envs.TimeLimit(_FakeEnv(die_at=100), episode_length=4), 4)
    assert out[:3] == [(0.0, 0.0, 0.0)] * 3
    assert out[3] == (1.0, 0.0, 1.0)  # time-limit cut: done, not terminal


def test_timelimit_true_terminal_beats_timeout():
    out = _run(envs.TimeLimit(_FakeEnv(die_at=2), episode_length=5), 2)
    assert out[1] == (1.0, 1.0, 0.0)
    out = _run(envs.TimeLimit(_FakeEnv(die_at=3), episode_length=3), 3)
    assert out[2] == (1.0, 1.0, 0.0)  # terminal on the limit step counts as terminal


@pytest.mark.long
def test_mjx_halfcheetah_timeout_at_limit():
    """Real MJX env: a 30-step limit gives truncation (not terminal) at steps 30 and 60.

    Uses the dataset rollout function (jit of scan over vmapped TimeLimit(make_env) steps) with
    the same arguments as tests/test_datasets.py, so one compilation serves both files."""
    from qgdp_jax.data import behaviour_sac as sac
    from qgdp_jax.data import generated as datasets
    spec = envs.env_spec("halfcheetah")
    reset, chunk = datasets._rollout_fn("halfcheetah", 30, 2, (256, 256))
    state = reset(jax.random.PRNGKey(0))
    assert state.obs.shape == (2, spec.obs_dim)
    params = sac.Actor(spec.action_dim).init(jax.random.PRNGKey(0), jnp.zeros((1, spec.obs_dim)))
    state, tr = chunk(params, jnp.asarray(False), state, jax.random.PRNGKey(1))
    assert tr["observations"].shape == (datasets.CHUNK, 2, spec.obs_dim)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(tr["timeouts"])[:, 0]), [29])
    assert not np.asarray(tr["terminals"]).any()
    assert np.isfinite(np.asarray(tr["rewards"])).all()
    # the step counter restarted after the in-place reset
    np.testing.assert_array_equal(np.asarray(state.info["steps"]), [20, 20])


# ----------------------------------------------------------------------------- task registry

def test_get_task_parses_once_into_a_spec():
    from qgdp_jax.envs import ALL_TASKS, TaskSpec, get_task
    spec = get_task(" hopper-medium-replay-v2")
    assert isinstance(spec, TaskSpec) and str(spec) == spec.name == "hopper-medium-replay"
    assert (spec.env, spec.kind) == ("hopper", "medium-replay")
    assert (spec.obs_dim, spec.action_dim) == (11, 3)
    assert (spec.backend, spec.reference, spec.reward_convention) == ("brax", "mjx", "locomotion")
    assert (spec.expectile, spec.episode_length) == (0.7, 1000)
    assert get_task(spec) is spec and ALL_TASKS["hopper-medium-replay"] is spec
    gym = get_task(spec, "gym")
    assert (gym.name, gym.backend, gym.reference) == ("hopper-medium-replay", "gym", "d4rl")
    assert (get_task("ant-medium").obs_dim, get_task("ant-medium", "gym").obs_dim) == (27, 105)
    with pytest.raises(Exception):
        spec.obs_dim = 3  # frozen
    # generated datasets fold a task's index in TASKS into their seed: the order is fixed
    assert envs.TASKS.index("hopper-medium-replay") == 2
    assert envs.TASKS.index("walker2d-random") == 5
    assert list(ALL_TASKS)[:len(envs.TASKS)] == list(envs.TASKS)


def test_spec_scores_match_the_reference_table_and_errors_are_one_line():
    from qgdp_jax.envs import get_task
    spec = get_task("walker2d-medium")
    assert spec.reference_scores() == envs.reference_scores("walker2d", "mjx")
    assert spec.normalized_score(spec.reference_scores("d4rl")[1], "d4rl") == pytest.approx(100.0)
    assert get_task("walker2d-medium", "gym").normalized_score(1.629008) == pytest.approx(0.0)
    for call in (lambda: get_task("humanoid-medium"), lambda: get_task("hopper-medium", "pybullet"),
                 lambda: get_task("ant-medium").reference_scores(),
                 lambda: spec.reference_scores("gym")):
        with pytest.raises(envs.EnvError) as e:
            call()
        assert "\n" not in str(e.value)
    with pytest.raises(envs.EnvError, match="no MJX reference scores for 'ant'"):
        get_task("ant-expert").normalized_score(1.0)


def test_register_task_adds_a_task_and_its_backends(monkeypatch):
    from qgdp_jax.envs import TaskSpec, registry
    monkeypatch.setattr(registry, "ALL_TASKS", dict(registry.ALL_TASKS))
    monkeypatch.setattr(registry, "_BY_BACKEND", dict(registry._BY_BACKEND))
    maze = TaskSpec("pointmaze-umaze", "pointmaze-umaze", "umaze", 4, 2, backend="gym",
                    reward_convention="antmaze", expectile=0.9, reference="d4rl",
                    references=(("d4rl", 0.0, 1.0),))
    registry.register_task(maze)
    assert registry.get_task("pointmaze-umaze-v2") is maze  # its first backend is its default
    assert registry.get_task("pointmaze-umaze", "gym") is maze
    assert maze.normalized_score(0.5) == pytest.approx(50.0)
    with pytest.raises(envs.EnvError, match="no 'brax' backend"):
        registry.get_task("pointmaze-umaze", "brax")
    with pytest.raises(envs.EnvError):
        registry.register_task(TaskSpec("x-y", "x", "y", 1, 1, backend="pybullet"))


def test_antmaze_tasks_are_registered_with_their_own_settings():
    from qgdp_jax.envs import antmaze, get_task
    from qgdp_jax.evaluation import grid
    from qgdp_jax.runs import training
    for name, t in antmaze.TASKS.items():
        spec = get_task(name + "-v2")
        assert (spec.name, spec.backend, spec.obs_dim, spec.action_dim) == (name, "antmaze", 29, 8)
        assert (spec.reward_convention, spec.expectile) == ("antmaze", 0.9)
        assert spec.episode_length == t.episode_length == (700 if t.maze == "umaze" else 1000)
        assert spec.kind == name[len("antmaze-"):]
    spec = get_task("antmaze-umaze")
    # scored as 100 x success, on the task's own scale: no note, no D4RL fallback
    score, reference, note = grid.scorer(spec)
    assert (reference, note) == ("success", None)
    np.testing.assert_allclose(score(np.array([0.0, 1.0, 1.0, 0.0])), [0, 100, 100, 0])
    with pytest.raises(envs.EnvError, match="no MJX reference"):
        grid.scorer(spec, "mjx")
    # an evaluation episode is cut at the task's length when the profile's is longer
    paper, tiny = training.get_profile("paper"), training.get_profile("tiny")
    assert training.eval_steps(paper, spec) == 700
    assert training.eval_steps(paper, "antmaze-large-play") == 1000
    assert training.eval_steps(tiny, spec) == tiny.eval_steps == 20
    assert training.eval_steps(paper, "hopper-medium") == 1000
    # the selected pairs again on 100 fresh episodes (AntMaze), none for locomotion; tiny caps
    assert spec.final_episodes == training.final_episodes(paper, spec) == 100
    assert training.final_episodes(tiny, spec) == 3
    assert training.final_episodes(paper, "hopper-medium") == 0
    with pytest.raises(envs.EnvError, match="unknown task"):
        get_task("antmaze-huge")


def test_gym_dims_in_the_registry_are_the_port_s():
    """The registry states the Gymnasium-v5 port's dims without building it; they are the
    built envs' own (the brax dims are checked against brax's envs in test_env_spec_cheap's
    table and the rollout tests)."""
    from qgdp_jax.envs import get_task, gym_mjx
    for env in envs.ENVS:
        g = gym_mjx.make_gym_env(env)
        spec = get_task(f"{env}-medium", "gym")
        assert (spec.obs_dim, spec.action_dim) == (g.observation_size, g.action_size), env
