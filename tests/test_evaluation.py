"""Grid evaluation: validation, selection, masking against a Python loop (fake env, cheap), and
the MJX hopper grid in one call vs a per-pair loop, sharded over 2 forced host devices (the CLI
in a subprocess, started at fixture time so its compile overlaps this process's)."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from qgdp_jax import QGDPConfig, make_agent
from qgdp_jax import evaluation as ev
from qgdp_jax.envs import get_task

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = QGDPConfig(hidden_dim=16, num_layers=2)


# ----------------------------------------------------------------------------- grids

@pytest.mark.parametrize("qs,lams,msg", [
    ([], [1.0], "q grid is empty"),
    ([0.5], [], "guidance grid is empty"),
    ([0.5, float("nan")], [1.0], "non-finite"),
    ([0.5], [1.0, float("inf")], "non-finite"),
    ([0.5], [-0.3, 1.0], "guidance (lambda) values must be >= 0"),
    ([-1.0], [1.0], "q values must be >= 0"),
    ([0.5, 0.5], [1.0], "duplicate"),
    (["a"], [1.0], "must be numbers"),
])
def test_validate_grid_errors(qs, lams, msg):
    with pytest.raises(ev.EvaluationError) as e:
        ev.validate_grid(qs, lams)
    assert msg in str(e.value) and "\n" not in str(e.value)


def test_grid_pairs_q_major_and_paper_grids():
    qs, lams = ev.grid_pairs([0.5, 1.0, 2.0], [0.3, 1.0])
    np.testing.assert_allclose(qs, [0.5, 0.5, 1.0, 1.0, 2.0, 2.0])
    np.testing.assert_allclose(lams, [0.3, 1.0] * 3)
    qs, lams = ev.grid_pairs(ev.PAPER_Q, ev.PAPER_GUIDANCE)
    assert qs.shape == (70,)
    assert ev.subset_mask(qs, lams, ev.SMALL_Q, ev.SMALL_GUIDANCE).sum() == 14
    assert ev.parse_floats("0.5, 1,2", "q") == [0.5, 1.0, 2.0]
    with pytest.raises(ev.EvaluationError):
        ev.parse_floats(" , ", "q")
    with pytest.raises(ev.EvaluationError):
        ev.parse_floats("0.5,x", "q")


def test_selection_oracle_vs_held_out():
    sel = np.array([[10.0, 12.0], [50.0, 0.0], [30.0, 31.0]])   # means 11, 25, 30.5
    rep = np.array([[11.0, 11.0], [60.0, 60.0], [20.0, 22.0]])  # means 11, 60, 21
    assert ev.oracle_pair(sel) == 2
    h = ev.held_out_pair(sel, rep)
    assert h == {"index": 2, "select_mean": 30.5, "report_mean": 21.0, "report_std": 1.0}
    qs, lams = np.array([0.5, 1.0, 1.5]), np.array([1.0, 1.0, 0.3])
    r = ev.selection_report(qs, lams, sel, rep)
    assert r["oracle"]["q"] == 1.5 and r["oracle"]["mean"] == 30.5
    assert r["held_out"]["q"] == 1.5 and r["held_out"]["mean"] == 21.0
    assert r["oracle_on_report"]["q"] == 1.0 and r["oracle_on_report"]["mean"] == 60.0
    r = ev.selection_report(qs, lams, sel, rep, mask=np.array([True, True, False]))
    assert r["num_pairs"] == 2 and r["oracle"]["q"] == 1.0
    assert ev.selection_report(qs, lams, sel, rep, mask=np.zeros(3, bool)) is None
    with pytest.raises(ev.EvaluationError):
        ev.held_out_pair(sel, rep[:2])


def test_check_dims():
    ev.check_dims({"obs_dim": 11, "action_dim": 3}, "hopper", (11, 3))
    with pytest.raises(ev.EvaluationError) as e:
        ev.check_dims({"obs_dim": 17, "action_dim": 6}, "hopper", (11, 3))
    assert "do not match" in str(e.value) and "\n" not in str(e.value)


def test_seed_params_and_episode_keys():
    tree = {"w": jnp.arange(6.0).reshape(3, 2)}
    per = ev.seed_params(tree, 3)
    assert len(per) == 3 and per[1]["w"].tolist() == [2.0, 3.0]
    assert ev.seed_params(tree, None) == [tree]
    back = ev.stack_seed_params(per)  # the inverse: the seed axis restored
    assert back["w"].shape == (3, 2) and back["w"].tolist() == tree["w"].tolist()
    k = ev.episode_keys(jax.random.key(0), 4, 3)
    assert k.shape == (4, 3)
    data = jax.random.key_data(k)
    assert (data[0] == data[3]).all() and not (data[0, 0] == data[0, 1]).all()
    k = ev.selection_keys(0, 2, 3, 2)
    assert k.shape == (2, 5)
    assert len({tuple(x) for x in np.asarray(jax.random.key_data(k[0])).tolist()}) == 5
    with pytest.raises(ev.EvaluationError):
        ev.selection_keys(0, 2, 0)


# ----------------------------------------------------------------------------- fake env

class FakeEnv:
    """Action-dependent dynamics; dies at a per-episode step drawn at reset; after death its
    reward is NaN, so any unmasked accumulation shows."""

    obs_dim, action_dim = 3, 2

    def reset(self, rng):
        k1, k2 = jax.random.split(rng)
        return State(pipeline_state=None, obs=jax.random.uniform(k1, (3,)), reward=jnp.zeros(()),
                     done=jnp.zeros(()), metrics={},
                     info={"t": jnp.zeros(()), "die": jax.random.randint(k2, (), 3, 15) * 1.0})

    def step(self, state, action):
        t = state.info["t"] + 1
        obs = 0.9 * state.obs + jnp.array([action[0], action[1], action[0] * action[1]])
        reward = jnp.where(t > state.info["die"], jnp.nan, obs[0] + 1.0)
        info = {"t": t, "die": state.info["die"]}
        return state.replace(obs=obs, reward=reward, done=(t >= state.info["die"]) * 1.0,
                             info=info)


def python_loop(agent, env, params, qs, lams, keys, num_steps):
    """Reference: one env at a time, step by step, same key scheme as the evaluator."""
    sample = jax.jit(agent.sample)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    n_p, n_e = keys.shape
    ret, length = np.zeros((n_p, n_e)), np.zeros((n_p, n_e), int)
    for p in range(n_p):
        for e in range(n_e):
            k_reset, k_act = ev.env_keys(keys[p, e])
            s = reset(k_reset)
            alive = True
            for t in range(num_steps):
                a = sample(params, s.obs[None], qs[p], lams[p], jax.random.fold_in(k_act, t))[0]
                s = step(s, a)
                if alive:
                    ret[p, e] += float(s.reward)
                    length[p, e] += 1
                    alive = not bool(s.done)
    return ret, length


@pytest.fixture(scope="module")
def fake_setup():
    # the 2-device subprocess starts now, so its start-up overlaps the tests below
    code = _SHARDED_FAKE.format(tests=os.path.join(ROOT, "tests"))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_two_device_env(), cwd=ROOT)
    env = FakeEnv()
    agent = make_agent(TINY, env.obs_dim, env.action_dim)
    params = agent.init(jax.random.key(0)).actor.params
    qs, lams = ev.grid_pairs([0.5, 1.5], [0.3, 3.0])
    keys = ev.episode_keys(jax.random.key(7), len(qs), 3)
    evaluator = ev.make_grid_evaluator(agent, env, num_steps=12)
    yield env, agent, params, qs, lams, keys, proc, evaluator
    if proc.poll() is None:
        proc.kill()


def test_fake_env_grid_equals_python_loop(fake_setup):
    env, agent, params, qs, lams, keys, _, evaluator = fake_setup
    out = evaluator(params, qs, lams, keys)
    assert out.returns.shape == (4, 3) and out.lengths.shape == (4, 3)
    assert np.all(np.isfinite(out.returns))
    ref_ret, ref_len = python_loop(agent, env, params, qs, lams, keys, 12)
    np.testing.assert_array_equal(out.lengths, ref_len)
    np.testing.assert_allclose(out.returns, ref_ret, rtol=1e-5, atol=1e-5)
    assert out.lengths.min() < 12 and out.lengths.max() == 12  # some died, some were cut
    # q and lambda matter (pairs differ on the same episode keys)
    assert not np.allclose(out.returns[0], out.returns[3])


def test_raw_uint32_keys_and_bad_shapes(fake_setup):
    env, agent, params, qs, lams, keys, _, evaluator = fake_setup
    a = evaluator(params, qs, lams, keys)
    b = evaluator(params, qs, lams, jax.random.key_data(keys))
    np.testing.assert_array_equal(a.returns, b.returns)
    with pytest.raises(ev.EvaluationError):
        evaluator(params, qs[:2], lams, keys)
    with pytest.raises(ev.EvaluationError):
        evaluator(params, qs, -lams, keys)
    with pytest.raises(ev.EvaluationError):
        evaluator(params, qs, lams, keys[0])
    with pytest.raises(ev.EvaluationError):
        ev.make_grid_evaluator(agent, env, num_steps=0)


def test_the_same_agent_and_env_reuse_one_compiled_rollout(fake_setup, backend_compiles):
    """A second grid evaluation in a process (another seed run of a suite) gets the first's
    evaluator back and compiles nothing; other settings or another env get their own."""
    env, agent, params, qs, lams, keys, _, evaluator = fake_setup
    assert make_agent(TINY, env.obs_dim, env.action_dim) is agent
    # keyword dims and numpy-int dims (from array shapes) hit the same cache entry
    assert make_agent(TINY, obs_dim=np.int64(3), action_dim=2) is agent
    assert make_agent(cfg=TINY, obs_dim=3, action_dim=np.int32(2)) is agent
    with pytest.raises(TypeError):
        make_agent(TINY, 3.0, 2)   # a float size is refused, not rounded
    evaluator.compile(evaluator.prepare(params, qs, lams, keys))
    with backend_compiles() as compiles:
        again = ev.make_grid_evaluator(make_agent(TINY, 3, 2), env, num_steps=12)
        again.compile(again.prepare(params, qs, lams, keys))
    assert again is evaluator and compiles == []
    assert ev.make_grid_evaluator(agent, env, num_steps=11) is not evaluator
    assert ev.make_grid_evaluator(agent, FakeEnv(), num_steps=12) is not evaluator
    assert ev.make_grid_evaluator(agent, env, num_steps=12, stacked_params=True) is not evaluator


_SHARDED_FAKE = textwrap.dedent("""
    import json, sys, jax, numpy as np
    sys.path.insert(0, {tests!r})
    from test_evaluation import FakeEnv, TINY
    from qgdp_jax import make_agent, evaluation as ev
    assert len(jax.devices()) == 2, jax.devices()
    env = FakeEnv(); agent = make_agent(TINY, 3, 2)
    params = agent.init(jax.random.key(0)).actor.params
    qs, lams = ev.grid_pairs([0.5, 1.5, 2.0], [0.3])   # 3 pairs x 1 episode: padded to 4
    keys = ev.episode_keys(jax.random.key(7), 3, 1)
    evaluator = ev.make_grid_evaluator(agent, env, num_steps=12)
    assert evaluator.num_devices == 2
    args = evaluator.prepare(params, qs, lams, keys)
    assert args.keys.shape == (4,) and len(args.keys.sharding.device_set) == 2
    out = evaluator(params, qs, lams, keys)
    print(json.dumps({{"returns": out.returns.tolist(), "lengths": out.lengths.tolist()}}))
""")


def _two_device_env():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2")
    env["JAX_PLATFORMS"] = "cpu"
    return env


def test_fake_env_sharded_two_devices_with_padding(fake_setup):
    env, agent, params, _, _, _, proc, _ = fake_setup
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr[-3000:]
    got = json.loads(stdout.strip().splitlines()[-1])
    qs, lams = ev.grid_pairs([0.5, 1.5, 2.0], [0.3])
    keys = ev.episode_keys(jax.random.key(7), 3, 1)
    want_ret, want_len = python_loop(agent, env, params, qs, lams, keys, 12)
    np.testing.assert_array_equal(np.asarray(got["lengths"]), want_len)
    np.testing.assert_allclose(np.asarray(got["returns"]), want_ret, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------- MJX hopper

SEED = 3
GRID_Q, GRID_L = "0.5,1.5", "0.3,3"
STEPS, N_SEL, N_REP = 20, 2, 2


@pytest.fixture(scope="module")
def hopper(tmp_path_factory):
    """Tiny untrained agent on hopper, saved as a checkpoint; the CLI is started on it at once
    (2 forced host devices) and the in-process evaluator is compiled once for the same keys."""
    from qgdp_jax import envs
    from qgdp_jax.runs import checkpoint

    tmp = tmp_path_factory.mktemp("grid")
    agent = make_agent(TINY, 11, 3)
    state = agent.init(jax.random.key(0))
    ckpt_dir = str(tmp / "ckpt")
    checkpoint.save(ckpt_dir, 1, state, TINY, obs_dim=11, action_dim=3,
                    extra={"task": "hopper-medium"})
    out_dir = str(tmp / "out")
    cli = subprocess.Popen(
        [sys.executable, "-m", "experiments.grid_eval", "--checkpoint", ckpt_dir, "--q", GRID_Q,
         "--guidance", GRID_L, "--episodes", str(N_SEL), "--report-episodes", str(N_REP),
         "--steps", str(STEPS), "--seed", str(SEED), "--out", out_dir],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_two_device_env(),
        cwd=ROOT)

    env = envs.make_env("hopper")
    evaluator = ev.make_grid_evaluator(agent, env, STEPS)
    qs, lams = ev.grid_pairs([0.5, 1.5], [0.3, 3.0])
    base = jax.random.key(SEED)  # the CLI's key scheme: selection seeds, then fresh seeds
    ep = jnp.concatenate([jax.random.split(jax.random.fold_in(base, 0), N_SEL),
                          jax.random.split(jax.random.fold_in(base, 1), N_REP)])
    keys = jnp.broadcast_to(ep[None], (len(qs), N_SEL + N_REP))
    np.testing.assert_array_equal(jax.random.key_data(keys), jax.random.key_data(
        ev.selection_keys(SEED, len(qs), N_SEL, N_REP)))
    args = evaluator.prepare(state.actor.params, qs, lams, keys)
    exe = evaluator.compile(args)
    grid = evaluator.finish(exe(*args[:4]), args)
    yield dict(agent=agent, state=state, evaluator=evaluator, exe=exe, qs=qs, lams=lams,
               keys=keys, grid=grid, cli=cli, out_dir=out_dir, tmp=tmp, ckpt=ckpt_dir)
    if cli.poll() is None:
        cli.kill()


@pytest.mark.long
def test_hopper_grid_one_call_equals_per_pair_loop(hopper):
    """The 2 q x 2 lambda x (2 + 2) episodes x 20 steps grid in one call equals a Python loop over
    pairs, each pair's episodes run alone on the same keys (every row of the batch set to that
    pair, so no other pair shares the call; same compiled rollout, no second MJX compile)."""
    h = hopper
    grid, ev_ = h["grid"], h["evaluator"]
    assert grid.returns.shape == (4, N_SEL + N_REP)
    assert np.all(np.isfinite(grid.returns))
    assert np.all((grid.lengths >= 1) & (grid.lengths <= STEPS))
    for p in range(len(h["qs"])):
        qs = np.full_like(h["qs"], h["qs"][p])
        lams = np.full_like(h["lams"], h["lams"][p])
        args = ev_.prepare(h["state"].actor.params, qs, lams, h["keys"])
        alone = ev_.finish(h["exe"](*args[:4]), args)
        for row in range(len(qs)):
            np.testing.assert_array_equal(alone.lengths[row], grid.lengths[p])
            np.testing.assert_allclose(alone.returns[row], grid.returns[p], rtol=1e-5, atol=1e-4)


@pytest.mark.long
def test_hopper_cli_sharded_equals_in_process(hopper):
    h = hopper
    try:
        stdout, stderr = h["cli"].communicate(timeout=600)
    except subprocess.TimeoutExpired:
        h["cli"].kill()
        pytest.fail("grid_eval CLI timed out")
    assert h["cli"].returncode == 0, stderr[-3000:]
    with open(os.path.join(h["out_dir"], "grid.json")) as f:
        res = json.load(f)
    assert len(res["devices"]) == 2
    assert [p["q"] for p in res["pairs"]] == pytest.approx(h["qs"].tolist())
    got_sel = np.array([p["select"]["returns"][0] for p in res["pairs"]])
    got_rep = np.array([p["report"]["returns"][0] for p in res["pairs"]])
    got = np.concatenate([got_sel, got_rep], axis=1)
    np.testing.assert_allclose(got, h["grid"].returns, rtol=1e-5, atol=1e-4)
    got_len = np.concatenate([np.array([p["select"]["lengths"][0] for p in res["pairs"]]),
                              np.array([p["report"]["lengths"][0] for p in res["pairs"]])], 1)
    np.testing.assert_array_equal(got_len, h["grid"].lengths)
    sel = res["selection"]
    assert set(sel["full_grid"]) >= {"oracle", "held_out", "oracle_on_report"}
    assert sel["small_grid_table3"]["num_pairs"] == 2   # (0.5, 0.3), (1.5, 0.3) are in Table 3's
    assert res["compile_s"] > 0 and len(res["run_s"]) == 1
    for name in ("heatmap.png", "score_vs_q.png"):
        assert os.path.getsize(os.path.join(h["out_dir"], name)) > 1000
    assert "oracle" in stdout and "held-out" in stdout


def _cli(argv):
    from experiments import grid_eval
    return grid_eval.main(argv)


@pytest.mark.long
def test_cli_dim_mismatch_and_bad_grid(hopper, capsys, tmp_path):
    from qgdp_jax.runs import checkpoint
    agent = make_agent(TINY, 17, 6)  # walker2d-sized checkpoint labelled as a hopper task
    bad = str(tmp_path / "bad")
    checkpoint.save(bad, 1, agent.init(jax.random.key(0)), TINY, obs_dim=17, action_dim=6,
                    extra={"task": "hopper-medium"})
    cases = [
        (["--checkpoint", bad], "do not match"),
        (["--checkpoint", hopper["ckpt"], "--q", ""], "q grid is empty"),
        (["--checkpoint", hopper["ckpt"], "--q", "0.5,nan"], "non-finite"),
        (["--checkpoint", hopper["ckpt"], "--guidance=-1,1"], "must be >= 0"),
        (["--checkpoint", hopper["ckpt"], "--episodes", "0"], "--episodes"),
        (["--checkpoint", hopper["ckpt"], "--task", "humanoid-medium"], "unknown task"),
        (["--checkpoint", str(tmp_path / "nowhere")], "no checkpoint"),
        (["--checkpoint", hopper["ckpt"], "--episodes", "x"], "invalid int"),
    ]
    for argv, msg in cases:
        assert _cli(argv) == 2, argv
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1 and "Traceback" not in err, (argv, err)


# ----------------------------------------------------------------------------- resume

class _CountingEvaluator:
    """Wraps a GridEvaluator: counts the compiled rollout's calls; raises KeyboardInterrupt
    (a cut call) on call number ``interrupt_at``."""

    def __init__(self, inner, interrupt_at=None):
        self.inner, self.interrupt_at, self.calls, self.compiles = inner, interrupt_at, 0, 0
        self.num_devices = inner.num_devices

    def prepare(self, *a):
        return self.inner.prepare(*a)

    def finish(self, *a):
        return self.inner.finish(*a)

    def compile(self, args):
        self.compiles += 1
        exe = self.inner.compile(args)

        def run(*a):
            self.calls += 1
            if self.calls == self.interrupt_at:
                raise KeyboardInterrupt
            return exe(*a)
        return run


FAKE_TASK = dataclasses.replace(get_task("hopper-medium"), obs_dim=3, action_dim=2)


def _patched_grid_eval(monkeypatch, num_seeds):
    """A tiny agent, ``num_seeds`` actor-params trees, and evaluate_grid patched to roll out on
    FakeEnv (as FAKE_TASK: hopper-medium with FakeEnv's dims) through _CountingEvaluators,
    appended to the returned list ``made`` as they are made; setting ``cut["at"] = n`` makes
    the next ones raise KeyboardInterrupt at call n."""
    env = FakeEnv()
    agent = make_agent(TINY, env.obs_dim, env.action_dim)
    params = [agent.init(jax.random.key(k)).actor.params for k in range(num_seeds)]
    made, cut = [], {"at": None}

    def counting(agent_, env_, steps, mesh=None, stacked_params=False):
        made.append(_CountingEvaluator(ev.GridEvaluator(env_, steps, ev.policy_action(agent_),
                                                        mesh, stacked_params), cut["at"]))
        return made[-1]

    from qgdp_jax.evaluation import evaluator
    monkeypatch.setattr(evaluator, "make_eval_env", lambda name, steps, backend="brax": env)
    monkeypatch.setattr(evaluator, "make_grid_evaluator", counting)
    return agent, params, made, cut


def test_grid_eval_cut_mid_grid_redoes_only_unfinished_seeds(tmp_path, monkeypatch):
    """evaluate_grid over 2 seeds, cut during the second seed's rollout: the rerun rolls out
    only that seed and returns what an uncut evaluation returns; the partial files go once
    grid.json is written; a saved rollout of another setup (fewer steps) or a damaged one is
    not used."""
    from qgdp_jax.evaluation import grid as grid_eval

    agent, params, made, cut = _patched_grid_eval(monkeypatch, 2)
    kw = dict(q_axis=[0.5, 1.5], l_axis=[0.3, 3.0], episodes=2, steps=12, plots=False,
              seeds_per_rollout=1)  # one rollout per seed, so a cut can fall between seeds
    whole = grid_eval.evaluate_grid(agent, params, FAKE_TASK, out_dir=str(tmp_path / "a"),
                                    **kw)
    assert made[-1].calls == 2

    out = tmp_path / "b"
    cut["at"] = 2
    with pytest.raises(KeyboardInterrupt):
        grid_eval.evaluate_grid(agent, params, FAKE_TASK, out_dir=str(out), **kw)
    assert len(os.listdir(out / "partial")) == 1 and not (out / "grid.json").exists()
    cut["at"] = None
    resumed = grid_eval.evaluate_grid(agent, params, FAKE_TASK, out_dir=str(out), **kw)
    assert made[-1].calls == 1  # seed 0 came from the cut call's file
    assert [p["from_earlier_call"] for p in resumed["per_seed"]] == [True, False]
    assert resumed["pairs"] == whole["pairs"] and resumed["per_seed"][0]["full_grid"] == \
        whole["per_seed"][0]["full_grid"]
    assert (out / "grid.json").exists() and not (out / "partial").exists()

    # another setup does not match the saved seed; a damaged file is redone (grid.json, whose
    # seeds would be reused, removed so that the cut calls below roll out)
    (out / "grid.json").unlink()
    cut["at"] = 2
    with pytest.raises(KeyboardInterrupt):
        grid_eval.evaluate_grid(agent, params, FAKE_TASK, out_dir=str(out), **kw)
    cut["at"] = None
    grid_eval.evaluate_grid(agent, params, FAKE_TASK, out_dir=str(out),
                            **dict(kw, steps=10))
    assert made[-1].calls == 2
    cut["at"] = 2
    with pytest.raises(KeyboardInterrupt):
        grid_eval.evaluate_grid(agent, params, FAKE_TASK, out_dir=str(out), **kw)
    (out / "grid.json").unlink()
    saved, = (out / "partial").iterdir()
    saved.write_bytes(b"not an npz")
    cut["at"] = None
    again = grid_eval.evaluate_grid(agent, params, FAKE_TASK, out_dir=str(out), **kw)
    assert made[-1].calls == 2 and again["pairs"] == whole["pairs"]


def test_grid_eval_reuses_the_seeds_of_an_earlier_grid_json(tmp_path, monkeypatch):
    """A call cut after grid.json is written (in the plots, or train's summary) and rerun
    rolls nothing out: the same seeds come back from grid.json, with its timings; a grid.json
    of other params or another setup, or a damaged one, is not used."""
    import json

    from qgdp_jax.evaluation import grid as grid_eval

    agent, params, made, _ = _patched_grid_eval(monkeypatch, 2)
    kw = dict(q_axis=[0.5, 1.5], l_axis=[0.3, 3.0], episodes=2, report_episodes=1, steps=12,
              plots=False, out_dir=str(tmp_path))
    # (set once jax has started, so it is only recorded: grid.json names the XLA flags it ran with)
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true")
    first = grid_eval.evaluate_grid(agent, params, FAKE_TASK, **kw)
    assert made[-1].calls == 1 and len(first["rollout_fingerprints"]) == 2
    assert first["xla_flags"] == "--xla_gpu_deterministic_ops=true"
    with open(tmp_path / "grid.json") as f:
        on_disk = json.load(f)
    again = grid_eval.evaluate_grid(agent, params, FAKE_TASK, **kw)
    assert made[-1].compiles == 0 and made[-1].calls == 0
    assert [p["from_earlier_call"] for p in again["per_seed"]] == [True, True]
    def strip(g):  # all but the flags that say where each seed came from
        return {**g, "per_seed": [dict(p, from_earlier_call=None) for p in g["per_seed"]]}
    assert strip(again) == strip(on_disk)  # pairs, selections, timings as in the earlier file

    # seed 1 trained on: only it rolls out; another episode count matches no seed
    params2 = [params[0], jax.tree.map(lambda x: x + 1e-3, params[1])]
    mixed = grid_eval.evaluate_grid(agent, params2, FAKE_TASK, **kw)
    assert made[-1].calls == 1
    assert [p["from_earlier_call"] for p in mixed["per_seed"]] == [True, False]
    assert mixed["pairs"] != first["pairs"] and mixed["per_seed"][0]["full_grid"] == \
        first["per_seed"][0]["full_grid"]
    grid_eval.evaluate_grid(agent, params2, FAKE_TASK, **dict(kw, report_episodes=2))
    assert made[-1].calls == 1
    # a damaged grid.json (cut text; the right fingerprints over no pairs) is rolled out again
    for damaged in ('{"rollout_fingerprints": [', json.dumps(dict(on_disk, pairs=[{}]))):
        (tmp_path / "grid.json").write_text(damaged)
        redone = grid_eval.evaluate_grid(agent, params, FAKE_TASK, **kw)
        assert made[-1].calls == 1 and redone["pairs"] == first["pairs"]


def test_grid_eval_seeds_in_one_rollout_equal_seeds_one_by_one(tmp_path, monkeypatch):
    """3 seeds rolled out in one batch (the default), two then one, or one by one give the
    same per-seed returns; the number of rollouts and compiles follows seeds_per_rollout."""
    from qgdp_jax.evaluation import grid as grid_eval

    agent, params, made, _ = _patched_grid_eval(monkeypatch, 3)
    kw = dict(q_axis=[0.5, 1.5], l_axis=[0.3, 3.0], episodes=2, steps=12, plots=False)
    res = {}
    # (seeds per rollout, rollouts, compiles): 2 + 1 compiles for both batch sizes
    for chunk, calls, compiles in ((None, 1, 1), (2, 2, 2), (1, 3, 1)):
        res[chunk] = grid_eval.evaluate_grid(agent, params, FAKE_TASK,
                                             out_dir=str(tmp_path / str(chunk)),
                                             seeds_per_rollout=chunk, **kw)
        assert made[-1].calls == calls and len(res[chunk]["rollout_s"]) == calls
        assert made[-1].compiles == compiles
        assert len(res[chunk]["run_s"]) == 3
    # seeds differ from each other (so the comparison below can tell them apart) ...
    r1 = np.array([p["select"]["returns"] for p in res[1]["pairs"]])  # (P, seeds, E)
    assert np.abs(r1[:, 0] - r1[:, 1]).max() > 1e-3
    for chunk in (None, 2):  # ... and each seed's returns do not depend on its batch
        r = np.array([p["select"]["returns"] for p in res[chunk]["pairs"]])
        np.testing.assert_allclose(r, r1, rtol=1e-5, atol=1e-5)
    with pytest.raises(ev.EvaluationError, match="seeds_per_rollout"):
        grid_eval.evaluate_grid(agent, params, FAKE_TASK, out_dir=str(tmp_path / "x"),
                                seeds_per_rollout=0, **kw)


def test_with_finals_scores_the_chosen_pairs_again_on_fresh_episodes(tmp_path, monkeypatch):
    """The grid's oracle and held-out pairs rolled out again on 3 fresh episodes per seed: the
    same numbers as a 1 x 1 grid at that pair with the offset evaluation seed, one rollout per
    distinct pair (several distinct pairs: test_joint_eval), kept in grid.json by with_finals."""
    from qgdp_jax.evaluation import grid as grid_eval

    agent, params, made, _ = _patched_grid_eval(monkeypatch, 2)
    kw = dict(episodes=2, steps=12, plots=False)
    g = grid_eval.evaluate_grid(agent, params, FAKE_TASK, [0.5, 1.5], [0.3, 3.0],
                                out_dir=str(tmp_path / "grid"), **kw)
    sel = g["selection"]["full_grid"]
    before = len(made)
    member = grid_eval.GridMember("policy", agent, params, None, None, str(tmp_path / "grid"))
    g2, = grid_eval.with_finals([member], [g], FAKE_TASK, 3, steps=12, seed=0,
                                reference="auto")
    distinct = {(sel[n]["q"], sel[n]["guidance"]) for n in ("oracle", "held_out")}
    assert len(made) - before == len(distinct)
    with open(tmp_path / "grid" / "grid.json") as f:
        assert json.load(f)["final"] == g2["final"]
    for name in ("oracle", "held_out"):
        f = g2["final"][name]
        assert (f["q"], f["guidance"], f["episodes"]) == (sel[name]["q"], sel[name]["guidance"], 3)
        alone = grid_eval.evaluate_grid(agent, params, FAKE_TASK, [f["q"]], [f["guidance"]],
                                        episodes=3, report_episodes=0, steps=12, plots=False,
                                        seed=grid_eval.FRESH_SEED_OFFSET,
                                        out_dir=str(tmp_path / f"alone_{name}"))
        p = alone["pairs"][0]["select"]
        assert (f["mean"], f["std"]) == (p["mean"], p["std"])
        np.testing.assert_allclose(f["per_seed"], np.mean(p["scores"], axis=1))
        # fresh: not the grid's own episodes at that pair
        i = [(q["q"], q["guidance"]) for q in g["pairs"]].index((f["q"], f["guidance"]))
        assert np.asarray(g["pairs"][i]["select"]["returns"])[:, :2].tolist() != \
            np.asarray(p["returns"])[:, :2].tolist()
    assert grid_eval.with_finals([member], [g], FAKE_TASK, 0, steps=12, seed=0,
                                 reference="auto")[0] is g
