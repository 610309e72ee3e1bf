"""Joint evaluation: several policies' grids in one rollout (``JointEvaluator``,
``evaluate_grids``) give what each policy's own rollout gives, on the fake env of
test_evaluation, one device and two forced host devices (with padding)."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from qgdp_jax import QGDPConfig, make_agent
from qgdp_jax import evaluation as ev
from qgdp_jax.evaluation import evaluator
from qgdp_jax.evaluation import grid as grid_eval

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_evaluation import (FAKE_TASK, ROOT, TINY, FakeEnv, _patched_grid_eval,  # noqa: E402
                             _two_device_env)

OTHER = QGDPConfig(hidden_dim=8, num_layers=2)   # a second policy of other shapes


def _two_policies(n1=2, n2=3):
    """Two agents of different widths, n1 and n2 seeds, their grids (4 and 2 pairs) and the
    selection keys evaluate_grid gives them (seed 0, 2 + 1 episodes)."""
    a1, a2 = make_agent(TINY, 3, 2), make_agent(OTHER, 3, 2)
    p1 = [a1.init(jax.random.key(k)).actor.params for k in range(n1)]
    p2 = [a2.init(jax.random.key(10 + k)).actor.params for k in range(n2)]
    g1, g2 = ev.grid_pairs([0.5, 1.5], [0.3, 3.0]), ev.grid_pairs([1.0], [0.0, 1.0])
    keys = [ev.selection_keys(0, len(g[0]), 2, 1) for g in (g1, g2)]
    return (a1, a2), (p1, p2), (g1, g2), keys


def test_joint_rollout_equals_each_policy_alone():
    """Two policies (other widths, 2 and 3 seeds, 4 and 2 pairs) in one batch: each gets the
    returns and lengths its own stacked GridEvaluator gives, seed by seed."""
    env = FakeEnv()
    agents, params, grids, keys = _two_policies()
    joint = ev.make_joint_evaluator(agents, env, 12)
    assert ev.make_joint_evaluator(agents, env, 12) is joint   # cached
    stacked = [ev.stack_seed_params(p) for p in params]
    got = joint(stacked, [g[0] for g in grids], [g[1] for g in grids], keys)
    for a, p, (qs, lams), k, r in zip(agents, stacked, grids, keys, got):
        alone = ev.GridEvaluator(env, 12, ev.policy_action(a), stacked_params=True)(
            p, qs, lams, k)
        assert r.returns.shape == alone.returns.shape == (len(jax.tree.leaves(p)[0]),
                                                           len(qs), 3)
        np.testing.assert_array_equal(r.lengths, alone.lengths)
        np.testing.assert_allclose(r.returns, alone.returns, rtol=1e-5, atol=1e-5)
        assert np.abs(r.returns[0] - r.returns[1]).max() > 1e-3   # seeds differ
    assert not np.allclose(got[0].returns[0, :2], got[1].returns[0])   # policies differ
    with pytest.raises(ev.EvaluationError, match="each of the 2 policies"):
        joint(stacked[:1], [grids[0][0]], [grids[0][1]], keys[:1])


def test_evaluate_grids_writes_what_each_evaluate_grid_writes(tmp_path, monkeypatch):
    """Two members in one rollout: each grid.json has the pairs, selections and per-seed
    reports of its own evaluate_grid (up to float rounding), the joint record (members, envs,
    seeds) and its seeds' shares of the rollout time; nothing compiles per member. A rerun
    rolls nothing out; a third member added later is rolled out alone."""
    _patched_grid_eval(monkeypatch, 1)   # FakeEnv as FAKE_TASK's env, counting evaluators
    agents, params, grids, _ = _two_policies()
    axes = [([0.5, 1.5], [0.3, 3.0]), ([1.0], [0.0, 1.0])]
    kw = dict(episodes=2, report_episodes=1, steps=12)
    members = [grid_eval.GridMember(n, a, p, q, l, str(tmp_path / n), {"algo": n}, plots=False)
               for n, a, p, (q, l) in zip(("one", "two"), agents, params, axes)]
    made = []
    real = evaluator.JointEvaluator.compile
    monkeypatch.setattr(evaluator.JointEvaluator, "compile",
                        lambda self, args: made.append(1) or real(self, args))
    joint = grid_eval.evaluate_grids(members, FAKE_TASK, **kw)
    assert len(made) == 1
    for m, g in zip(members, joint):
        alone = grid_eval.evaluate_grid(m.agent, m.seed_params, FAKE_TASK, m.q_axis, m.l_axis,
                                        out_dir=str(tmp_path / "alone" / m.name), plots=False,
                                        **kw)
        for pj, pa in zip(g["pairs"], alone["pairs"]):
            assert (pj["q"], pj["guidance"]) == (pa["q"], pa["guidance"])
            for part in ("select", "report"):
                assert pj[part]["lengths"] == pa[part]["lengths"]
                np.testing.assert_allclose(pj[part]["returns"], pa[part]["returns"], atol=1e-4)
        assert g["selection"]["full_grid"]["oracle"]["q"] == \
            alone["selection"]["full_grid"]["oracle"]["q"]
        assert g["joint_rollout"]["members"] == ["one", "two"]
        assert g["joint_rollout"]["batch_envs"] == 2 * 4 * 3 + 3 * 2 * 3
        assert g["joint_rollout"]["seeds"] == list(range(len(m.seed_params)))
        assert g["algo"] == m.name and "joint_rollout" not in alone
        assert not any(p["from_earlier_call"] for p in g["per_seed"])
        with open(tmp_path / m.name / "grid.json") as f:
            assert json.load(f)["rollout_fingerprints"] == g["rollout_fingerprints"]
        assert not (tmp_path / m.name / "partial").exists()
    # each seed's share of the one rollout: its envs over all envs
    share = [sum(g["run_s"]) for g in joint]
    np.testing.assert_allclose(np.array(share) / sum(share), [24 / 42, 18 / 42], rtol=1e-6)

    made.clear()
    again = grid_eval.evaluate_grids(members, FAKE_TASK, **kw)
    assert made == [] and [g["pairs"] for g in again] == [g["pairs"] for g in joint]
    third = grid_eval.GridMember("three", agents[1], params[1][:1], [2.0], [0.3],
                                 str(tmp_path / "three"), plots=False)
    out = grid_eval.evaluate_grids(members + [third], FAKE_TASK, **kw)
    assert made == [] and "joint_rollout" not in out[2]   # one policy left: rolled alone
    with pytest.raises(ev.EvaluationError, match="distinct names"):
        grid_eval.evaluate_grids([members[0], members[0]], FAKE_TASK, **kw)


def test_evaluate_grids_cut_keeps_nothing_and_a_rerun_finishes(tmp_path, monkeypatch):
    """A joint rollout cut (KeyboardInterrupt) leaves no partial files or grid.json behind;
    the rerun rolls everything out once and gives the uncut results."""
    _patched_grid_eval(monkeypatch, 1)
    agents, params, _, _ = _two_policies(1, 1)
    kw = dict(episodes=2, report_episodes=0, steps=12)

    def members(root):
        return [grid_eval.GridMember(n, a, p, [1.0], [0.3], str(root / n), plots=False)
                for n, a, p in zip(("one", "two"), agents, params)]
    whole = grid_eval.evaluate_grids(members(tmp_path / "a"), FAKE_TASK, **kw)
    real = evaluator.JointEvaluator.compile

    def cut_compile(self, args):
        exe = real(self, args)

        def run(*a):
            raise KeyboardInterrupt
        return run
    monkeypatch.setattr(evaluator.JointEvaluator, "compile", cut_compile)
    with pytest.raises(KeyboardInterrupt):
        grid_eval.evaluate_grids(members(tmp_path / "b"), FAKE_TASK, **kw)
    assert not any(f for _, _, f in os.walk(tmp_path / "b"))
    monkeypatch.setattr(evaluator.JointEvaluator, "compile", real)
    redone = grid_eval.evaluate_grids(members(tmp_path / "b"), FAKE_TASK, **kw)
    assert [g["pairs"] for g in redone] == [g["pairs"] for g in whole]


def _with_pairs(grid, oracle, held_out):
    """``grid`` with its full-grid oracle and held-out pairs set to the (q, λ) given."""
    sel = grid["selection"]["full_grid"]
    return dict(grid, selection=dict(grid["selection"], full_grid=dict(
        sel, oracle=dict(sel["oracle"], q=oracle[0], guidance=oracle[1]),
        held_out=dict(sel["held_out"], q=held_out[0], guidance=held_out[1]))))


def test_finals_of_several_members_roll_out_together(tmp_path, monkeypatch):
    """with_finals over two members, the first with distinct oracle and held-out pairs, the
    second with one pair for both (3 pairs in all): one compile, each final the numbers of a
    1 x 1 grid at its pair on the fresh seed rolled alone (to float rounding), each grid.json
    rewritten with its final; a rerun rolls nothing out."""
    _patched_grid_eval(monkeypatch, 1)
    agents, params, _, _ = _two_policies()
    kw = dict(episodes=2, report_episodes=1, steps=12)
    members = [grid_eval.GridMember(n, a, p, q, l, str(tmp_path / n), plots=False)
               for n, a, p, (q, l) in zip(("one", "two"), agents, params,
                                          (([0.5, 1.5], [0.3, 3.0]), ([1.0], [0.0, 1.0])))]
    grids = grid_eval.evaluate_grids(members, FAKE_TASK, **kw)
    grids = [_with_pairs(grids[0], (0.5, 3.0), (1.5, 0.3)),
             _with_pairs(grids[1], (1.0, 1.0), (1.0, 1.0))]
    made = []
    real = evaluator.JointEvaluator.compile
    monkeypatch.setattr(evaluator.JointEvaluator, "compile",
                        lambda self, args: made.append(len(args)) or real(self, args))
    out = grid_eval.with_finals(members, grids, FAKE_TASK, 3, steps=12, seed=0,
                                reference="auto")
    assert len(made) == 1
    for m, g in zip(members, out):
        assert set(g["final"]) == {"oracle", "held_out"}
        for name in ("oracle", "held_out"):
            f = g["final"][name]
            assert f["episodes"] == 3
            assert (f["q"], f["guidance"]) == (g["selection"]["full_grid"][name]["q"],
                                               g["selection"]["full_grid"][name]["guidance"])
            alone = grid_eval.evaluate_grid(m.agent, m.seed_params, FAKE_TASK, [f["q"]],
                                            [f["guidance"]], episodes=3, report_episodes=0,
                                            steps=12, seed=grid_eval.FRESH_SEED_OFFSET,
                                            plots=False,
                                            out_dir=str(tmp_path / "alone" / m.name / name))
            p = alone["pairs"][0]["select"]
            np.testing.assert_allclose([f["mean"], f["std"]], [p["mean"], p["std"]], atol=1e-4)
            np.testing.assert_allclose(f["per_seed"], np.mean(p["scores"], axis=1), atol=1e-4)
        with open(tmp_path / m.name / "grid.json") as fh:
            assert json.load(fh)["final"] == g["final"]
    one = out[0]["final"]
    assert one["oracle"]["mean"] != one["held_out"]["mean"]   # two pairs, told apart
    assert out[1]["final"]["oracle"] == out[1]["final"]["held_out"]
    made.clear()
    again = grid_eval.with_finals(members, grids, FAKE_TASK, 3, steps=12, seed=0,
                                  reference="auto")
    assert made == [] and [g["final"] for g in again] == [g["final"] for g in out]


_SHARDED_JOINT = textwrap.dedent("""
    import json, sys, jax, numpy as np
    sys.path.insert(0, {tests!r})
    from test_joint_eval import _two_policies
    from test_evaluation import FakeEnv
    from qgdp_jax import evaluation as ev
    assert len(jax.devices()) == 2, jax.devices()
    agents, params, grids, keys = _two_policies(2, 1)
    joint = ev.make_joint_evaluator(agents, FakeEnv(), 12)
    args = joint.prepare([ev.stack_seed_params(p) for p in params], [g[0] for g in grids],
                         [g[1] for g in grids], keys)
    # 12 and 6 envs per seed: 12 splits evenly, 6 too; 3 pairs of the second would pad
    assert [len(k.sharding.device_set) for k in args.keys] == [2, 2]
    out = joint([ev.stack_seed_params(p) for p in params], [g[0] for g in grids],
                [g[1] for g in grids], keys)
    k3 = [keys[0], ev.selection_keys(0, 3, 2, 1)]
    g3 = [grids[0], ev.grid_pairs([1.0, 2.0, 3.0], [0.0])]
    padded = joint([ev.stack_seed_params(p) for p in params], [g[0] for g in g3],
                   [g[1] for g in g3], k3)
    print(json.dumps({{"returns": [r.returns.tolist() for r in out],
                      "padded": [r.returns.tolist() for r in padded]}}))
""")


def test_joint_rollout_sharded_over_two_devices_with_padding():
    """On two forced host devices (each policy's envs split, and padded when odd) the joint
    rollout returns what it returns on one device."""
    proc = subprocess.run([sys.executable, "-c",
                           _SHARDED_JOINT.format(tests=os.path.join(ROOT, "tests"))],
                          capture_output=True, text=True, env=_two_device_env(), cwd=ROOT,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    agents, params, grids, keys = _two_policies(2, 1)
    env = FakeEnv()
    joint = ev.make_joint_evaluator(agents, env, 12)
    stacked = [ev.stack_seed_params(p) for p in params]
    one = joint(stacked, [g[0] for g in grids], [g[1] for g in grids], keys)
    k3 = [keys[0], ev.selection_keys(0, 3, 2, 1)]
    g3 = [grids[0], ev.grid_pairs([1.0, 2.0, 3.0], [0.0])]
    padded = joint(stacked, [g[0] for g in g3], [g[1] for g in g3], k3)
    for r, g in zip(one, got["returns"]):
        np.testing.assert_allclose(r.returns, g, rtol=1e-5, atol=1e-5)
    for r, g in zip(padded, got["padded"]):
        assert r.returns.shape == np.shape(g)
        np.testing.assert_allclose(r.returns, g, rtol=1e-5, atol=1e-5)
