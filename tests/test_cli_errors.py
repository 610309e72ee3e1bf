"""Bad input to every CLI: exit 2, one line on stderr naming what is wrong, no traceback, no
file written or replaced, and no XLA compile (validation comes first)."""

import hashlib
import os

import numpy as np
import pytest

from experiments import (antmaze_expert, behaviour, bench, bench_baselines, bench_grid_eval,
                         bench_physics, bench_sac, datasets, grid_eval, gym_check, scaling, suite,
                         toy, train)
from experiments.common import output_dir, UserError
from qgdp_jax.data.d4rl_io import write_d4rl_hdf5
from qgdp_jax.util.files import writable_dir

CLIS = {"train": train, "grid_eval": grid_eval, "datasets": datasets, "toy": toy,
        "suite": suite, "behaviour": behaviour, "bench": bench, "scaling": scaling,
        "bench_grid_eval": bench_grid_eval, "gym_check": gym_check,
        "bench_physics": bench_physics, "antmaze_expert": antmaze_expert,
        "bench_baselines": bench_baselines, "bench_sac": bench_sac}


def _hopper_arrays(n=20, obs_dim=11, rewards=None):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[n // 2 - 1::n // 2] = True
    return dict(observations=obs, actions=rng.uniform(-1, 1, (n, 3)),
                rewards=rng.normal(size=n) if rewards is None else rewards,
                next_observations=np.roll(obs, -1, 0), terminals=np.zeros(n, bool),
                timeouts=timeouts)


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """A folder of things to get wrong: an earlier run's folder (its config.json must survive),
    a plain file where folders are expected, and broken data files."""
    r = tmp_path_factory.mktemp("cli_errors")
    run = r / "run"
    run.mkdir()
    (run / "config.json").write_text('{"task": "an earlier run"}\n')
    (run / "metrics.jsonl").write_text('{"chunk": 0}\n')
    (r / "afile").write_text("not a folder\n")
    (r / "empty").mkdir()
    (r / "broken.hdf5").write_bytes(b"not an hdf5 file at all" * 10)
    write_d4rl_hdf5(str(r / "wrong_dims.hdf5"), _hopper_arrays(obs_dim=5))
    rewards = np.zeros(20)
    rewards[7] = np.nan
    write_d4rl_hdf5(str(r / "nan.hdf5"), _hopper_arrays(rewards=rewards))
    write_d4rl_hdf5(str(r / "not_d4rl.hdf5"), {"obs": np.zeros((4, 2))})
    (r / "bad.json").write_text("{not json")
    (r / "notlist.json").write_text('{"a": 1}')
    (r / "recipe.json").write_text('{"sha256": {}}\n')
    # a resumable behaviour run made with another seed
    (r / "behrun").mkdir()
    (r / "behrun" / "hopper_curve.json").write_text('{"physics": "gym", "seed": 7}\n')
    # a run folder whose checkpoint another config made (tiny networks, hopper's dims)
    import jax

    from qgdp_jax import QGDPConfig, make_agent
    from qgdp_jax.runs import checkpoint
    cfg = QGDPConfig(hidden_dim=8, num_layers=1, num_quantiles=3, diffusion_steps=2)
    checkpoint.save(str(r / "ckrun" / "checkpoints"), 1,
                    make_agent(cfg, 11, 3).init(jax.random.key(0)), cfg, obs_dim=11,
                    action_dim=3, num_seeds=1, extra={"task": "hopper-medium", "seed": 0})
    return r


def _snapshot(folder):
    """Every path under ``folder`` with its file's sha256 (folders: None)."""
    out = {}
    for dirpath, dirs, files in os.walk(folder):
        for d in dirs:
            out[os.path.relpath(os.path.join(dirpath, d), folder)] = None
        for f in files:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


TRAIN = ["--task", "hopper-medium", "--no-progress", "--run-dir", "{root}/run"]
SUITE = ["run", "--tasks", "hopper-medium", "--variants", "q", "--profile", "tiny",
         "--root", "{root}/suite"]
BEHAVIOUR = ["hopper", "--out", "{root}/beh"]

# (cli, argv, text the one line must contain)
CASES = [
    # the examples first
    ("train", TRAIN + ["--override", "variant=geq"], "--variant"),
    ("train", TRAIN + ["--override", "expectile=abc"], "expectile"),
    ("train", TRAIN + ["--override", "learning_rate=fast"], "learning_rate"),
    ("toy", ["--out", "{root}/afile", "--cache-dir", ""], "existing file"),
    ("train", TRAIN + ["--dataset", "{root}/broken.hdf5"], "broken.hdf5"),
    ("datasets", ["info", "--d4rl", "{root}/broken.hdf5"], "broken.hdf5"),
    # train: flags, overrides of every kind, data files, output paths
    ("train", TRAIN + ["--override", "clip_denoised=1"], "clip_denoised"),
    ("train", TRAIN + ["--override", "batch_size=64.5"], "batch_size"),
    ("train", TRAIN + ["--override", "critic_pass=fused"], "critic_pass"),
    ("train", TRAIN + ["--override", "num_quantiles=1"], "num_quantiles"),
    ("train", TRAIN + ["--override", "discount=2"], "discount"),
    ("train", TRAIN + ["--override", "widht=3"], "widht"),
    ("train", TRAIN + ["--override", "critic_steps"], "KEY=VALUE"),
    ("train", TRAIN + ["--seeds", "x"], "--seeds"),
    ("train", TRAIN + ["--seeds", "0"], "--seeds"),
    ("train", TRAIN + ["--data-seed", "-1"], "--data-seed"),
    ("train", TRAIN + ["--task", "hopper-mediocre"], "hopper-mediocre"),
    ("train", TRAIN + ["--variant", "best"], "--variant"),
    ("train", TRAIN + ["--profile", "huge"], "--profile"),
    ("train", TRAIN + ["--dataset", "{root}/wrong_dims.hdf5"],
     "wrong_dims.hdf5: observation dim 5"),
    ("train", TRAIN + ["--dataset", "{root}/nan.hdf5"], "nan.hdf5: rewards contains 1 NaN/inf"),
    ("train", TRAIN + ["--dataset", "{root}/not_d4rl.hdf5"], "not a D4RL dataset"),
    ("train", TRAIN + ["--dataset", "{root}/missing.hdf5"], "missing.hdf5"),
    ("train", TRAIN + ["--dataset", "minari:"], "minari"),
    ("train", TRAIN + ["--run-dir", "{root}/afile"], "existing file"),
    ("train", TRAIN + ["--run-dir", "{root}/afile/sub"], "is a file"),
    ("train", TRAIN + ["--bogus"], "unrecognized arguments"),
    ("train", TRAIN + ["--run-dir", "{root}/ckrun"], "made with another config"),
    # grid_eval
    ("grid_eval", ["--checkpoint", "{root}/nowhere"], "no checkpoint"),
    ("grid_eval", ["--checkpoint", "{root}/run", "--episodes", "x"], "invalid int"),
    ("grid_eval", ["--checkpoint", "{root}/run", "--q", "0.5,abc"], "q grid"),
    ("grid_eval", ["--checkpoint", "{root}/run", "--reference", "best"], "invalid choice"),
    ("grid_eval", ["--checkpoint", "{root}/run", "--seeds-per-rollout", "0"],
     "--seeds-per-rollout"),
    ("grid_eval", ["--checkpoint", "{root}/run", "--final-episodes", "-1"], "--final-episodes"),
    ("grid_eval", ["--checkpoint", "{root}/ckrun/checkpoints", "--task", "antmaze-umaze"],
     "has no 'brax' backend"),   # a locomotion checkpoint (brax env) named an AntMaze task
    ("grid_eval", [], "--checkpoint"),
    ("grid_eval", ["--checkpoint", "{root}/ckrun/checkpoints", "--out", "{root}/afile"],
     "existing file"),
    ("grid_eval", ["--checkpoint", "{root}/ckrun/checkpoints", "--task", "walker2d-medium"],
     "do not match"),
    # datasets
    ("datasets", ["info", "--d4rl", "{root}/nan.hdf5"], "nan.hdf5"),
    ("datasets", ["info"], "info needs"),
    ("datasets", ["info", "hopper-medium", "--d4rl", "{root}/nan.hdf5"], "one of"),
    ("datasets", ["build", "hopper-mediocre"], "hopper-mediocre"),
    ("datasets", ["build", "hopper-medium", "--data-dir", "{root}/afile"], "existing file"),
    ("datasets", ["build", "hopper-medium", "--seed", "-1"], "--seed"),
    ("datasets", ["info", "hopper-medium", "hopper-random", "--no-build", "--json-out",
                  "{root}/run"], "is a folder"),
    ("datasets", ["report", "{root}/bad.json"], "not a JSON file"),
    ("datasets", ["report", "{root}/notlist.json"], "not a list"),
    ("datasets", ["report", "{root}/none.json"], "no such file"),
    ("datasets", ["convert"], "invalid choice"),
    # datasets: the v2 recipe's flags and subcommands
    ("datasets", ["build", "hopper-medium", "--recipe", "v3"], "invalid choice"),
    ("datasets", ["build", "antmaze-umaze", "--recipe", "v2"], "no recipe v2"),
    ("datasets", ["info", "hopper-medium", "--recipe", "v2", "--no-build", "--json-out",
                  "{root}/run"], "is a folder"),
    ("datasets", ["export", "hopper-medium"], "export needs"),
    ("datasets", ["export", "hopper-medium", "--recipe", "v2", "--minari"], "--minari exports"),
    ("datasets", ["export", "hopper-medium", "--d4rl-out", "{root}/run"], "is a folder"),
    ("datasets", ["export", "hopper-medium", "--d4rl-out", "{root}/afile/x.hdf5"], "existing file"),
    ("datasets", ["replay-check", "hopper-medium"], "not a medium-replay task"),
    ("datasets", ["replay-check", "hopper-medium-replay", "--data-dir", "{root}/empty"],
     "not built"),
    ("datasets", ["replay-check", "hopper-medium-replay", "--totals-from", "-1"],
     "--totals-from"),
    ("datasets", ["record-sha256", "{root}/bad.json"], "not a JSON file"),
    ("datasets", ["record-sha256", "{root}/notlist.json", "--recipe-file", "{root}/afile"],
     "--recipe-file"),
    ("datasets", ["record-sha256", "{root}/notlist.json", "--recipe-file", "{root}/recipe.json"],
     "every row"),
    # toy
    ("toy", ["--out", "{root}/afile/sub", "--cache-dir", ""], "is a file"),
    ("toy", ["--cache-dir", ""], "--out"),
    ("toy", ["--out", "{root}/toy", "--seed", "x"], "invalid int"),
    ("toy", ["--out", "{root}/toy", "--cache-dir", "{root}/afile"], "--cache-dir"),
    # suite: its own flags, and each run's train command line before the first run starts
    ("suite", ["run", "--tasks", "hopper-mediocre", "--root", "{root}/suite"], "hopper-mediocre"),
    ("suite", SUITE + ["--variants", "q,best"], "--variants"),
    ("suite", SUITE + ["--seed-runs", "1,1"], "--seed-runs"),
    ("suite", SUITE + ["--seed-runs", "0", "--seeds", "2"], "--seed-runs"),
    ("suite", SUITE + ["--wall-budget", "nan"], "--wall-budget"),
    ("suite", SUITE + ["--root", "{root}/afile"], "existing file"),
    ("suite", SUITE + ["--profile", "huge"], "--profile"),
    ("suite", SUITE + ["--", "--override", "expectile=abc"], "expectile"),
    ("suite", SUITE + ["--", "--run-dir", "x"], "the suite sets"),
    ("suite", SUITE + ["--", "--dataset", "{root}/broken.hdf5"], "broken.hdf5"),
    ("suite", ["report", "--root", "{root}/empty"], "no finished runs"),
    # behaviour
    ("behaviour", ["hopper", "--out", "{root}/afile"], "existing file"),
    ("behaviour", ["humanoid", "--out", "{root}/beh"], "invalid choice"),
    ("behaviour", BEHAVIOUR + ["--lr", "nan"], "--lr"),
    ("behaviour", BEHAVIOUR + ["--hidden", "256", "0"], "--hidden"),
    ("behaviour", BEHAVIOUR + ["--discount", "1.5"], "--discount"),
    ("behaviour", ["hopper", "--out", "{root}/empty", "--finalize"], "no such file"),
    ("behaviour", BEHAVIOUR + ["--physics", "gym"], "needs --run-dir"),
    ("behaviour", BEHAVIOUR + ["--physics", "mujoco"], "invalid choice"),
    ("behaviour", BEHAVIOUR + ["--physics", "gym", "--run-dir", "{root}/afile"], "existing file"),
    ("behaviour", BEHAVIOUR + ["--physics", "gym", "--run-dir", "{root}/behrun"],
     "other settings"),
    ("behaviour", BEHAVIOUR + ["--plateau-frac", "0"], "--plateau-frac"),
    ("behaviour", BEHAVIOUR + ["--eval-every", "0"], "--eval-every"),
    ("behaviour", ["references", "{root}/empty", "v3"], "v1 or v2"),
    ("behaviour", BEHAVIOUR + ["--defer-scoring"], "--defer-scoring needs --run-dir"),
    ("behaviour", BEHAVIOUR + ["--eval-groups", "-1"], "--eval-groups"),
    ("behaviour", BEHAVIOUR + ["--eval-groups", "2"], "--eval-groups needs --run-dir"),
    ("behaviour", BEHAVIOUR + ["--eval-groups", "2000"], "exceeds --episode-length"),
    ("bench_sac", ["--configs", "128x32"], "NUM_ENVS:UPDATES_PER_ITER"),
    ("bench_sac", ["--configs", "0:32"], "--configs num_envs"),
    # gym_check, bench_physics
    ("gym_check", ["hopper", "--assets", "{root}/empty"], "no behaviour artefact"),
    ("gym_check", ["hopper", "--steps", "0"], "--steps"),
    ("gym_check", ["hopper", "--recipe", "v3"], "invalid choice"),
    ("bench_physics", ["--batch", "0"], "--batch"),
    ("bench_physics", ["--json-out", "{root}/run"], "is a folder"),
    # bench
    ("antmaze_expert", ["train", "--out", "{root}/run", "--num-envs", "0"], "--num-envs"),
    ("antmaze_expert", ["train", "--out", "{root}/run", "--lr", "nan"], "--lr"),
    ("antmaze_expert", ["evaluate", "--out", "{root}/run", "--noise", "-1"], "--noise"),
    ("antmaze_expert", ["evaluate", "--out", "{root}/run", "--assets", "{root}/none"], "--assets"),
    ("antmaze_expert", ["fly", "--out", "{root}/run"], "cmd"),
    ("bench_baselines", ["--seeds", "0"], "--seeds"),
    ("bench_baselines", ["--algos", "iql,foo"], "--algos"),
    ("bench_baselines", ["--profile", "nope"], "profile"),
    ("bench_baselines", ["--out", "{root}/run"], "folder"),
    ("bench", ["--seeds", "0"], "--seeds"),
    ("bench", ["--critic-pass", "fused"], "critic_pass"),
    ("bench", ["--mish-backward", "remat"], "mish_backward"),
    ("bench", ["--unroll", "x"], "--unroll"),
    ("bench", ["--variants", "q,x"], "--variants"),
    ("bench", ["--out", "{root}/run"], "is a folder"),
    ("bench", ["--precision", "bogus"], "--precision"),
    ("bench", ["--steps", "0"], "--steps"),
    # scaling, bench_grid_eval
    ("scaling", ["--devices", "a"], "--devices"),
    ("scaling", ["--devices", "1,99"], "--devices"),
    ("scaling", ["--env", "humanoid"], "humanoid"),
    ("scaling", ["--pairs", "0"], "--pairs"),
    ("bench_grid_eval", ["--seeds", "1,x"], "--seeds"),
    ("bench_grid_eval", ["--env", "humanoid", "--out", "{root}/bge"], "humanoid"),
]


def _ids():
    return [f"{i:02d}-{cli}-{' '.join(a for a in argv if '{root}' not in a)[:40]}"
            for i, (cli, argv, _) in enumerate(CASES)]


def test_the_sweep_covers_every_cli_and_enough_cases():
    assert {c for c, _, _ in CASES} == set(CLIS)
    assert len({(c, tuple(a)) for c, a, _ in CASES}) == len(CASES) >= 30


@pytest.mark.parametrize("cli, argv, needle", CASES, ids=_ids())
def test_bad_input_is_one_line_exit_2_and_touches_nothing(cli, argv, needle, root, capsys,
                                                          backend_compiles, monkeypatch):
    monkeypatch.setenv("QGDP_DATA_DIR", str(root / "data_cache"))
    argv = [a.replace("{root}", str(root)) for a in argv]
    before = _snapshot(root)
    with backend_compiles() as compiles:
        rc = CLIS[cli].main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and err.endswith("\n"), err
    assert lines[0].startswith("error: ") and "Traceback" not in err
    assert needle in lines[0], lines[0]
    assert _snapshot(root) == before  # nothing written, replaced or created
    # refused before any XLA compile (a sound file's dims are checked against the eval env,
    # which is built for that)
    assert not compiles or "wrong_dims" in argv[-1]


def test_the_earlier_runs_config_survives_a_refused_dataset(root, capsys):
    """The issue's case: a broken hdf5 with an existing --run-dir used to leave that run's
    config.json describing the failed run."""
    rc = train.main(TRAIN[:-1] + [str(root / "run"), "--dataset", str(root / "broken.hdf5")])
    assert rc == 2
    assert (root / "run" / "config.json").read_text() == '{"task": "an earlier run"}\n'
    assert str(root / "broken.hdf5") in capsys.readouterr().err


def test_writability_is_found_by_creating_a_file(tmp_path):
    assert writable_dir(str(tmp_path)) and os.listdir(tmp_path) == []  # the probe is removed
    (tmp_path / "f").write_text("x")
    assert not writable_dir(str(tmp_path / "f"))
    assert not writable_dir(str(tmp_path / "missing"))
    assert output_dir(str(tmp_path / "new" / "deeper"), "--out") == str(tmp_path / "new" / "deeper")
    assert not (tmp_path / "new").exists()  # checked, not created


def test_a_folder_that_takes_no_files_is_refused_although_os_access_says_yes(capsys):
    """As root, os.access(W_OK) is true for folders where creating a file fails (/sys here)."""
    if not (os.path.isdir("/sys") and os.access("/sys", os.W_OK)) or writable_dir("/sys"):
        pytest.skip("needs a folder that os.access calls writable and that takes no file")
    with pytest.raises(UserError, match="cannot create files in /sys"):
        output_dir("/sys/qgdp-run", "--run-dir")
    assert train.main(TRAIN[:-1] + ["/sys/qgdp-run"]) == 2
    assert "--run-dir /sys/qgdp-run: cannot create files" in capsys.readouterr().err
