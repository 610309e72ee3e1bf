"""make train's driver: resume gives the same final result, bad input fails cleanly."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import train as train_cli
from experiments.common import UserError
from qgdp_jax import QGDPConfig, make_dataset
from qgdp_jax.runs import checkpoint, training
from qgdp_jax.data.d4rl_io import write_d4rl_hdf5


@pytest.fixture(scope="module")
def hopper_fixture(tmp_path_factory):
    """A small D4RL-schema file with hopper's dims (obs 11, action 3), 6 episodes of 100 steps."""
    rng = np.random.default_rng(0)
    n, s, a = 600, 11, 3
    obs = rng.normal(size=(n, s)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[99::100] = True
    path = str(tmp_path_factory.mktemp("data") / "hopper-fixture.hdf5")
    write_d4rl_hdf5(path, dict(observations=obs, actions=rng.uniform(-1, 1, (n, a)),
                               rewards=rng.normal(size=n), next_observations=np.roll(obs, -1, 0),
                               terminals=np.zeros(n, bool), timeouts=timeouts))
    return path


# One driver config and seed count (2, vmapped) for the bandit tests below, so their runs share
# compiled programs (the phase functions are cached per config); 35 + 25 steps in dispatches
# of 10 end each phase with a shorter dispatch.
BANDIT_CFG = QGDPConfig(hidden_dim=16, batch_size=32, critic_steps=35, actor_steps=25,
                        steps_per_dispatch=10, num_quantiles=3)


def _bandit_dataset(seed):
    """128 random transitions (obs 3, action 2), reward = sum of the action."""
    rng = np.random.default_rng(seed)
    n = 128
    obs = rng.normal(size=(n, 3))
    act = rng.uniform(-1, 1, (n, 2))
    return make_dataset(obs, act, act.sum(-1), obs, np.zeros(n))


def _rows(run_dir):
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _tiny_argv(dataset):
    """make train's tiny profile on the hopper fixture: 4 + 4 dispatches, a checkpoint every 2."""
    return ["--task", "hopper-medium", "--profile", "tiny", "--dataset", dataset, "--no-eval",
            "--no-progress", "--seeds", "2"]


@pytest.fixture(scope="module")
def uninterrupted(hopper_fixture, tmp_path_factory):
    """One uninterrupted tiny run, the reference of every resume test of this module."""
    full = str(tmp_path_factory.mktemp("uninterrupted") / "full")
    assert train_cli.main(_tiny_argv(hopper_fixture) + ["--run-dir", full]) == 0
    return full


def test_interrupted_run_resumes_to_the_same_result(hopper_fixture, uninterrupted, tmp_path):
    base = _tiny_argv(hopper_fixture)
    full, part = uninterrupted, str(tmp_path / "part")
    # interrupted after 3 of 8 dispatches: checkpoints exist at dispatch 2 (every 2)
    assert train_cli.main(base + ["--run-dir", part, "--stop-after", "3"]) == 0
    assert checkpoint.latest_step(os.path.join(part, "checkpoints")) == 2
    # as if the first process had run on a GPU: the summary names both devices
    rows = _rows(part)
    assert {r["device"] for r in rows} == {"1x cpu"}
    with open(os.path.join(part, "metrics.jsonl"), "w") as f:
        f.writelines(json.dumps(dict(r, device="1x H100")) + "\n" for r in rows)
    assert train_cli.main(base + ["--run-dir", part]) == 0  # the same command again resumes
    a, b = _rows(full), _rows(part)
    assert [r["chunk"] for r in b] == list(range(8))
    for ra, rb in zip(a, b):
        assert ra["per_seed"] == rb["per_seed"]
    sa, _, _ = checkpoint.restore(os.path.join(full, "checkpoints"))
    sb, _, meta = checkpoint.restore(os.path.join(part, "checkpoints"))
    assert meta["num_seeds"] == 2 and meta["extra"]["task"] == "hopper-medium"
    for x, y in zip(jax.tree.leaves(sa), jax.tree.leaves(sb)):
        np.testing.assert_array_equal(x, y)
    summary = json.load(open(os.path.join(part, "summary.json")))
    assert summary["resumed_from_dispatch"] == 2
    assert summary["device_kind"] == "1x H100, 1x cpu"   # dispatches 0-1 there, 2-7 here
    assert summary["eval_device_kind"] == "1x cpu"
    # a row from before the field: unknown if an earlier process trained part of the run
    assert training.train_devices([{"device": "a"}, {}], resumed_from=2) is None
    assert training.train_devices([{"device": "a"}, {}]) == "1x cpu"
    assert os.path.exists(os.path.join(part, "losses.png"))
    # the report's phase times cover both invocations (the dispatches' own times), not the rerun's
    wall = [l for l in open(os.path.join(part, "report.md")) if l.startswith("- wall time")]
    whole = summary["dispatch_seconds"]
    assert len(wall) == 1 and f"critic {whole['critic']:.1f} s" in wall[0]
    assert "resumed at dispatch 2" in wall[0]
    assert whole["critic"] > summary["phase_seconds"]["critic"]


# A make train run whose checkpoint write of step WHEN stops before orbax commits it (renames its
# temporary folder to the step's): all the step's files are written there, none committed. The
# hook sits on orbax's internal rename (orbax-checkpoint 0.12); if orbax stops calling it, the
# marker never appears and the test says so instead of passing.
_KILL_CHILD = r"""
import os, sys, time
from orbax.checkpoint._src.path import async_path
marker, when = sys.argv[1], sys.argv[2]
real_rename = async_path.rename
async def rename(src, dst, *args, **kwargs):
    if os.path.basename(str(dst)) == when:
        with open(marker + ".tmp", "w") as f:
            f.write(str(src))
        os.replace(marker + ".tmp", marker)
        time.sleep(3600)  # the kill -9 lands here
    return await real_rename(src, dst, *args, **kwargs)
async_path.rename = rename
from experiments import train
sys.exit(train.main(sys.argv[3:]))
"""


@pytest.mark.long
def test_kill_9_during_a_checkpoint_write_resumes_to_the_same_result(hopper_fixture, uninterrupted,
                                                                     tmp_path):
    """kill -9 while the step-6 checkpoint (the first of the actor phase) is being written: the
    half-written checkpoint is ignored, the rerun of the same command resumes from step 4 and
    ends with the uninterrupted run's metric rows and state."""
    part, marker = tmp_path / "part", tmp_path / "writing"
    argv = _tiny_argv(hopper_fixture) + ["--run-dir", str(part)]
    with open(tmp_path / "child.log", "w") as log:
        child = subprocess.Popen([sys.executable, "-c", _KILL_CHILD, str(marker), "6"] + argv,
                                 cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + 1200
            while not marker.exists():
                assert child.poll() is None, (
                    "the run ended before the step-6 checkpoint write (hook never called):\n"
                    + (tmp_path / "child.log").read_text()[-3000:])
                assert time.monotonic() < deadline, "no step-6 checkpoint write in 1200 s"
                time.sleep(0.1)
            ck = part / "checkpoints"
            writing = marker.read_text()
            assert os.path.isdir(writing) and os.path.dirname(writing) == str(ck)
            assert os.listdir(writing)  # the step's files, in orbax's temporary folder
            os.kill(child.pid, signal.SIGKILL)
        finally:
            if child.poll() is None:
                child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL
    assert not (ck / "6").exists() and os.path.isdir(writing)  # left half-written
    assert checkpoint.latest_step(str(ck)) == 4
    assert len(_rows(str(part))) >= 6  # rows up to the cut were recorded; the rerun drops 4-5
    assert train_cli.main(argv) == 0  # the same command again resumes
    a, b = _rows(uninterrupted), _rows(str(part))
    assert [r["chunk"] for r in b] == list(range(8))
    for ra, rb in zip(a, b):
        assert ra["per_seed"] == rb["per_seed"]
    assert json.load(open(part / "summary.json"))["resumed_from_dispatch"] == 4
    sa, _, _ = checkpoint.restore(os.path.join(uninterrupted, "checkpoints"))
    sb, _, meta = checkpoint.restore(str(ck))
    assert meta["step"] == 8
    for x, y in zip(jax.tree.leaves(sa), jax.tree.leaves(sb)):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("argv, needle", [
    (["--task", "hopper-mediocre"], "hopper-mediocre"),
    (["--task", "hopper-medium", "--variant", "best"], "variant"),
    (["--task", "hopper-medium", "--profile", "huge"], "profile"),
    (["--task", "hopper-medium", "--dataset", "/nonexistent/x.hdf5"], "/nonexistent/x.hdf5"),
])
def test_bad_input_is_one_line_and_nonzero(argv, needle, tmp_path, capsys):
    rc = train_cli.main(argv + ["--run-dir", str(tmp_path / "r"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error:") and needle in err[0]


def test_unwritable_output_dir(hopper_fixture, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "file").write_text("x")
    rc = train_cli.main(["--task", "hopper-medium", "--dataset", hopper_fixture,
                         "--run-dir", str(ro / "file" / "sub"), "--no-progress"])
    assert rc == 2 and "error:" in capsys.readouterr().err


def test_nan_loss_stops_and_keeps_earlier_checkpoints(tmp_path):
    good = _bandit_dataset(0)
    cfg = BANDIT_CFG
    kw = dict(num_seeds=2, seed=0, checkpoint_dir=str(tmp_path / "ck"), checkpoint_every=1,
              metrics_path=str(tmp_path / "m.jsonl"), progress=False)
    training.train_seeds(cfg, good, stop_after=2, **kw)
    assert checkpoint.latest_step(kw["checkpoint_dir"]) == 2
    # rewards near float32 max: the squared TD error overflows to inf in the next dispatch
    bad = good.replace(rewards=jnp.full((good.size,), 3e38, jnp.float32))
    with pytest.raises(training.TrainingError, match="non-finite"):
        training.train_seeds(cfg, bad, **kw)
    assert checkpoint.latest_step(kw["checkpoint_dir"]) == 2
    state, _, _ = checkpoint.restore(kw["checkpoint_dir"])
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(state))


def test_a_second_run_of_the_same_config_in_one_process_compiles_nothing(tmp_path,
                                                                         backend_compiles):
    """Runs share their jitted phase functions per (config, dims): another seed run of a suite
    in the same process reuses the first run's XLA programs; another config gets its own."""
    ds = _bandit_dataset(0)
    cfg = BANDIT_CFG
    def run(seed):
        out = tmp_path / f"seed{seed}"
        return training.train_seeds(cfg, ds, num_seeds=2, seed=seed,
                                    checkpoint_dir=str(out / "ck"), checkpoint_every=1,
                                    metrics_path=str(out / "m.jsonl"), progress=False)

    first = run(0)
    with backend_compiles() as compiles:
        second = run(1)
    assert compiles == []
    # the same programs, another seed's keys: a different agent, not a copy of the first
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(first.state),
                                                        jax.tree.leaves(second.state)))
    fns = training.phase_fns(cfg, ds.obs_dim, ds.action_dim)
    assert training.phase_fns(dataclasses.replace(cfg), 3, 2) is fns
    assert training.phase_fns(dataclasses.replace(cfg, hidden_dim=8), 3, 2) is not fns


def test_ctrl_c_checkpoints_the_last_recorded_dispatch_and_the_rerun_matches(tmp_path,
                                                                             monkeypatch,
                                                                             backend_compiles):
    """Ctrl-C (or experiments/device_suite.sh's SIGINT) between checkpoint intervals saves the
    newest recorded dispatch, so the rerun redoes nothing and ends equal to an uninterrupted
    run; in the same process, the resumed run reuses the fresh runs' compiled programs."""
    ds = _bandit_dataset(0)
    cfg = BANDIT_CFG

    def kw(name):
        os.makedirs(tmp_path / name, exist_ok=True)
        return dict(num_seeds=2, seed=0, checkpoint_dir=str(tmp_path / name / "ck"),
                    checkpoint_every=2, metrics_path=str(tmp_path / name / "m.jsonl"),
                    progress=False)

    full = training.train_seeds(cfg, ds, **kw("full"))
    real_append, appended = training._append_row, []

    def append_until_interrupt(path, row):
        if len(appended) == 3:  # the interrupt arrives while dispatch 3 is being recorded
            raise KeyboardInterrupt
        appended.append(row)
        real_append(path, row)

    monkeypatch.setattr(training, "_append_row", append_until_interrupt)
    with pytest.raises(KeyboardInterrupt):
        training.train_seeds(cfg, ds, **kw("part"))
    monkeypatch.undo()
    ck = kw("part")["checkpoint_dir"]
    assert checkpoint.latest_step(ck) == 3  # dispatches 0-2, not the interval's 2
    assert checkpoint.read_meta(ck, 3)["extra"]["phase"] == "critic"
    with backend_compiles() as compiles:
        part = training.train_seeds(cfg, ds, **kw("part"))
    assert compiles == []  # the restored state is placed as a fresh one is
    assert part.resumed_from == 3
    assert [r["chunk"] for r in part.metrics_rows] == list(range(7))
    # the dispatch times of both processes add up to the run's training time
    secs = training.dispatch_seconds(part.metrics_rows)
    assert set(secs) == {"critic", "actor"} and min(secs.values()) > 0
    assert secs["critic"] == pytest.approx(sum(r["seconds"] for r in part.metrics_rows[:4]))
    for ra, rb in zip(full.metrics_rows, part.metrics_rows):
        assert ra["per_seed"] == rb["per_seed"]
    for x, y in zip(jax.tree.leaves(full.state), jax.tree.leaves(part.state)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.long
def test_suite_end_to_end_with_grid_eval_on_real_data_format(hopper_fixture, tmp_path):
    """D4RL-format data -> experiments.suite -> train -> checkpoint -> grid evaluation in the
    Gymnasium-v5 MJX port -> tar export and the Table 1 / Table 4 analogs."""
    import tarfile

    from experiments import suite
    from qgdp_jax import envs
    from qgdp_jax.runs import report
    from qgdp_jax.data import episode_returns
    root, tar = str(tmp_path / "suite"), str(tmp_path / "light.tar.gz")
    argv = ["run", "--tasks", "hopper-medium", "--variants", "q", "--seeds", "2", "--profile",
            "tiny", "--root", root, "--export", tar, "--", "--dataset", hopper_fixture,
            "--no-progress"]
    assert suite.main(argv) == 0
    run_dir = os.path.join(root, "hopper-medium", "q", "tiny-seeds2")
    grid = json.load(open(os.path.join(run_dir, "grid", "grid.json")))
    assert grid["backend"] == "gym" and grid["reference"] == "d4rl"
    assert grid["grid"]["q"] == [0.5, 1.0] and grid["grid"]["guidance"] == [0.3, 1.0]
    summary = json.load(open(os.path.join(run_dir, "summary.json")))
    assert summary["grid"]["selection"] and summary["eval_seconds"] > 0
    # the summary holds grid.json minus the per-episode arrays (stored once, in grid.json)
    sg = summary["grid"]
    assert sg["per_episode"] == "grid/grid.json"
    assert {k: v for k, v in sg.items() if k not in ("pairs", "per_episode")} == \
        {k: v for k, v in grid.items() if k != "pairs"}
    assert len(sg["pairs"]) == len(grid["pairs"]) == 4
    for ps, pg in zip(sg["pairs"], grid["pairs"]):
        for part in ("select", "report"):
            assert set(pg[part]) - set(ps[part]) == {"scores", "returns", "lengths"}
            assert ps[part] == {k: v for k, v in pg[part].items() if k in ps[part]}
    for f in ("report.md", "losses.png", "grid/heatmap.png", "grid/score_vs_q.png"):
        assert os.path.exists(os.path.join(run_dir, f)), f
    # report.md's grid cells pool both seeds' selection episodes, and its caption says so
    text = open(os.path.join(run_dir, "report.md")).read()
    assert f"over 2 seeds × {grid['episodes']} selection episodes per pair, pooled" in text
    first = grid["pairs"][0]
    scores = np.asarray(first["select"]["scores"])
    assert scores.size == 2 * grid["episodes"]
    assert f"| {first['q']:g} | {scores.mean():.1f} ± {scores.std():.1f} |" in text
    # the behaviour score is the D4RL-normalized mean return of the file's 6 episodes
    from qgdp_jax.data.d4rl_io import load_d4rl
    ds, ends = load_d4rl(hopper_fixture)
    want = envs.normalized_score("hopper", episode_returns(np.asarray(ds.rewards), ends).mean(),
                                 "d4rl")
    assert summary["behaviour_score"] == pytest.approx(want)
    # the light export holds the run's files and no checkpoint
    names = tarfile.open(tar).getnames()
    assert "hopper-medium/q/tiny-seeds2/grid/grid.json" in names
    assert not any("checkpoints" in n for n in names)
    # a finished run is skipped; the report averages each seed's own oracle pair
    assert suite.main(argv) == 0
    assert suite.main(["report", "--root", root, "--out", str(tmp_path / "t.md")]) == 0
    row, = report.collect(root)
    per = [p["full_grid"]["oracle"]["mean"] for p in grid["per_seed"]]
    assert row["oracle"] == pytest.approx((np.mean(per), np.std(per), 2))
    text = open(tmp_path / "t.md").read()
    assert "| hopper-medium | " in text and "85.7" in text  # paper Table 1, qGDP-Q hopper-medium
    # the Table 1 figure beside the tables, linked from them
    assert "![Table 1 analog](t.png)" in text
    assert (tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"
    assert suite.main(["run", "--tasks", "hopper-mediocre", "--root", root]) == 2
    # one more seed as its own 1-seed run: the report pools it with the two
    run1 = argv[:5] + ["--seed-runs", "3"] + argv[7:]
    assert suite.main(run1) == 0
    one = json.load(open(os.path.join(root, "hopper-medium", "q", "tiny-seed3", "summary.json")))
    assert (one["seeds"], one["seed"]) == (1, 3)
    pooled, = report.merge_runs(report.collect(root))
    per += [p["full_grid"]["oracle"]["mean"] for p in one["grid"]["per_seed"]]
    assert (pooled["seeds"] == 3
            and pooled["oracle"] == pytest.approx((np.mean(per), np.std(per), 3)))
    assert suite.main(run1[:6] + ["1,1"] + run1[7:]) == 2
    # --seed-runs names its seeds itself: a --seed beside it is refused, not ignored
    assert suite.main(run1[:7] + ["--seed", "5"] + run1[7:]) == 2
    assert not os.path.exists(os.path.join(root, "hopper-medium", "q", "tiny-seed5"))
    # a vmapped run from another base seed gets its own folder and pools as a fourth seed
    run4 = argv[:6] + ["1", "--seed", "4"] + argv[7:]
    assert suite.main(run4) == 0
    four = json.load(open(os.path.join(root, "hopper-medium", "q", "tiny-seeds1-seed4",
                                       "summary.json")))
    assert (four["seeds"], four["seed"]) == (1, 4)
    assert report.merge_runs(report.collect(root))[0]["seeds"] == 4
    assert suite.main(["report", "--root", root, "--profile", "cpu"]) == 2


def test_chunked_driver_equals_make_train(tmp_path):
    """The driver's dispatches (checkpoints, progress) compute what jax.vmap(make_train) does."""
    from qgdp_jax import make_train
    ds = _bandit_dataset(1)
    cfg = BANDIT_CFG  # full chunks and a remainder
    res = training.train_seeds(cfg, ds, num_seeds=2, seed=7, checkpoint_dir=str(tmp_path / "ck"),
                               checkpoint_every=10, metrics_path=str(tmp_path / "m.jsonl"),
                               progress=False)
    _, train = make_train(cfg, 3, 2)
    keys = jax.random.split(jax.random.key(7), 2)
    ref, m = jax.jit(jax.vmap(train, in_axes=(0, None)))(keys, ds)
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(res.state)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    q_rows = [r["per_seed"]["q_loss"] for r in res.metrics_rows if r["phase"] == "critic"]
    np.testing.assert_allclose(np.asarray(q_rows).T, m["critic"]["q_loss"], rtol=1e-4)


def test_driver_queues_one_dispatch_ahead_within_a_phase(tmp_path, monkeypatch):
    """Dispatch g + 1 is launched before dispatch g is recorded (the device never waits for the
    host's bookkeeping), except at the phase boundary: the critic phase's last dispatch is
    recorded before the actor phase's first is launched, so each phase's time holds its own
    compile."""
    ds = _bandit_dataset(2)
    cfg = BANDIT_CFG
    events = []
    real_keys, real_append = training.chunk_keys, training._append_row

    def keys_logged(seed_keys, phase, chunk):  # called once per dispatch, just before launch
        events.append(("launch", phase, chunk))
        return real_keys(seed_keys, phase, chunk)

    def append_logged(path, row):
        events.append(("record", row["phase"], (row["phase_step"] - 1) // 10))
        real_append(path, row)

    monkeypatch.setattr(training, "chunk_keys", keys_logged)
    monkeypatch.setattr(training, "_append_row", append_logged)
    training.train_seeds(cfg, ds, num_seeds=2, seed=0, checkpoint_dir=str(tmp_path / "ck"),
                         checkpoint_every=10, metrics_path=str(tmp_path / "m.jsonl"),
                         progress=False)
    L, R = "launch", "record"
    assert events == [(L, "critic", 0), (L, "critic", 1), (R, "critic", 0), (L, "critic", 2),
                      (R, "critic", 1), (L, "critic", 3), (R, "critic", 2), (R, "critic", 3),
                      (L, "actor", 0), (L, "actor", 1), (R, "actor", 0), (L, "actor", 2),
                      (R, "actor", 1), (R, "actor", 2)]


def test_override_parses_json_values_and_text(tmp_path, capsys):
    import dataclasses
    fields = {f.name for f in dataclasses.fields(QGDPConfig)}
    got = train_cli._parse_override(["critic_pass=split", "batch_size=64", "clip_denoised=false",
                                     "label_dropout=0.2", "sample_variance=posterior"], fields)
    assert got == {"critic_pass": "split", "batch_size": 64, "clip_denoised": False,
                   "label_dropout": 0.2, "sample_variance": "posterior"}
    assert QGDPConfig(**got).critic_pass == "split"
    for bad, needle in (("batch_size=abc", "batch_size"), ("critic_pass=fused", "critic_pass"),
                        ("widht=3", "widht")):
        rc = train_cli.main(["--task", "hopper-medium", "--override", bad, "--no-progress",
                             "--run-dir", str(tmp_path / "r")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and needle in err[0], (bad, err)
        assert not (tmp_path / "r").exists()  # refused before anything is written


def test_wall_time_line_never_passes_one_process_off_as_the_whole_run():
    this = {"critic": 0.0, "actor": 74.6}
    resumed = {"phase_seconds": this, "resumed_from_dispatch": 400,
               "dispatch_seconds": {"critic": 192.5, "actor": 74.6}}
    line = train_cli._wall_time_line(resumed)
    assert line.startswith("- wall time: critic 192.5 s, actor 74.6 s (resumed at dispatch 400")
    # resumed from rows without dispatch times: the whole run's times are unknown
    older = {"phase_seconds": this, "resumed_from_dispatch": 400, "dispatch_seconds": None}
    assert train_cli._wall_time_line(older).startswith("- wall time: critic n/a, actor n/a (")
    fresh = {"phase_seconds": {"critic": 5.0, "actor": 2.0}, "resumed_from_dispatch": None,
             "dispatch_seconds": {"critic": 4.9, "actor": 1.9}, "eval_seconds": 3.0}
    assert train_cli._wall_time_line(fresh) == ("- wall time: critic 4.9 s, actor 1.9 s, "
                                                "grid evaluation 3.0 s")


def test_paper_profile_is_table5_with_the_faster_step_implementation():
    """The paper profile keeps Table 5's hyperparameters and picks the critic pass and Mish
    backward that the GPU bench found fastest (the same updates as the library defaults)."""
    from qgdp_jax.runs.training import get_profile
    cfg = QGDPConfig(**get_profile("paper").config)
    assert (cfg.batch_size, cfg.critic_steps, cfg.actor_steps, cfg.learning_rate) == (
        2560, 400_000, 400_000, 3e-4)
    assert (cfg.num_quantiles, cfg.diffusion_steps, cfg.hidden_dim) == (11, 5, 256)
    assert (cfg.critic_pass, cfg.mish_backward) == ("split", "recompute")
    assert (QGDPConfig().critic_pass, QGDPConfig().mish_backward) == ("packed", "autodiff")
    # seeds vmapped: folding them gave the same GPU program and time (docs/results/bench.md)
    assert cfg.seed_batching == "vmap" == QGDPConfig().seed_batching


def test_resume_refuses_another_config_and_names_what_differs(tmp_path, small_cfg):
    """A checkpoint made with another config (e.g. a run begun under another profile's critic
    pass) is refused, the message naming each differing field, and the checkpoint is left as it
    was; the same config resumes from its step."""
    from qgdp_jax import make_agent
    agent = make_agent(small_cfg, 3, 2)
    state = jax.vmap(agent.init)(jax.random.split(jax.random.key(0), 2))
    d = str(tmp_path / "ckpt")
    checkpoint.save(d, 7, state, small_cfg, obs_dim=3, action_dim=2, num_seeds=2,
                    extra={"seed": 0})
    assert training.check_resumable(d, small_cfg, 2, 0) == 7
    with pytest.raises(training.TrainingError) as err:
        training.check_resumable(d, small_cfg.replace(critic_pass="split"), 2, 1)
    msg = str(err.value)
    assert "critic_pass 'packed' there, 'split' now" in msg and "seed 0 there, 1 now" in msg
    assert "mish_backward" not in msg and "\n" not in msg
    assert checkpoint.latest_step(d) == 7


def test_resume_refuses_a_checkpoint_made_on_other_data(tmp_path, small_cfg):
    """The checkpoints record the data a run trains on (train.data_source_id); a resume on
    other data is refused, also for a checkpoint from before the record, when generated data on
    brax meant recipe v1; the same data, or no data given, resumes."""
    from qgdp_jax import make_agent
    agent = make_agent(small_cfg, 3, 2)
    state = jax.vmap(agent.init)(jax.random.split(jax.random.key(0), 2))
    d, legacy = str(tmp_path / "ckpt"), str(tmp_path / "legacy")
    checkpoint.save(d, 7, state, small_cfg, obs_dim=3, action_dim=2, num_seeds=2,
                    extra={"seed": 0, "backend": "gym", "data": "generated-v2"})
    checkpoint.save(legacy, 5, state, small_cfg, obs_dim=3, action_dim=2, num_seeds=2,
                    extra={"seed": 0, "backend": "brax"})
    assert training.check_resumable(d, small_cfg, 2, 0, data="generated-v2") == 7
    assert training.check_resumable(d, small_cfg, 2, 0) == 7
    with pytest.raises(training.TrainingError, match="data generated-v2 there, generated-v1 now"):
        training.check_resumable(d, small_cfg, 2, 0, data="generated-v1")
    assert training.check_resumable(legacy, small_cfg, 2, 0, data="generated-v1") == 5
    with pytest.raises(training.TrainingError, match="data generated-v1 there, generated-v2 now"):
        training.check_resumable(legacy, small_cfg, 2, 0, data="generated-v2")


def test_generated_data_is_scored_in_the_physics_of_its_recipe(monkeypatch):
    """Generated v2 data -> the Gymnasium-v5 port with the mjx_v2 references; v1 (--recipe
    v1) -> brax's MJX envs with mjx; AntMaze -> its env, success; what the checkpoints record;
    --recipe beside a file is one line, exit 2."""
    from qgdp_jax.data import generated as datasets
    assert datasets.eval_target("hopper-medium-replay") == ("gym", "mjx_v2")
    assert datasets.eval_target("hopper-medium-replay", "v1") == ("brax", "mjx")
    assert datasets.eval_target("antmaze-umaze") == ("antmaze", "success")
    seen = {}

    def fake_arrays(task, seed=0, root=None, recipe=None, **kw):
        seen["recipe"] = recipe
        n, (o, a) = 40, datasets.obs_action_dims(task.split("-")[0], recipe)
        return dict(observations=np.zeros((n, o), np.float32),
                    actions=np.zeros((n, a), np.float32), rewards=np.ones(n, np.float32),
                    next_observations=np.zeros((n, o), np.float32),
                    terminals=np.zeros(n, bool), timeouts=(np.arange(n) % 20 == 19))
    monkeypatch.setattr(datasets, "load_arrays", fake_arrays)
    built = []   # a missing set is built by the datasets CLI in a child process first
    monkeypatch.setattr(datasets, "is_built", lambda task, seed=0, root=None, recipe=None:
                        bool(built))
    monkeypatch.setattr(train_cli, "build_dataset", lambda *a: built.append(a))
    monkeypatch.setattr(datasets, "provenance", lambda task, seed=0, root=None, recipe=None:
                        {"recipe": {"version": recipe}})
    for argv, want in ((["--task", "hopper-medium"], ("gym", "mjx_v2", "generated-v2")),
                       (["--task", "hopper-medium", "--recipe", "v1"],
                        ("brax", "mjx", "generated-v1"))):
        args = train_cli._parser().parse_args(argv)
        data = train_cli._load_data(args, args.task)
        assert (data.backend, data.reference, data.data_id) == want
        assert (seen["recipe"] == want[2][-2:]
                and data.provenance["recipe"]["version"] == want[2][-2:])
        assert data.meta("hopper-medium", "tiny") == {
            "task": "hopper-medium", "backend": want[0], "reference": want[1],
            "data": want[2], "profile": "tiny"}
        assert data.source.startswith(f"generated MJX-D4RL {want[2][-2:]} dataset")
        assert built == [("hopper-medium", 0, "v2")]   # once: the second time it is built
    from qgdp_jax.envs import EnvError, registry
    args = train_cli._parser().parse_args(["--task", "ant-random"])
    data = train_cli._load_data(args, args.task)
    train_cli.check_scorable(args, data)   # ant's v2 references are committed
    spec = registry.get_task("ant-random", data.backend)   # as registered before ant's run
    early = dataclasses.replace(spec, references=tuple(
        r for r in spec.references if r[0] != "mjx_v2"))
    monkeypatch.setitem(registry._BY_BACKEND, ("ant-random", data.backend), early)
    monkeypatch.setitem(registry.ALL_TASKS, "ant-random", early)
    with pytest.raises(EnvError, match="mjx_v2"):   # before any training: no references yet
        train_cli.check_scorable(args, data)
    args = train_cli._parser().parse_args(["--task", "hopper-medium", "--recipe", "v1",
                                           "--dataset", "x.hdf5"])
    with pytest.raises(UserError, match="names a generated dataset's recipe"):
        train_cli.data_source_id(args)
    assert train_cli.main(["--task", "hopper-medium", "--recipe", "v3"]) == 2


def test_a_missing_generated_set_is_built_by_the_datasets_cli(tmp_path, monkeypatch):
    """train builds a missing set in a child `experiments.datasets build` (the CLI that pins
    XLA's flags for reproducible bytes); a failed build is one line naming its exit code.
    is_built: a v2 set counts once its record is written, a v1 one with its .sha256."""
    from qgdp_jax.data import generated as datasets
    monkeypatch.setenv("QGDP_DATA_DIR", str(tmp_path))
    with pytest.raises(UserError, match=r"building hopper-medium \(recipe v3\) failed with "
                                        r"exit code 2"):
        train_cli.build_dataset("hopper-medium", 0, "v3")   # the CLI refuses: no recipe v3
    folder = datasets.dataset_path("hopper-medium", 0, None, "v2")
    os.makedirs(folder)
    assert not datasets.is_built("hopper-medium", recipe="v2")
    open(os.path.join(folder, "qgdp_recipe.json"), "w").write("{}")
    assert datasets.is_built("hopper-medium", recipe="v2")
    v1 = datasets.dataset_path("hopper-medium", 0, None, "v1")
    open(v1, "w").close()
    assert not datasets.is_built("hopper-medium", recipe="v1")
    open(v1 + ".sha256", "w").close()
    assert datasets.is_built("hopper-medium", recipe="v1")


def test_short_floats_read_back_to_the_same_float32_in_fewer_characters():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=500) * 10.0 ** rng.integers(-30, 30, 500),
                        [0.0, 1e-45, 3.4e38, 2.1457698345184326]]).astype(np.float32)
    short = training.short_floats(x)
    assert all(type(v) is float for v in short)
    np.testing.assert_array_equal(np.asarray(short, np.float32), x)  # nothing lost
    assert len(json.dumps(short)) < 0.75 * len(json.dumps(x.tolist()))
    assert json.dumps(training.short_floats(np.float32(2.1457698345184326))) == "2.1457698"
    assert training.short_floats(x[:4].reshape(2, 2)) == [short[:2], short[2:4]]
    assert training.short_floats(np.arange(3)) == [0, 1, 2]  # other dtypes as they are


@pytest.mark.long
def test_baselines_through_the_suite_with_grid_eval_and_the_methods_table(hopper_fixture,
                                                                           tmp_path):
    """D4RL-format data -> experiments.suite --algos qgdp,iql,idql_pub --shared ... -> each
    baseline trained, checkpointed and scored in the Gymnasium-v5 MJX port, the shared-parts
    ones in the qGDP run's rollout -> suite report's methods table with the paper's IDQL
    number beside the published form's row."""
    from experiments import suite
    root = str(tmp_path / "suite")
    argv = ["run", "--tasks", "hopper-medium", "--variants", "q", "--algos",
            "qgdp,iql,idql_pub", "--shared", "idql_qgdp,iql_awr", "--seeds", "2",
            "--profile", "tiny", "--root", root, "--joint-eval", "--", "--dataset",
            hopper_fixture, "--no-progress"]
    assert suite.main(argv) == 0
    q_dir = os.path.join(root, "hopper-medium", "q", "tiny-seeds2")
    q_summary = json.load(open(os.path.join(q_dir, "summary.json")))
    joint = q_summary["grid"]["joint_rollout"]
    # --joint-eval: the baselines trained first and were scored in the qGDP run's rollout
    assert joint["members"] == ["qgdp-q", "idql_qgdp", "iql_awr", "iql", "idql_pub"]
    # per seed: qGDP's 4 pairs, idql_qgdp's 2 settings (N = 16, 64), iql_awr's 1, iql's 1,
    # idql_pub's 1, x (2 + 2) episodes
    assert joint["batch_envs"] == 2 * (4 + 2 + 1 + 1 + 1) * 4
    for name in ("idql_qgdp", "iql_awr"):
        entry = q_summary["shared"][name]
        assert entry["grid"]["joint_rollout"] == dict(joint, seeds=[0, 1])
        assert entry["grid"]["backend"] == "gym" and len(entry["grid"]["per_seed"]) == 2
        assert json.load(open(os.path.join(q_dir, "shared", name, "result.json"))) == entry
    # IQL has no knob; the tiny profile's IDQL draws 16 candidates, so of N in (16, 64, 256)
    # only 16 is scored
    for algo, settings in (("iql", 1), ("idql_pub", 1)):
        run_dir = os.path.join(root, "hopper-medium", algo, "tiny-seeds2")
        summary = json.load(open(os.path.join(run_dir, "summary.json")))
        grid = json.load(open(os.path.join(run_dir, "grid", "grid.json")))
        assert grid["backend"] == "gym" and grid["reference"] == "d4rl"
        assert grid["selection"]["full_grid"]["num_pairs"] == settings, algo
        assert len(grid["per_seed"]) == 2 and summary["seeds"] == 2
        assert os.path.isdir(os.path.join(run_dir, "checkpoints"))
        assert grid["joint_rollout"] == dict(joint, seeds=[0, 1]) and "eval_pending" not in summary
        assert summary["grid"]["joint_rollout"] == grid["joint_rollout"]
        assert "oracle" in open(os.path.join(run_dir, "report.md")).read()
    out = tmp_path / "t.md"
    assert suite.main(["report", "--root", root, "--out", str(out)]) == 0
    text = out.read_text()
    for method in ("qgdp-q", "iql", "idql_pub"):
        assert f"| hopper-medium | {method} |" in text, method
    # the paper's IDQL on hopper-medium (Table 1: 65.4) beside the published form's row
    idql_row = next(l for l in text.splitlines() if l.startswith("| hopper-medium | idql_pub |"))
    assert "65.4" in idql_row
    assert (tmp_path / "t_methods.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.long
def test_joint_eval_suite_without_a_qgdp_run_scores_the_baselines_together(hopper_fixture,
                                                                           tmp_path):
    """--joint-eval with no qGDP run: the task's baselines train with --defer-eval (a cut
    suite leaves them trained and waiting, not exported, not in the report), then are scored
    together in one rollout once the task's runs are done; a rerun skips them."""
    from experiments import baselines, suite
    root = str(tmp_path / "suite")
    argv = ["run", "--tasks", "hopper-medium", "--algos", "bc,td3bc", "--seeds", "2",
            "--profile", "tiny", "--root", root, "--joint-eval", "--export",
            str(tmp_path / "x.tar.gz"), "--", "--dataset", hopper_fixture, "--no-progress"]
    dirs = [os.path.join(root, "hopper-medium", a, "tiny-seeds2") for a in ("bc", "td3bc")]
    from experiments import train
    assert train.main(["--task", "hopper-medium", "--algo", "bc", "--seeds", "2",
                       "--profile", "tiny", "--run-dir", dirs[0], "--defer-eval",
                       "--dataset", hopper_fixture, "--no-progress"]) == 0
    assert baselines.is_pending(dirs[0]) and not os.path.exists(os.path.join(dirs[0], "grid"))
    assert "pending" in open(os.path.join(dirs[0], "report.md")).read()
    assert suite.main(["report", "--root", root]) == 2   # no scored run yet
    import tarfile
    suite._export(root, str(tmp_path / "early.tar.gz"))
    with tarfile.open(tmp_path / "early.tar.gz") as tar:
        assert tar.getnames() == []   # a waiting run is not exported as finished
    assert suite.main(argv) == 0
    grids = [json.load(open(os.path.join(d, "grid", "grid.json"))) for d in dirs]
    for d, g in zip(dirs, grids):
        s = json.load(open(os.path.join(d, "summary.json")))
        assert not baselines.is_pending(d) and s["grid"]["selection"] == g["selection"]
        assert g["joint_rollout"]["members"] == ["bc", "td3bc"]
        assert g["joint_rollout"]["batch_envs"] == 2 * 2 * (2 + 2)
    with tarfile.open(tmp_path / "x.tar.gz") as tar:
        names = tar.getnames()
    assert all(any(n.startswith(f"hopper-medium/{a}/") for n in names) for a in ("bc", "td3bc"))
    assert suite.main(argv) == 0   # all done: skipped
    assert [json.load(open(os.path.join(d, "grid", "grid.json")))["pairs"] for d in dirs] == \
        [g["pairs"] for g in grids]
