import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qgdp_jax import envs
from qgdp_jax.data import behaviour_sac as sac
from qgdp_jax.data import generated as datasets
from experiments import datasets as cli

ENV = "halfcheetah"
KW = dict(transitions=200, num_envs=2, episode_length=30, recipe="v1")  # v1: brax physics


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    """A fake behaviour artefact (random 256x256 actors) laid out like the committed ones."""
    d = tmp_path_factory.mktemp("assets")
    spec = envs.env_spec(ENV)
    actor = sac.Actor(spec.action_dim, (256, 256))
    snaps = [sac.params_to_numpy(actor.init(jax.random.PRNGKey(i), jnp.zeros((1, spec.obs_dim))))
             for i in range(3)]
    np.savez_compressed(d / f"{ENV}_policies.npz", snap_steps=np.array([100, 200, 300]),
                        snap_eval=np.array([0.0, 1.0, 3.0]), medium_index=np.int64(1),
                        expert_index=np.int64(2), num_envs=np.int64(2), warmup_steps=np.int64(100),
                        hidden=np.array([256, 256]),
                        **{f"actor/{k}": np.stack([s[k] for s in snaps]) for k in snaps[0]})
    return str(d)


@pytest.mark.long
def test_build_load_verify_and_determinism(tmp_path, assets):
    root = str(tmp_path)
    path = datasets.build(f"{ENV}-random", 0, root, assets=assets, **KW)
    raw = datasets.load_arrays(f"{ENV}-random", 0, root, assets=assets, **KW)
    assert raw["observations"].shape == (200, envs.env_spec(ENV).obs_dim)
    # halfcheetah never terminates: every episode is a 30-step timeout, streams end cut at 100
    assert not raw["terminals"].any()
    np.testing.assert_array_equal(np.flatnonzero(raw["timeouts"]),
                                  [29, 59, 89, 99, 129, 159, 189, 199])
    # within an episode next_observations[i] == observations[i+1]
    np.testing.assert_array_equal(raw["next_observations"][:29], raw["observations"][1:30])
    assert np.abs(raw["actions"]).max() <= 1.0
    ds, ends = datasets.load(f"{ENV}-random", 0, root, assets=assets, **KW)
    assert ds.size == 200 and int(ends.sum()) == 8
    st = datasets.stats(f"{ENV}-random", raw, episode_length=30, recipe="v1")
    assert st["transitions"] == 200 and st["episodes"] == 8
    assert st["complete_episodes"] == 6  # the 10-step stream ends are not complete episodes
    info = datasets.info(f"{ENV}-random", 0, root, assets=assets, **KW)
    assert info["complete_episodes"] == 6 and len(info["sha256"]) == 64
    digest = datasets.verify(path)
    prov = datasets.provenance(f"{ENV}-random", 0, root, recipe="v1")
    assert prov["sha256"] == digest == info["sha256"] and prov["built_on"] == "cpu:0"
    assert prov["build_seconds"] > 0
    assert prov["recipe"]["num_envs"] == 2 and prov["recipe"]["task"] == f"{ENV}-random"
    # same seed -> identical bytes; another seed -> different data
    datasets.build(f"{ENV}-random", 0, root, assets=assets, force=True, **KW)
    assert datasets.verify(path) == digest
    p1 = datasets.build(f"{ENV}-random", 1, root, assets=assets, **KW)
    assert datasets.verify(p1) != digest

    # policy datasets from the artefact; medium-replay follows its snapshot plan
    med = datasets.load_arrays(f"{ENV}-medium", 0, root, assets=assets, **KW)
    assert med["observations"].shape[0] == 200
    rep = datasets.load_arrays(f"{ENV}-medium-replay", 0, root, assets=assets, **KW)
    assert rep["observations"].shape[0] == 200  # snap_steps[medium_index] transitions
    me = datasets.load_arrays(f"{ENV}-medium-expert", 0, root, assets=assets, **KW)
    np.testing.assert_array_equal(me["observations"][:200], med["observations"])
    assert me["observations"].shape[0] == 400
    # the join's build time includes the expert half it had to build first
    me_prov = datasets.provenance(f"{ENV}-medium-expert", 0, root, recipe="v1")
    expert_prov = datasets.provenance(f"{ENV}-expert", 0, root, recipe="v1")
    assert me_prov["build_seconds"] >= expert_prov["build_seconds"] > 0

    # corrupt one byte -> sha256 mismatch on load
    with open(path, "r+b") as f:
        f.seek(os.path.getsize(path) // 2)
        b = f.read(1)
        f.seek(-1, 1)
        f.write(bytes([b[0] ^ 0xFF]))
    with pytest.raises(datasets.DatasetIntegrityError, match="sha256 mismatch"):
        datasets.load_arrays(f"{ENV}-random", 0, root, assets=assets, **KW)
    # a cache built with other settings is refused, not silently used
    with pytest.raises(datasets.DatasetIntegrityError, match="transitions"):
        datasets.load_arrays(f"{ENV}-medium", 0, root, assets=assets,
                             **dict(KW, transitions=400))
    # a cache built from another (say, an older release's) artefact is refused with the command
    # that rebuilds it
    other = tmp_path / "other_assets"
    other.mkdir()
    z = dict(np.load(os.path.join(assets, f"{ENV}_policies.npz")))
    z["snap_eval"] = z["snap_eval"] + 1.0
    np.savez_compressed(other / f"{ENV}_policies.npz", **z)
    with pytest.raises(datasets.DatasetIntegrityError, match=f"build {ENV}-medium --force"):
        datasets.load_arrays(f"{ENV}-medium", 0, root, assets=str(other), **KW)


def test_cli_errors_are_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("QGDP_DATA_DIR", str(tmp_path))
    assert cli.main(["info", "hopper-medium", "--no-build"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "experiments.datasets build" in err
    assert cli.main(["info", "humanoid-medium"]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert cli.main(["info", "--d4rl", str(tmp_path / "hopper_medium-v2.hdf5")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "wget" in err


def test_cli_info_json_on_d4rl_file(tmp_path, capsys):
    from qgdp_jax.data import d4rl_io
    n = 10
    raw = dict(observations=np.zeros((n, 3)), actions=np.zeros((n, 2)), rewards=np.arange(n),
               next_observations=np.ones((n, 3)), terminals=np.eye(n)[4],
               timeouts=np.eye(n)[9])
    path = str(tmp_path / "hopper_medium-v2.hdf5")
    d4rl_io.write_d4rl_hdf5(path, raw)
    assert cli.main(["info", "--d4rl", path]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["transitions"] == 10 and out["episodes"] == 2
    assert out["max_return"] == sum(range(5, 10)) and out["min_return"] == sum(range(5))


def test_a_failed_dataset_write_keeps_the_earlier_file_and_its_sidecars(tmp_path, monkeypatch):
    """datasets._write writes the hdf5 to a temporary path and renames it once its sha256 is
    taken: a write that fails midway (here, after the file is half written) leaves the earlier
    file, its .sha256 and .build.json as they were, and no temporary file."""
    from qgdp_jax.data import d4rl_io
    path = str(tmp_path / "sub" / "hopper-random-seed0.hdf5")
    n = 6
    arrays = dict(observations=np.zeros((n, 11)), actions=np.zeros((n, 3)), rewards=np.ones(n),
                  next_observations=np.zeros((n, 11)), terminals=np.zeros(n),
                  timeouts=np.eye(n)[-1])
    datasets._write(path, arrays, dict(task="hopper-random", seed=0, seconds=1.5, device="cpu:0"))
    digest = datasets.verify(path)
    before = {s: open(path + s, "rb").read() for s in ("", ".sha256", ".build.json")}
    assert json.loads(before[".build.json"]) == {"seconds": 1.5, "device": "cpu:0"}

    real = d4rl_io.write_d4rl_hdf5

    def half_then_fail(p, arrs, attrs=None):
        real(p, {"observations": arrs["observations"]}, attrs)
        raise OSError("disk full")

    monkeypatch.setattr(d4rl_io, "write_d4rl_hdf5", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        datasets._write(path, dict(arrays, rewards=np.zeros(n)),
                        dict(task="hopper-random", seed=0, seconds=9.0, device="cuda:0"))
    assert {s: open(path + s, "rb").read() for s in before} == before
    assert datasets.verify(path) == digest
    assert sorted(os.listdir(tmp_path / "sub")) == sorted(
        os.path.basename(path + s) for s in before)
    monkeypatch.undo()
    # a write that ends replaces all three
    datasets._write(path, dict(arrays, rewards=np.zeros(n)),
                    dict(task="hopper-random", seed=0, seconds=9.0, device="cuda:0"))
    assert datasets.verify(path) != digest
    assert json.load(open(path + ".build.json"))["device"] == "cuda:0"
