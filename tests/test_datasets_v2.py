"""Recipe v2 (issue 70): reduced builds, Minari on disk, the committed-sha256 refusal, v1 and
v2 side by side, the CPU ISA pin, resumable behaviour SAC and its plateau criterion.

The build pipeline is exercised on a cheap stand-in for the physics (``_ToyEnv``, same obs and
action sizes as hopper, random terminations) so these tests compile in seconds; the Gymnasium
physics itself is checked by ``test_policy_returns_in_gymnasium_and_the_port`` and
tests/test_gym_mjx.py."""

import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from experiments import datasets as cli
from experiments.common import UserError
from qgdp_jax.data import d4rl_io
from qgdp_jax.data import generated as datasets
from qgdp_jax.data import minari_io
from qgdp_jax.data import recipes
from qgdp_jax.data import behaviour_sac as sac

ENV = "hopper"
KW = dict(transitions=200, num_envs=2, episode_length=30)


class _ToyEnv:
    """hopper-sized (11 obs, 3 actions) linear system; terminates when |obs[0]| > 0.3, with
    D4RL episode semantics (``terminal``/``truncation``/``steps``) like the real envs."""

    def __init__(self, episode_length):
        self.episode_length = episode_length

    def reset(self, rng):
        obs = 0.05 * jax.random.normal(rng, (11,))
        z = jnp.zeros(())
        return State(pipeline_state=None, obs=obs, reward=z, done=z, metrics={},
                     info={"steps": z, "truncation": z, "terminal": z})

    def step(self, s, a):
        obs = 0.95 * s.obs + 0.1 * jnp.concatenate([a, a, a, a[:2]])
        terminal = (jnp.abs(obs[0]) > 0.3).astype(jnp.float32)
        steps = s.info["steps"] + 1
        cut = (steps >= self.episode_length).astype(jnp.float32)
        return s.replace(obs=obs, reward=a[0] - jnp.abs(obs).sum() * 0.1,
                         done=jnp.maximum(terminal, cut),
                         info={"steps": steps, "terminal": terminal,
                               "truncation": cut * (1.0 - terminal)})


@pytest.fixture
def toy_physics(monkeypatch):
    datasets._rollout_fn.cache_clear()
    monkeypatch.setattr(datasets, "make_physics_env", lambda name, ep, physics="brax": _ToyEnv(ep))
    yield
    datasets._rollout_fn.cache_clear()


@pytest.fixture(scope="module")
def assets(tmp_path_factory):
    """A fake behaviour artefact (random 16x16 actors), laid out like the committed ones;
    medium-replay = 100 random steps, then snapshots 0 and 1 for 100 steps each, 2 streams."""
    d = tmp_path_factory.mktemp("assets")
    actor = sac.Actor(3, (16, 16))
    snaps = [sac.params_to_numpy(actor.init(jax.random.PRNGKey(i), jnp.zeros((1, 11))))
             for i in range(3)]
    np.savez_compressed(d / f"{ENV}_policies.npz", snap_steps=np.array([200, 400, 600]),
                        snap_eval=np.array([0.0, 1.0, 3.0]), medium_index=np.int64(2),
                        expert_index=np.int64(2), num_envs=np.int64(2),
                        warmup_steps=np.int64(200), hidden=np.array([16, 16]),
                        **{f"actor/{k}": np.stack([s[k] for s in snaps]) for k in snaps[0]})
    return str(d)


def test_rollout_segments_of_any_length_carry_episodes_across_segments(toy_physics):
    """Segments of 13 and 37 steps per stream (no multiple of CHUNK = 50; a v2 medium-replay
    interval is 104 steps per stream at 128 streams) give 50 rows per stream, and the
    episodes run on across the boundary: every time limit falls exactly 20 steps after the
    stream's previous episode end, and the stream's last row ends an episode."""
    out = datasets.rollout_segments(ENV, [(None, 13), (None, 37)], 2, jax.random.PRNGKey(0),
                                    episode_length=20, physics="gym")
    assert out["observations"].shape == (2 * 50, 11)
    for stream in range(2):
        term = out["terminals"][stream * 50:(stream + 1) * 50]
        tout = out["timeouts"][stream * 50:(stream + 1) * 50]
        ends = np.flatnonzero(term | tout)
        assert ends[-1] == 49
        starts = np.r_[0, ends[:-1] + 1]
        for st, e in zip(starts[:-1], ends[:-1]):   # all but the stream's cut-off last one
            assert term[e] or (tout[e] and e - st + 1 == 20)
        assert any(st <= 12 < e for st, e in zip(starts, ends))   # one spans the boundary


def _episodes(raw):
    return minari_io.episode_slices(raw["terminals"], raw["timeouts"])


def _replay_envs(monkeypatch, n):
    """The v2 recipe with ENV's medium-replay regenerated on ``n`` streams."""
    table = recipes.load_recipe("v2")
    table["envs"][ENV]["medium_replay_num_envs"] = n
    monkeypatch.setattr(recipes, "load_recipe", lambda recipe: json.loads(json.dumps(table)))


def test_v2_reduced_build_sizes_episodes_minari_round_trip(tmp_path, assets, toy_physics,
                                                             monkeypatch):
    root = str(tmp_path)
    _replay_envs(monkeypatch, 2)  # the artefact's training streams
    kw = dict(KW, assets=assets, recipe="v2")
    rnd = datasets.load_arrays(f"{ENV}-random", 0, root, **kw)
    assert rnd["observations"].shape == (200, 11) and rnd["actions"].shape == (200, 3)
    # each of the 2 streams (100 steps) ends flagged: the unfinished episode is a timeout
    assert rnd["timeouts"][99] or rnd["terminals"][99]
    assert not (rnd["terminals"] & rnd["timeouts"]).any()
    for a, b in _episodes(rnd):
        np.testing.assert_array_equal(rnd["next_observations"][a:b - 1],
                                      rnd["observations"][a + 1:b])
    # medium-replay: 300 steps per stream from the plan, only complete episodes kept
    rep = datasets.load_arrays(f"{ENV}-medium-replay", 0, root, **kw)
    eps = _episodes(rep)
    assert 0 < len(rep["rewards"]) <= 600 and len(eps) > 2
    for a, b in eps:
        assert rep["terminals"][b - 1] or (b - a == KW["episode_length"]
                                           and rep["timeouts"][b - 1])
    side = datasets._sidecar_v2(f"{ENV}-medium-replay", 0, root)
    assert len(side["stream_rows"]) == 2 and sum(side["stream_rows"]) == len(rep["rewards"])
    # regenerated returns per snapshot interval beside the training curve's
    curve = str(tmp_path / "curve.json")
    json.dump({"curve": [{"train_return": float(i), "train_episodes": i} for i in range(3)]},
              open(curve, "w"))
    rows = datasets.replay_vs_curve(f"{ENV}-medium-replay", 0, root, curve, assets)
    assert [(r["from_env_step"], r["to_env_step"], r["policy"]) for r in rows] == [
        (0, 200, "uniform"), (200, 400, "snapshot 0"), (400, 600, "snapshot 1")]
    assert sum(r["replay_episodes"] for r in rows) == len(eps)
    assert [r["train_return"] for r in rows] == [0.0, 1.0, 2.0]
    me = datasets.load_arrays(f"{ENV}-medium-expert", 0, root, **kw)
    med = datasets.load_arrays(f"{ENV}-medium", 0, root, **kw)
    assert len(me["rewards"]) == 400
    np.testing.assert_array_equal(me["observations"][:200], med["observations"])

    # Minari's own API reads the cache's Minari root: same episodes, same bytes
    import minari
    monkeypatch.setenv("MINARI_DATASETS_PATH", datasets.minari_root(root))
    ds = minari.load_dataset(datasets.minari_id(f"{ENV}-medium-replay"))
    assert ds.total_episodes == len(eps) and ds.total_steps == len(rep["rewards"])
    assert ds.spec.env_spec.id == "Hopper-v5"
    for ep, (a, b) in zip(ds.iterate_episodes(), eps):
        np.testing.assert_array_equal(ep.observations[:-1], rep["observations"][a:b])
        np.testing.assert_array_equal(ep.observations[-1], rep["next_observations"][b - 1])
        np.testing.assert_array_equal(ep.actions, rep["actions"][a:b])
        np.testing.assert_array_equal(ep.rewards, rep["rewards"][a:b])
        np.testing.assert_array_equal(ep.terminations, rep["terminals"][a:b])
        np.testing.assert_array_equal(ep.truncations, rep["timeouts"][a:b])
    dsm, ends = d4rl_io.load_minari(datasets.minari_id(f"{ENV}-medium-replay"))
    assert dsm.size == len(rep["rewards"]) and int(ends.sum()) == len(eps)

    info = datasets.info(f"{ENV}-medium-replay", 0, root, **kw)
    assert info["recipe"] == "v2" and info["minari_id"] == "mjx/hopper/medium-replay-v2"
    assert info["sha256"] == recipes.content_sha256(rep) and info["recipe_check"] == "unrecorded"
    assert info["complete_episodes"] == info["episodes"] == len(eps)
    assert info["meets_d4rl_size"] is False and info["d4rl_size_min"] == 400_000
    assert info["host_cpu"] == recipes.host_cpu() and " family " in info["host_cpu"]
    # same seed, same bytes; another seed, other data
    again = datasets.build(f"{ENV}-medium-replay", 0, root, force=True, **kw)
    assert datasets.provenance(f"{ENV}-medium-replay", 0, root, "v2")["sha256"] == info["sha256"]
    assert os.path.basename(again) == "medium-replay-v2"
    other = datasets.load_arrays(f"{ENV}-medium-replay", 1, root, **kw)
    assert recipes.content_sha256(other) != info["sha256"]

    # D4RL export of a v2 set reads back equal through the D4RL loader
    out = str(tmp_path / "hopper_medium_replay-v2.hdf5")
    datasets.export_d4rl(f"{ENV}-medium-replay", out, 0, root, "v2", assets=assets, **KW)
    raw = d4rl_io.read_d4rl_hdf5(out)
    for k in recipes.CONTENT_KEYS:
        np.testing.assert_array_equal(raw[k], rep[k])


def test_an_interrupted_v2_build_goes_on_to_the_same_bytes(tmp_path, assets, toy_physics,
                                                          monkeypatch):
    """A medium-replay build (random steps, then two snapshots: 3 chunks on the recipe's 128
    streams) interrupted after its 1st and, resumed, after its 2nd chunk goes on from its
    saves (never rolling a chunk twice) and ends with the content sha256 of an uncut build;
    its partial folder is gone after, and its record says from which env step it went on (an
    uncut build: 0). A partial saved under another tag is not used."""
    kw = dict(KW, assets=assets, recipe="v2")
    task = f"{ENV}-medium-replay"
    datasets.build(task, 0, str(tmp_path / "whole"), **kw)
    whole = datasets.provenance(task, 0, str(tmp_path / "whole"), "v2")["sha256"]
    root = str(tmp_path / "cut")
    rolled = []

    def dying_at(stop):
        def make(verbose, line, every=0):
            def progress(done, total):
                rolled.append(done)
                if done == stop:
                    raise KeyboardInterrupt
            return progress
        return make
    for stop in (1, 2):
        monkeypatch.setattr(datasets, "_progress", dying_at(stop))
        with pytest.raises(KeyboardInterrupt):
            datasets.build(task, 0, root, **kw)
        part = datasets.partial_path(task, 0, root)
        assert int(np.load(os.path.join(part, "state.npz"))["done"]) == stop
    assert sorted(f for f in os.listdir(part) if f.startswith("part_")) == [
        "part_000000001.npz", "part_000000002.npz"]
    monkeypatch.setattr(datasets, "_progress", dying_at(-1))
    datasets.build(task, 0, root, **kw)
    assert rolled == [1, 2, 3]   # each chunk (a step per stream here) rolled once
    prov = datasets.provenance(task, 0, root, "v2")
    assert prov["sha256"] == whole
    assert prov["resumed_from_env_steps"] == 2 * 128   # the 2nd save: 2 steps x 128 streams
    assert datasets.provenance(task, 0, str(tmp_path / "whole"), "v2")[
        "resumed_from_env_steps"] == 0
    assert not os.path.exists(part)
    # a partial of another build (its tag) is removed, not resumed
    monkeypatch.setattr(datasets, "_progress", dying_at(2))
    with pytest.raises(KeyboardInterrupt):
        datasets.build(task, 0, root, force=True, **kw)
    like = {"x": jnp.zeros(2)}
    assert datasets._read_partial(part, "another build", like) is None
    assert not os.path.exists(part)


def test_rollout_saved_periodically_survives_a_crash(tmp_path, toy_physics):
    """With save_every_s=0 the rollout saves after every chunk: a crash that is no interrupt
    (nothing saved at the crash) loses only the chunk in flight, and the resumed rollout
    returns the uncut one's arrays exactly."""
    segs, key = [(None, 1), (None, 2), (None, 1)], jax.random.PRNGKey(5)
    kw = dict(episode_length=30, physics="gym")
    whole = datasets.rollout_segments(ENV, segs, 2, key, **kw)
    part = str(tmp_path / "partial")

    def crash_at(stop):
        def progress(done, total):
            if done == stop:
                raise RuntimeError("crash")
        return progress
    with pytest.raises(RuntimeError):
        datasets.rollout_segments(ENV, segs, 2, key, progress=crash_at(3), partial=part,
                                  tag="t", save_every_s=0.0, **kw)
    assert int(np.load(os.path.join(part, "state.npz"))["done"]) == 1
    got = datasets.rollout_segments(ENV, segs, 2, key, partial=part, tag="t", **kw)
    assert got.keys() == whole.keys()
    for k in whole:
        np.testing.assert_array_equal(got[k], whole[k])


def test_v2_build_that_misses_the_committed_sha256_is_refused(tmp_path, assets, toy_physics,
                                                                monkeypatch, capsys):
    root = str(tmp_path)
    kw = dict(KW, assets=assets, recipe="v2")
    folder = datasets.build(f"{ENV}-random", 0, root, **kw)
    digest = datasets.provenance(f"{ENV}-random", 0, root, "v2")["sha256"]
    table = recipes.load_recipe("v2")
    key = f"{recipes.platform_key()}/2envs"

    def committed(value, episode_length=KW["episode_length"]):
        """A recipe of this test's build size that commits ``value`` for it."""
        t = json.loads(json.dumps(table))
        t["sha256"] = {f"{ENV}-random-seed0": {key: value}}
        t.update(transitions=KW["transitions"], episode_length=episode_length)
        monkeypatch.setattr(recipes, "load_recipe", lambda r: t)
        return t

    # info checks a cached set against the recipe as it is now, not as it was at the build:
    # built while the recipe had no digest for it, then the digest recorded
    committed(digest)["sha256"] = {}
    datasets.build(f"{ENV}-random", 0, root, force=True, **kw)
    assert datasets.info(f"{ENV}-random", 0, root, **kw)["recipe_check"] == "unrecorded"
    committed(digest)
    got = datasets.info(f"{ENV}-random", 0, root, **kw)
    assert (got["recipe_check"], got["recipe_check_at_build"]) == ("match", "unrecorded")
    prov = datasets.provenance(f"{ENV}-random", 0, root, "v2")   # what a run's summary records
    assert (prov["recipe_check"], prov["recipe_check_at_build"]) == ("match", "unrecorded")
    committed("f" * 64)
    assert datasets.info(f"{ENV}-random", 0, root, **kw)["recipe_check"] == "mismatch"
    committed(digest)   # the committed digest is reproduced: accepted, marked as a match
    datasets.build(f"{ENV}-random", 0, root, force=True, **kw)
    assert datasets.provenance(f"{ENV}-random", 0, root, "v2")["recipe_check"] == "match"
    before = {n: open(os.path.join(dp, n), "rb").read()
              for dp, _, names in os.walk(folder) for n in names}
    committed("0" * 64)  # a recipe this build does not reproduce
    with pytest.raises(recipes.RecipeMismatchError, match="does not reproduce the committed"):
        datasets.build(f"{ENV}-random", 0, root, force=True, **kw)
    after = {n: open(os.path.join(dp, n), "rb").read()
             for dp, _, names in os.walk(folder) for n in names}
    assert after == before  # nothing was written
    # a build of another size than the recipe's is not compared with its digests (the same
    # stream layout, other data): built, unrecorded, under a layout of its own
    t = committed("0" * 64)
    t["transitions"] = 1_000_000
    datasets.build(f"{ENV}-random", 0, root, force=True, **kw)
    side = datasets.provenance(f"{ENV}-random", 0, root, "v2")
    assert side["recipe_check_at_build"] == "unrecorded" and side["layout"] == "2envs-custom"
    committed("0" * 64, episode_length=1000)
    monkeypatch.setenv("QGDP_DATA_DIR", root)
    monkeypatch.setattr(datasets, "default_num_envs", lambda: 2)
    argv = ["build", f"{ENV}-random", "--recipe", "v2", "--force", "--transitions", "200"]
    monkeypatch.setattr(datasets, "artefact_path", lambda e, a=None, r=None: os.path.join(
        assets, f"{e}_policies.npz"))
    # the CLI builds with the default 1000-step episodes; refusal is one line, exit 2
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and "--accept-sha256-mismatch" in err
    assert cli.main(argv + ["--accept-sha256-mismatch"]) == 0
    side = datasets.provenance(f"{ENV}-random", 0, root, "v2")
    assert (side["recipe_check_at_build"], side["recipe_check"]) == ("accepted-mismatch",
                                                                     "mismatch")
    # info of one task writes its --json-out too (a list of one row, as for several tasks)
    out = str(tmp_path / "one.json")
    assert cli.main(["info", f"{ENV}-random", "--recipe", "v2", "--no-build",
                     "--transitions", "200", "--json-out", out]) == 0
    rows = json.load(open(out))
    assert [r["task"] for r in rows] == [f"{ENV}-random"] and rows[0]["recipe"] == "v2"
    # info that builds shows the build's progress on stderr; stdout stays one JSON document
    capsys.readouterr()
    monkeypatch.setenv("QGDP_DATA_DIR", str(tmp_path / "fresh"))
    assert cli.main(["info", f"{ENV}-random", "--recipe", "v2", "--transitions", "200",
                     "--accept-sha256-mismatch"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["task"] == f"{ENV}-random"
    assert f"{ENV}-random (v2): 200/200 env steps" in cap.err


def test_v1_and_v2_both_build_and_load(tmp_path, assets, toy_physics):
    root = str(tmp_path)
    v1 = datasets.build(f"{ENV}-random", 0, root, assets=assets, recipe="v1", **KW)
    v2 = datasets.build(f"{ENV}-random", 0, root, assets=assets, **KW)   # the default
    assert v1.endswith("hopper-random-seed0.hdf5") and os.path.isfile(v1)
    assert os.path.isfile(minari_io.data_file(v2)) and v2.endswith("random-v2")
    ds1, e1 = datasets.load(f"{ENV}-random", 0, root, assets=assets, recipe="v1", **KW)
    ds2, e2 = datasets.load(f"{ENV}-random", 0, root, assets=assets, **KW)
    assert ds1.size == ds2.size == 200 and ds1.observations.shape == ds2.observations.shape
    assert datasets.info(f"{ENV}-random", 0, root, assets=assets, recipe="v1",
                         **KW)["recipe"] == "v1"
    assert datasets.info(f"{ENV}-random", 0, root, assets=assets, **KW)["recipe"] == "v2"
    assert recipes.DEFAULT_RECIPE == "v2"
    # v1 exports to Minari (spaces only) and reads back equal
    folder = datasets.export_minari(f"{ENV}-random", 0, root, assets=assets, **KW)
    back = minari_io.read_minari_arrays(folder)
    raw = datasets.load_arrays(f"{ENV}-random", 0, root, assets=assets, recipe="v1", **KW)
    for k in recipes.CONTENT_KEYS:
        np.testing.assert_array_equal(back[k], raw[k])
    with pytest.raises(datasets.DataError, match="unknown dataset recipe"):
        datasets.load(f"{ENV}-random", 0, root, recipe="v3")


def test_record_sha256_writes_the_recipe_and_refuses_to_change_a_digest(tmp_path, capsys):
    path = str(tmp_path / "v2.json")
    with open(recipes.recipe_path("v2")) as f:
        open(path, "w").write(f.read())
    row = dict(task="hopper-random", seed=7,   # a seed no committed digest names
               recipe="v2", platform="cpu-AVX2",
               layout="100envs", sha256="ab" * 32)
    json.dump([row], open(tmp_path / "info.json", "w"))
    before = json.load(open(path))["sha256"]
    assert cli.main(["record-sha256", str(tmp_path / "info.json"), "--recipe-file", path]) == 0
    table = json.load(open(path))
    assert table["sha256"] == dict(before, **{"hopper-random-seed7":
                                              {"cpu-AVX2/100envs": "ab" * 32}})
    assert recipes.committed_sha256(table, "hopper-random", 7, "cpu-AVX2", "100envs") == "ab" * 32
    assert recipes.check_committed(table, "hopper-random", 7, "cpu-AVX2", "100envs",
                                   "ab" * 32) == "match"
    assert recipes.check_committed(table, "hopper-random", 7, "gpu-H100", "1000envs",
                                   "cd" * 32) == "unrecorded"
    json.dump([dict(row, sha256="cd" * 32)], open(tmp_path / "info.json", "w"))
    assert cli.main(["record-sha256", str(tmp_path / "info.json"), "--recipe-file", path]) == 2
    assert "already commits" in capsys.readouterr().err
    assert json.load(open(path)) == table
    for platform, layout in (("cpu-native", "100envs"), ("gpu-NVIDIA_H100-nondeterministic",
                                                         "1000envs"), ("cpu-AVX2", "2envs-custom")):
        json.dump([dict(row, seed=8, platform=platform, layout=layout)],
                  open(tmp_path / "info.json", "w"))
        assert cli.main(["record-sha256", str(tmp_path / "info.json"),
                         "--recipe-file", path]) == 2
        assert "not reproducible by another build" in capsys.readouterr().err
        assert json.load(open(path)) == table


def test_content_sha256_and_isa_cap_parsing(monkeypatch):
    raw = dict(observations=np.zeros((3, 2)), actions=np.zeros((3, 1)), rewards=np.arange(3.0),
               next_observations=np.ones((3, 2)), terminals=np.array([0, 0, 1]),
               timeouts=np.zeros(3))
    d = recipes.content_sha256(raw)
    assert d == recipes.content_sha256({k: np.asarray(v, np.float32) for k, v in raw.items()})
    raw2 = dict(raw, rewards=np.array([0.0, 1.0, 2.5]))
    assert recipes.content_sha256(raw2) != d
    assert recipes.isa_cap("--foo=1 --xla_cpu_max_isa=avx2") == "AVX2"
    assert recipes.isa_cap("--foo=1") is None
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_max_isa=SSE4_2")
    assert recipes.pin_cpu_isa() == "SSE4_2"  # an explicit cap wins
    assert recipes.gpu_deterministic("--xla_gpu_deterministic_ops=true")
    assert recipes.gpu_deterministic("--xla_gpu_deterministic_ops")
    assert not recipes.gpu_deterministic("--xla_gpu_deterministic_ops=true "
                                         "--xla_gpu_deterministic_ops=false")  # the last wins
    assert not recipes.gpu_deterministic("--xla_cpu_max_isa=AVX2")
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=false")
    assert recipes.pin_gpu_determinism() is False  # an explicit choice wins, even after JAX


def test_cpu_class_names_on_constructed_cpuinfo(monkeypatch):
    monkeypatch.setattr(recipes, "_cpu_fields", lambda: {
        "model name": "Intel(R) Xeon(R) Processor", "cpu family": "6", "model": "143",
        "flags": "fpu sse4_2 avx avx2 fma avx512f avx512bw"})
    assert recipes.cpu_tag() == "Intel_R_Xeon_R_Processor-f6m143"
    assert recipes.host_cpu() == "Intel(R) Xeon(R) Processor, family 6 model 143, avx512f"
    monkeypatch.setattr(recipes, "_cpu_fields", lambda: {
        "model name": "AMD EPYC 7B13", "cpu family": "25", "model": "1", "flags": "avx2 fma"})
    assert recipes.cpu_tag() == "AMD_EPYC_7B13-f25m1"
    assert recipes.host_cpu().endswith("family 25 model 1, no avx512f")


def test_pin_cpu_isa_sets_the_flag_before_jax_starts():
    code = ("import os; os.environ.pop('XLA_FLAGS', None)\n"
            "from qgdp_jax.data import recipes\n"
            "print(recipes.pin_cpu_isa(), recipes.pin_gpu_determinism(), os.environ['XLA_FLAGS'])\n"
            "import jax; jax.numpy.ones(1).block_until_ready()\n"
            "print(recipes.platform_key())\n"
            "os.environ.pop('XLA_FLAGS')\n"
            "try:\n    recipes.pin_cpu_isa()\nexcept RuntimeError as e:\n    print('late', e)\n"
            "try:\n    recipes.pin_gpu_determinism()\nexcept RuntimeError as e:\n"
            "    print('late', e)\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                         timeout=300).stdout.splitlines()
    assert out[0] == "AVX2 True --xla_cpu_max_isa=AVX2 --xla_gpu_deterministic_ops=true"
    assert out[1] == f"cpu-AVX2-{recipes.cpu_tag()}"
    assert out[2].startswith("late pin_cpu_isa: JAX is already initialised")
    assert out[3].startswith("late pin_gpu_determinism: JAX is already initialised")


# ----------------------------------------------------------------------------- behaviour SAC

def test_plateau_criterion_on_constructed_curves():
    steps = np.arange(1, 11) * 100_000
    rising = np.linspace(100, 1000, 10)
    flat = np.r_[np.linspace(100, 1000, 5), np.full(5, 1000.0) + [0, 5, -5, 3, 2]]
    assert not sac.plateau(steps, rising)["reached"]
    pl = sac.plateau(steps, flat)
    # last 3 evals (1003, 1000, 1002.5 -> mean 1001.67) vs the 3 at or before 800k (1000, 1005, 995)
    assert pl["reached"] and pl["then"] == pytest.approx(1000.0) and pl["now"] == pytest.approx(
        (995 + 1003 + 1002) / 3)
    assert not sac.plateau(steps[:4], flat[:4])["reached"]  # too few evaluations
    # a gain of 50 on a return of 1050 (4.76%): not a plateau at tol 50/1050, one at 0.0477
    r = np.full(10, 1000.0)
    r[8:] = 1050.0
    assert sac.plateau(steps, r, window=2)["gain"] == pytest.approx(50.0)
    assert not sac.plateau(steps, r, tol=50 / 1050, window=2)["reached"]
    assert sac.plateau(steps, r, tol=0.0477, window=2)["reached"]


def test_catch_up_evals_scores_the_snapshots_since_the_last_evaluation(monkeypatch):
    """After a light resume the in-loop evaluations in flight are lost; catch_up_evals scores
    the snapshots since the last evaluation, at least --eval-every apart, in one batched call,
    and judges the plateau on them."""
    from experiments import behaviour
    seen = {}

    def stub(env, actor, num_episodes, episode_length, group=16):
        def evaluate(flat, key):
            seen.update(group=group, w=flat["w"][:, 0].tolist(), episodes=num_episodes)
            return np.full((len(flat["w"]), num_episodes), 1000.0) + np.arange(num_episodes)
        return evaluate

    monkeypatch.setattr(sac, "make_snapshot_evaluator", stub)
    cfg = sac.SACConfig(eval_groups=8, eval_envs=4)
    run = dict(evals=[dict(env_steps=t, eval_return=r) for t, r in
                      ((50_000, 100.0), (100_000, 500.0), (150_000, 990.0), (200_000, 1000.0))],
               train_wall_s=12.0)
    steps = [150_000, 250_000, 300_000, 350_000, 400_000, 500_000]
    snaps = [{"w": np.full(2, t, np.float32)} for t in steps]
    pl = behaviour.catch_up_evals("hopper", None, None, cfg, run, snaps, steps, 1000,
                                  jax.random.PRNGKey(0), 100_000, 0.2, 0.05)
    # 250k is only 50k past the last evaluation (200k); 350k only 50k past 300k
    assert seen == dict(group=3, w=[300_000.0, 400_000.0, 500_000.0], episodes=4)
    added = run["evals"][4:]
    assert [e["env_steps"] for e in added] == [300_000, 400_000, 500_000]
    assert all(e["catch_up"] and not e["in_loop"] and e["eval_return"] == 1001.5 for e in added)
    # last three 1001.5 against the three at or before 400k (1000, 1001.5, 1001.5): reached
    assert pl["reached"] and run["plateau"] is pl
    assert pl["now"] == 1001.5 and pl["then"] == pytest.approx(3003.0 / 3)
    seen.clear()
    assert behaviour.catch_up_evals("hopper", None, None, cfg, run, snaps, steps, 1000,
                                    jax.random.PRNGKey(0), 100_000, 0.2, 0.05) is None
    assert seen == {} and len(run["evals"]) == 7


def test_medium_choice_closest_to_a_third_then_late_enough_for_d4rls_size():
    from experiments.behaviour import choose_medium
    steps = [100, 200, 300, 400, 500, 900]         # the last is the expert
    scores = [50.0, 95.0, 140.0, 210.0, 260.0, 300.0]
    # expert 300: a third is 100 -> snapshot 1 (95), whatever the floor below 200
    assert choose_medium(scores, steps, 300.0) == dict(
        medium_index=1, medium_rule="closest to 1/3 of the expert")
    assert choose_medium(scores, steps, 300.0, 200)["medium_index"] == 1
    # the stream must reach 350 env steps: snapshots 3 (210) and 4 (260) qualify -> 3
    got = choose_medium(scores, steps, 300.0, 350)
    assert got["medium_index"] == 3 and got["unconstrained_medium_index"] == 1
    assert got["unconstrained_medium_ratio"] == pytest.approx(95.0 / 300.0)
    assert "at or after 350 env steps" in got["medium_rule"]
    # no snapshot that late: the unconstrained choice
    assert choose_medium(scores, steps, 300.0, 600)["medium_index"] == 1
    assert choose_medium([7.0], [10], 7.0)["medium_index"] == 0


def _toy_sac(n_envs=4):
    cfg = sac.SACConfig(num_envs=n_envs, updates_per_iter=2, batch_size=8, buffer_size=256,
                        warmup_steps=16, hidden=(8, 8))
    return cfg, *sac.make_sac(_ToyEnv(20), 11, 3, cfg)


def test_sac_full_checkpoint_resume_is_exact_and_light_one_refills(tmp_path):
    cfg, init, train_chunk, _ = _toy_sac()
    straight = init(jax.random.PRNGKey(0))
    for _ in range(4):
        straight, _ = train_chunk(straight, 5)
    ts = init(jax.random.PRNGKey(0))
    for _ in range(2):
        ts, _ = train_chunk(ts, 5)
    sac.save_train_state(str(tmp_path / "full"), ts, int(ts.env_steps), with_buffer=True)
    sac.save_train_state(str(tmp_path / "light"), ts, int(ts.env_steps), with_buffer=False)
    assert sac.latest_checkpoint(str(tmp_path / "full")) == 40
    resumed = sac.restore_train_state(str(tmp_path / "full"), init(jax.random.PRNGKey(9)),
                                      with_buffer=True)
    for _ in range(2):
        resumed, _ = train_chunk(resumed, 5)
    for a, b in zip(jax.tree.leaves(straight), jax.tree.leaves(resumed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    light = sac.restore_train_state(str(tmp_path / "light"), init(jax.random.PRNGKey(9)),
                                    with_buffer=False, refill_steps=8)
    assert int(light.env_steps) == 40 and int(light.learn_from) == 48
    assert int(light.buffer.size) == 0
    np.testing.assert_array_equal(np.asarray(light.actor["params"]["Dense_0"]["kernel"]),
                                  np.asarray(ts.actor["params"]["Dense_0"]["kernel"]))
    before = [np.asarray(x) for x in jax.tree.leaves(light.critic)]  # train_chunk donates
    light, _ = train_chunk(light, 1)   # env steps 41..44 < learn_from: collected, no update
    for a, b in zip(before, jax.tree.leaves(light.critic)):
        np.testing.assert_array_equal(a, np.asarray(b))
    assert int(light.buffer.size) == 4
    light, _ = train_chunk(light, 1)   # reaches 48: it learns again
    assert any(not np.array_equal(a, np.asarray(b))
               for a, b in zip(before, jax.tree.leaves(light.critic)))


class _FallsAtEnv(_ToyEnv):
    """Reward 1 per step; the episode ends (terminal) after ``falls_at`` steps, if set."""

    def __init__(self, episode_length, falls_at=None):
        super().__init__(episode_length)
        self.falls_at = falls_at

    def step(self, s, a):
        steps = s.info["steps"] + 1
        terminal = (jnp.zeros(()) if self.falls_at is None
                    else (steps >= self.falls_at).astype(jnp.float32))
        cut = (steps >= self.episode_length).astype(jnp.float32)
        return s.replace(obs=s.obs + 0.01 * a.sum(), reward=jnp.ones(()),
                         done=jnp.maximum(terminal, cut),
                         info={"steps": steps, "terminal": terminal,
                               "truncation": cut * (1.0 - terminal)})


def test_v2_medium_replay_on_the_recipes_streams_not_the_training_runs(tmp_path, assets,
                                                                       toy_physics, monkeypatch):
    """The artefact trained on 2 envs; the recipe regenerates on 1 stream: each snapshot
    interval's 200 env steps run as 200 steps of one stream (not 100 of two), in the same
    order (uniform, snapshot 0, snapshot 1), and episodes are mapped back to intervals."""
    _replay_envs(monkeypatch, 1)
    root = str(tmp_path)
    beh = datasets.load_behaviour(ENV, assets, "v2")
    assert int(beh["num_envs"]) == 2
    plan, n = datasets._plan(ENV, "medium-replay", beh, 200, 2, 1)
    assert n == 1 and plan == [(None, 200), (0, 200), (1, 200)]
    rep = datasets.load_arrays(f"{ENV}-medium-replay", 0, root, assets=assets, recipe="v2",
                               **KW)
    side = datasets._sidecar_v2(f"{ENV}-medium-replay", 0, root)
    assert side["recipe"]["num_envs"] == 1 and side["stream_rows"] == [len(rep["rewards"])]
    assert 0 < len(rep["rewards"]) <= 600
    curve = str(tmp_path / "curve.json")
    json.dump({"curve": [{"train_return": 0.0, "train_episodes": 0}] * 3}, open(curve, "w"))
    rows = datasets.replay_vs_curve(f"{ENV}-medium-replay", 0, root, curve, assets)
    assert [r["to_env_step"] for r in rows] == [200, 400, 600]
    assert sum(r["replay_episodes"] for r in rows) == len(_episodes(rep))


@pytest.mark.parametrize("falls_at, want", [(None, 10.0), (7, 7.0)])
def test_in_loop_eval_groups_timing_returns_and_frozen_actor(falls_at, want):
    """K=2 groups of 3 envs, eval_length 10, 4 training envs: group 1 starts 5 steps in, so its
    first (partial) episode ends at iteration 5 and is not reported; then one evaluation ends
    every 5 iterations, each of the actor frozen 10 iterations (40 env steps) earlier, and its
    returns count rewards until the episode ends (10 steps, or the fall at 7)."""
    cfg = sac.SACConfig(num_envs=4, updates_per_iter=1, batch_size=8, buffer_size=256,
                        warmup_steps=8, hidden=(8, 8), eval_groups=2, eval_envs=3,
                        eval_length=10)
    init, train_chunk, _ = sac.make_sac(_FallsAtEnv(50, falls_at), 11, 3, cfg)
    ts = init(jax.random.PRNGKey(0))
    ts, m = train_chunk(ts, 15)
    assert np.asarray(m["eval_end"]).shape == (15, 2)
    got = sac.finished_evals(jax.device_get(m))
    # group 1 ends invalid at iteration 5 (index 4), frozen there at env step 16, reports at
    # index 14; group 0 ends invalid at index 9 (frozen at env step 36)
    assert [f for f, _ in got] == [16]
    np.testing.assert_array_equal(got[0][1], np.full(3, want))
    before = jax.device_get(ts.actor)  # train_chunk donates its input
    ts, m = train_chunk(ts, 5)         # index 19: group 0 reports (frozen at 36), restarts
    got = sac.finished_evals(jax.device_get(m))
    assert [f for f, _ in got] == [36]
    np.testing.assert_array_equal(got[0][1], np.full(3, want))
    assert list(np.asarray(ts.eval.from_step)) == [76, 56]
    # group 0's copy (frozen at index 19) is float16-rounded, differs from group 1's (index 14)
    # and from the actor at the start of this chunk (index 15): it was taken after updates
    p0 = jax.tree.map(lambda x: np.asarray(x[0]), ts.eval.params)
    p1 = jax.tree.map(lambda x: np.asarray(x[1]), ts.eval.params)
    for a in jax.tree.leaves(p0):
        np.testing.assert_array_equal(a, a.astype(np.float16).astype(np.float32))
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(p1)))
    assert any(not np.array_equal(a, np.asarray(b, np.float16).astype(np.float32))
               for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(before)))


def _resumable(**cfg_over):
    """The toy resumable run's SAC config and train_resumable keywords (4 envs, 20-step
    episodes, a snapshot every 40 env steps up to 200, 400 steps)."""
    cfg = sac.SACConfig(**dict(dict(num_envs=4, updates_per_iter=2, batch_size=8,
                                    buffer_size=512, warmup_steps=16, hidden=(8, 8)),
                               **cfg_over))
    kw = dict(snapshot_every=40, dense_until=200, eval_every=80, max_steps=400,
              min_steps=10_000, plateau_frac=0.2, plateau_tol=0.05, chunk_iters=5,
              eval_episodes=2, ref_episodes=3, episode_length=20, seed=0, refill_steps=8,
              full_every_s=0.0)
    return cfg, kw


def test_train_resumable_cut_then_resumed_to_done(tmp_path, monkeypatch, toy_physics):
    from experiments import behaviour
    cfg, kw = _resumable()
    run, out = str(tmp_path / "run"), str(tmp_path / "out")
    assert behaviour.train_resumable(ENV, "gym", run, out, 0.0, cfg, **kw) == "cut"
    assert sac.latest_checkpoint(os.path.join(run, "full")) == 20
    assert not os.path.exists(out)
    status = behaviour.train_resumable(ENV, "gym", run, out, 1e9, cfg, **kw)
    assert status == "done"
    beh = datasets.load_behaviour(ENV, out)
    curve = json.load(open(os.path.join(out, f"{ENV}_curve.json")))
    assert curve["resumes"][0] == {"env_steps": 20, "kind": "full"} and curve["calls"] == 2
    assert curve["stopped"] == "max_steps" and curve["env_steps"] == 400
    # dense snapshots every 40 steps from the warm-up up to 200, then one every eval_every
    # (80), plus the final one
    assert [r["env_steps"] for r in curve["curve"]] == [20, 60, 100, 140, 180, 260, 340, 400]
    assert [e["env_steps"] for e in curve["evals"]] == [80, 160, 240, 320, 400]
    # the expert is the highest-scored snapshot, the artefact's last
    best = max(curve["curve"], key=lambda r: r["eval_return"])["env_steps"]
    assert curve["expert_env_steps"] == best and beh["snap_steps"][-1] == best
    assert beh["num_envs"] == 4
    assert curve["medium_replay_meets_d4rl_size"] is False
    mtime = os.path.getmtime(os.path.join(out, f"{ENV}_policies.npz"))
    assert behaviour.train_resumable(ENV, "gym", run, out, 1e9, cfg, **kw) == "done"
    assert os.path.getmtime(os.path.join(out, f"{ENV}_policies.npz")) == mtime  # not retrained
    with pytest.raises(behaviour.RunSettingsError, match="other settings"):
        behaviour.train_resumable(ENV, "gym", run, out, 0.0, cfg, **dict(kw, seed=1))


def test_scoring_waits_for_the_next_call_when_too_little_time_is_left(tmp_path, toy_physics):
    """A run that finishes training with less than --score-seconds of its wall time left
    saves itself trained and returns "cut" with no artefact; the next call scores it
    without training on."""
    from experiments import behaviour
    cfg, kw = _resumable()
    run, out = str(tmp_path / "run"), str(tmp_path / "out")
    assert behaviour.train_resumable(ENV, "gym", run, out, 1e6, cfg, score_seconds=2e6,
                                     **kw) == "cut"
    rec = json.load(open(os.path.join(run, f"{ENV}_curve.json")))
    assert rec["trained"] and rec["env_steps"] == 400 and not rec.get("done")
    assert not os.path.exists(out)
    assert behaviour.train_resumable(ENV, "gym", run, out, 1e6, cfg, score_seconds=2e6,
                                     **kw) == "done"   # scoring first: no time check
    curve = json.load(open(os.path.join(out, f"{ENV}_curve.json")))
    assert curve["env_steps"] == 400 and curve["calls"] == 1 and "reference" in curve


def test_train_resumable_with_in_loop_evals(tmp_path, toy_physics):
    """--eval-groups: the plateau's evaluations come from the eval groups (one every
    episode_length / K iterations = 40 env steps here, each of the actor frozen 80 env steps
    before it ended), none from the separate evaluator; a run recorded without the field
    (its SACConfig default) is still resumed."""
    from experiments import behaviour
    cfg, kw = _resumable(eval_groups=2, eval_envs=2, eval_length=20)
    run, out = str(tmp_path / "run"), str(tmp_path / "out")
    assert behaviour.train_resumable(ENV, "gym", run, out, 1e9, cfg, **kw) == "done"
    curve = json.load(open(os.path.join(out, f"{ENV}_curve.json")))
    evals = curve["evals"]
    assert all(e["in_loop"] for e in evals)
    steps = [e["env_steps"] for e in evals]
    # group 1 (t starts at 10) first ends invalid at iteration 10 (frozen at env step 36), group 0
    # at iteration 20 (76); from then on one ends every 10 iterations
    assert steps == list(range(36, 400 - 80 + 1, 40)) and curve["plateau"]["window"] == 3
    # the recorded config without the eval fields = one made before they existed (defaults)
    plain, _ = _resumable()
    run2 = str(tmp_path / "run2")
    assert behaviour.train_resumable(ENV, "gym", run2, out, 0.0, plain, **kw) == "cut"
    cpath = os.path.join(run2, f"{ENV}_curve.json")
    rec = json.load(open(cpath))
    for k in ("eval_groups", "eval_envs", "eval_length"):
        rec["config"].pop(k)
    json.dump(rec, open(cpath, "w"))
    assert behaviour.train_resumable(ENV, "gym", run2, out + "2", 0.0, plain, **kw) == "cut"
    with pytest.raises(behaviour.RunSettingsError, match="other settings"):
        behaviour.train_resumable(ENV, "gym", run2, out + "2", 0.0, cfg, **kw)


def test_light_resume_with_in_loop_evals_catches_up_at_once(tmp_path, toy_physics):
    """Resumed from a light checkpoint (no evaluations in flight), an in-loop run scores the
    snapshots since its last evaluation first (catch_up_evals), then trains on with the eval
    groups as before."""
    import shutil
    from experiments import behaviour
    cfg, kw = _resumable(eval_groups=2, eval_envs=2, eval_length=20)
    run, out = str(tmp_path / "run"), str(tmp_path / "out")
    assert behaviour.train_resumable(ENV, "gym", run, out, 0.0, cfg, **kw) == "cut"
    shutil.rmtree(os.path.join(run, "full"))            # what a fresh machine resumes from
    assert behaviour.train_resumable(ENV, "gym", run, out, 1e9, cfg, **kw) == "done"
    curve = json.load(open(os.path.join(out, f"{ENV}_curve.json")))
    assert curve["resumes"][0]["kind"] == "light (buffer refilled)"
    first, rest = curve["evals"][0], curve["evals"][1:]
    assert first["catch_up"] and not first["in_loop"] and first["env_steps"] == 20
    assert rest and all(e["in_loop"] for e in rest) and rest[0]["env_steps"] > 20


def test_catch_up_every_scores_snapshots_while_training(tmp_path, toy_physics):
    """--catch-up-every: while the in-loop groups' results are still on their way (eval length
    200 env steps here), the trainer scores the snapshots since the newest evaluation every
    that many env steps, at least --eval-every apart; the groups' later results are merged
    in env-step order; without it, none are added."""
    from experiments import behaviour
    cfg, kw = _resumable(eval_groups=2, eval_envs=2, eval_length=50)
    out = str(tmp_path / "out")
    assert behaviour.train_resumable(ENV, "gym", str(tmp_path / "run"), out, 1e9, cfg,
                                     catch_up_every=100, **kw) == "done"
    evals = json.load(open(os.path.join(out, f"{ENV}_curve.json")))["evals"]
    steps = [e["env_steps"] for e in evals]
    caught = [e["env_steps"] for e in evals if e.get("catch_up")]
    assert steps == sorted(steps)
    assert caught[:2] == [20, 100]   # scored at step 100, before any group's first result
    assert all(e["wall_s"] > 0 for e in evals if e.get("catch_up") and e["env_steps"] > 20)
    assert all(b - a >= 80 for a, b in zip(caught, caught[1:]))
    assert any(e["in_loop"] for e in evals)
    plain = str(tmp_path / "plain")
    assert behaviour.train_resumable(ENV, "gym", str(tmp_path / "run2"), plain, 1e9, cfg,
                                     **kw) == "done"
    evals = json.load(open(os.path.join(plain, f"{ENV}_curve.json")))["evals"]
    assert evals and not any(e.get("catch_up") for e in evals)


def test_deferred_scoring_trains_then_scores_elsewhere(tmp_path, toy_physics):
    """--defer-scoring: the run stops trained (exit 4) with its final snapshot and no
    artefact; run again it neither trains nor scores; --finalize --run-dir then scores it
    (exit 0) into the artefacts a plain run writes; a run still training is refused (exit 2)."""
    from experiments import behaviour
    run, out = str(tmp_path / "run"), str(tmp_path / "out")
    args = [ENV, "--physics", "gym", "--run-dir", run, "--out", out, "--num-envs", "4",
            "--updates-per-iter", "2", "--batch-size", "8", "--buffer-size", "512",
            "--warmup-steps", "16", "--hidden", "8", "8", "--snapshot-every", "40",
            "--dense-until", "200", "--max-steps", "400", "--chunk-iters", "5",
            "--eval-episodes", "2", "--ref-episodes", "3", "--episode-length", "20",
            "--eval-groups", "2", "--wall-seconds", "1e9"]
    assert behaviour.main(args + ["--defer-scoring"]) == 4
    rec = json.load(open(os.path.join(run, f"{ENV}_curve.json")))
    assert rec["trained"] and not rec.get("done") and rec["env_steps"] == 400
    assert rec["stopped"] == "max_steps"
    assert not os.path.exists(os.path.join(out, f"{ENV}_policies.npz"))
    z = np.load(os.path.join(run, f"{ENV}_policies.npz"))
    assert list(z["snap_steps"]) == [20, 60, 100, 140, 180, 400]   # --eval-every 102,400
    mtime = os.path.getmtime(os.path.join(run, f"{ENV}_policies.npz"))
    assert behaviour.main(args + ["--defer-scoring"]) == 4
    assert os.path.getmtime(os.path.join(run, f"{ENV}_policies.npz")) == mtime  # not retrained
    assert behaviour.main([ENV, "--physics", "gym", "--run-dir", run, "--out", out,
                           "--finalize", "--eval-episodes", "2", "--ref-episodes", "3"]) == 0
    curve = json.load(open(os.path.join(out, f"{ENV}_curve.json")))
    beh = datasets.load_behaviour(ENV, out)
    assert beh["snap_steps"][-1] == curve["expert_env_steps"] and curve["env_steps"] == 400
    assert curve["stopped"] == "max_steps" and "reference" in curve
    assert all(np.isfinite(r["eval_return"]) for r in curve["curve"])
    assert json.load(open(os.path.join(run, f"{ENV}_curve.json")))["done"]
    assert behaviour.main(args) == 0   # done: a plain call reports it and leaves it
    fresh = str(tmp_path / "fresh")
    assert behaviour.main([a if a != run else fresh for a in args] + [
        "--wall-seconds", "1e-6"]) == 3
    assert behaviour.main([ENV, "--physics", "gym", "--run-dir", fresh, "--out", out,
                           "--finalize"]) == 2


def test_held_back_snapshots_train_on_and_come_back_as_if_never_held(tmp_path, toy_physics):
    """A run cut at 100 env steps, its snapshots moved out (`hold`), resumed (full checkpoint)
    to the end: it takes the later snapshots on the same grid, stops `trained` (scoring needs
    the held ones: refused until `unhold`), and after `unhold` its snapshots equal, leaf by
    leaf, those of the same run never held; then it scores."""
    from experiments import behaviour
    cfg, kw = _resumable()
    kw["dense_until"] = 300
    runs = {}
    for name in ("plain", "held"):
        run = str(tmp_path / name)
        assert behaviour.train_resumable(ENV, "gym", run, str(tmp_path / "o"), 0.0, cfg,
                                         **kw) == "cut"
        runs[name] = run
    held_npz = str(tmp_path / "home" / f"{ENV}_policies.npz")
    assert behaviour.main(["hold", ENV, runs["held"], held_npz]) == 0
    assert not os.path.exists(os.path.join(runs["held"], f"{ENV}_policies.npz"))
    rec = json.load(open(os.path.join(runs["held"], f"{ENV}_curve.json")))
    assert rec["snapshots_held_back"] == {"count": 1, "last_step": 20}
    assert behaviour.train_resumable(ENV, "gym", runs["plain"], str(tmp_path / "o1"), 1e9, cfg,
                                     defer_scoring=True, **kw) == "trained"
    assert behaviour.train_resumable(ENV, "gym", runs["held"], str(tmp_path / "o2"), 1e9, cfg,
                                     **kw) == "trained"   # held: never scores on the card
    with pytest.raises(UserError, match="held back"):
        behaviour.score_run(ENV, runs["held"], str(tmp_path / "o2"), eval_episodes=2,
                            ref_episodes=3)
    shard, _ = behaviour.read_snapshots(os.path.join(runs["held"], f"{ENV}_policies.npz"))
    # the grid goes on from 20: every 40 up to 300, then every 80 (eval_every), the final one
    assert shard == [60, 100, 140, 180, 220, 260, 300, 380, 400]
    assert behaviour.main(["unhold", ENV, runs["held"], str(tmp_path / "missing.npz")]) == 2
    assert behaviour.main(["unhold", ENV, runs["held"], held_npz]) == 0
    a_steps, a = behaviour.read_snapshots(os.path.join(runs["plain"], f"{ENV}_policies.npz"))
    b_steps, b = behaviour.read_snapshots(os.path.join(runs["held"], f"{ENV}_policies.npz"))
    assert a_steps == b_steps == [20] + shard
    for x, y in zip(a, b):
        assert x.keys() == y.keys()
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert behaviour.main(["unhold", ENV, runs["held"], held_npz]) == 2   # nothing held now
    got = behaviour.score_run(ENV, runs["held"], str(tmp_path / "o2"), eval_episodes=2,
                              ref_episodes=3)
    assert (datasets.load_behaviour(ENV, str(tmp_path / "o2"))["snap_steps"][-1]
            == got["expert_env_steps"])


def test_score_run_cut_during_the_scoring_goes_on_to_the_same_numbers(tmp_path, toy_physics,
                                                                      monkeypatch, capsys):
    """Each scoring rollout's returns are kept in the run record once measured: a scoring
    call killed after two of its rollouts, or after all of them, measures those never again
    next time, and its artefact equals an uncut scoring's leaf by leaf."""
    import shutil
    from experiments import behaviour
    cfg, kw = _resumable()
    run = str(tmp_path / "run")
    assert behaviour.train_resumable(ENV, "gym", run, str(tmp_path / "o"), 1e9, cfg,
                                     defer_scoring=True, **kw) == "trained"
    copy = str(tmp_path / "copy")
    shutil.copytree(run, copy)
    score = dict(eval_episodes=2, ref_episodes=3, max_envs=4)   # 2 rows per rollout
    whole = behaviour.score_run(ENV, copy, str(tmp_path / "whole"), **score)
    real_write = behaviour.write_json

    def killed(*a, **k):
        raise KeyboardInterrupt

    def write_then_die(path, obj, **k):
        real_write(path, obj, **k)
        if len((obj.get("scoring") or {}).get("groups", {})) == 2:
            raise KeyboardInterrupt
    with monkeypatch.context() as m:
        m.setattr(behaviour, "write_json", write_then_die)
        with pytest.raises(KeyboardInterrupt):
            behaviour.score_run(ENV, run, str(tmp_path / "cut"), **score)
    with monkeypatch.context() as m:
        m.setattr(behaviour, "_apply_scores_and_save", killed)
        with pytest.raises(KeyboardInterrupt):
            behaviour.score_run(ENV, run, str(tmp_path / "cut"), **score)
    assert "2 scoring rollouts from the run record" in capsys.readouterr().out
    rec = json.load(open(os.path.join(run, f"{ENV}_curve.json")))
    assert len(rec["scoring"]["scores"]["eval_return"]) == len(rec["curve"])
    assert not rec.get("done") and "groups" not in rec["scoring"]
    with monkeypatch.context() as m:
        m.setattr(behaviour, "score_snapshots", killed)   # must not be measured again
        got = behaviour.score_run(ENV, run, str(tmp_path / "cut"), **score)
    assert [r["eval_return"] for r in got["curve"]] == [r["eval_return"] for r in whole["curve"]]
    assert got["reference"] == whole["reference"] and got["medium_index"] == whole["medium_index"]
    a = np.load(os.path.join(str(tmp_path / "whole"), f"{ENV}_policies.npz"))
    b = np.load(os.path.join(str(tmp_path / "cut"), f"{ENV}_policies.npz"))
    assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)
    rec = json.load(open(os.path.join(run, f"{ENV}_curve.json")))
    rec.pop("done")
    json.dump(rec, open(os.path.join(run, f"{ENV}_curve.json"), "w"))
    with monkeypatch.context() as m:   # other episode counts: measured again
        m.setattr(behaviour, "score_snapshots", killed)
        with pytest.raises(KeyboardInterrupt):
            behaviour.score_run(ENV, run, str(tmp_path / "c2"), eval_episodes=3,
                                ref_episodes=3)


def test_score_run_stops_before_a_rollout_that_would_end_past_its_deadline(tmp_path,
                                                                            toy_physics,
                                                                            monkeypatch):
    """With its deadline already past, score_run measures one rollout (the next would end
    later still), keeps it and returns None; the same call without a deadline measures only
    the rest and its artefact equals an uncut scoring's leaf by leaf. A deadline that leaves
    time for every rollout changes nothing."""
    import shutil
    from experiments import behaviour
    cfg, kw = _resumable()
    run = str(tmp_path / "run")
    assert behaviour.train_resumable(ENV, "gym", run, str(tmp_path / "o"), 1e9, cfg,
                                     defer_scoring=True, **kw) == "trained"
    copy, far = str(tmp_path / "copy"), str(tmp_path / "far")
    shutil.copytree(run, copy)
    shutil.copytree(run, far)
    score = dict(eval_episodes=2, ref_episodes=3, max_envs=4)   # 2 rows per rollout
    whole = behaviour.score_run(ENV, copy, str(tmp_path / "whole"), **score)
    assert behaviour.score_run(ENV, run, str(tmp_path / "cut"), deadline=0.0, **score) is None
    rec = json.load(open(os.path.join(run, f"{ENV}_curve.json")))
    assert list(rec["scoring"]["groups"]) == ["0"] and not rec.get("done")
    assert not os.path.exists(os.path.join(str(tmp_path / "cut"), f"{ENV}_policies.npz"))
    measured = []
    real = behaviour.sac.score_with_references

    def counting(*a, on_group=None, **k):
        return real(*a, on_group=lambda s, r: (measured.append(s), on_group(s, r)), **k)
    with monkeypatch.context() as m:
        m.setattr(behaviour.sac, "score_with_references", counting)
        got = behaviour.score_run(ENV, run, str(tmp_path / "cut"), **score)
    assert 0 not in measured and measured
    got_far = behaviour.score_run(ENV, far, str(tmp_path / "far_out"),
                                  deadline=time.time() + 1e6, **score)
    for res in (got, got_far):
        assert ([r["eval_return"] for r in res["curve"]]
                == [r["eval_return"] for r in whole["curve"]])
        assert res["reference"] == whole["reference"]
    a = np.load(os.path.join(str(tmp_path / "whole"), f"{ENV}_policies.npz"))
    b = np.load(os.path.join(str(tmp_path / "cut"), f"{ENV}_policies.npz"))
    assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)


def test_next_snapshot_dense_then_sparse():
    from experiments.behaviour import next_snapshot
    assert next_snapshot(20, 40, 200, 80) == 60
    assert next_snapshot(160, 40, 200, 80) == 200      # the last dense one, at dense_until
    assert next_snapshot(180, 40, 200, 80) == 260      # 220 is past dense_until
    assert next_snapshot(260, 40, 200, 80) == 340


def test_expert_is_the_best_snapshot_and_its_reference_is_measured_again(tmp_path,
                                                                          toy_physics):
    """select_and_save with the middle snapshot scored highest: it is the artefact's expert
    (leaf by leaf), its reference is rolled again (ref episodes, not the last actor's numbers,
    which are kept as last_actor_reference), and the medium is picked among the snapshots
    before it; with the last scored highest nothing is rolled and the references stay."""
    from experiments import behaviour
    cfg, kw = _resumable()
    run, out = str(tmp_path / "run"), str(tmp_path / "out")
    assert behaviour.train_resumable(ENV, "gym", run, out, 1e9, cfg, defer_scoring=True,
                                     **kw) == "trained"
    steps, snaps = behaviour.read_snapshots(os.path.join(run, f"{ENV}_policies.npz"))
    assert len(steps) == 8
    env = datasets.make_physics_env(ENV, 20, "gym")
    actor = sac.Actor(datasets.obs_action_dims(ENV, "v2")[1], cfg.hidden)
    refs = dict(random=-1.0, random_std=0.5, expert=1e6, expert_std=1.0, episodes=3,
                measured_on="elsewhere")
    scores = [1.0, 2.0, 3.0, 9.0, 4.0, 8.0, 6.0, 5.0]   # best: index 3 (140 env steps)
    curve = [dict(env_steps=t, eval_return=r) for t, r in zip(steps, scores)]
    res = behaviour.select_and_save(ENV, out, env, actor, snaps, steps, curve, cfg, {}, refs,
                                    20, jax.random.PRNGKey(0), 0.0)
    assert res["expert_env_steps"] == 140 and res["expert_eval_return"] == 9.0
    assert res["last_actor_reference"] == dict(env_steps=400, expert=1e6, expert_std=1.0,
                                               episodes=3, measured_on="elsewhere")
    assert res["reference"]["expert"] != 1e6 and np.isfinite(res["reference"]["expert"])
    assert res["reference"]["random"] == -1.0
    # medium among 20..100 (scores 1, 2, 3): closest to a third of the new expert return
    third = res["reference"]["expert"] / 3
    assert res["medium_index"] == int(np.argmin(np.abs(np.array([1.0, 2.0, 3.0]) - third)))
    beh = datasets.load_behaviour(ENV, out)
    assert list(beh["snap_steps"]) == steps[:res["medium_index"] + 1] + [140]
    kept_steps, kept = behaviour.read_snapshots(os.path.join(out, f"{ENV}_policies.npz"))
    for k in snaps[3]:
        np.testing.assert_array_equal(kept[-1][k], snaps[3][k])
    scores[-1] = 10.0
    curve = [dict(env_steps=t, eval_return=r) for t, r in zip(steps, scores)]
    res = behaviour.select_and_save(ENV, str(tmp_path / "o3"), env, actor, snaps, steps, curve,
                                    cfg, {}, refs, 20, jax.random.PRNGKey(0), 0.0)
    assert res["expert_env_steps"] == 400 and res["reference"] == refs
    assert "last_actor_reference" not in res


def test_plot_draws_in_loop_evals_at_their_frozen_steps(tmp_path):
    """`behaviour plot DIR OUT`: a run record's in-loop evaluations are drawn at the env steps
    their actors were frozen at, beside the training returns (gaps where none finished); a
    finished artefact's snapshot scores and medium star too; no record: exit 2."""
    import matplotlib.pyplot as plt
    from experiments import behaviour
    run = {"partial": True, "env_steps": 500, "train_wall_s": 12.0,
           "curve": [{"env_steps": 100, "train_return": 5.0, "train_episodes": 2},
                     {"env_steps": 200, "train_return": 0.0, "train_episodes": 0}],
           "evals": [{"env_steps": 36, "eval_return": 3.0, "in_loop": True},
                     {"env_steps": 76, "eval_return": 4.0, "in_loop": True}]}
    done = {"train_wall_s": 9.0, "device": "cpu", "medium_index": 1, "eval_episodes": 16,
            "curve": [{"env_steps": 10, "train_return": 1.0, "eval_return": 2.0},
                      {"env_steps": 20, "train_return": 2.0, "eval_return": 6.0}]}
    json.dump(run, open(tmp_path / "hopper_curve.json", "w"))
    json.dump(done, open(tmp_path / "walker2d_curve.json", "w"))
    out = str(tmp_path / "fig" / "curves.png")
    assert behaviour.main(["plot", str(tmp_path), out]) == 0 and os.path.getsize(out) > 0
    hop, walk = plt.gcf().axes
    ev, tr = hop.lines
    assert list(ev.get_xdata()) == [36, 76] and list(ev.get_ydata()) == [3.0, 4.0]
    assert tr.get_ydata()[0] == 5.0 and np.isnan(tr.get_ydata()[1])
    snap, _, star = walk.lines
    assert list(snap.get_ydata()) == [2.0, 6.0] and list(star.get_xdata()) == [20]
    plt.close("all")
    assert behaviour.main(["plot", str(tmp_path / "fig")]) == 2


# ----------------------------------------------------------------------------- same bytes

# The reduced hopper-random builds of docs/results/datasets_v2.md ("Bytes across
# machines"): 2,000 transitions on 4 streams, seed 0, XLA capped to AVX2; the content digest of
# the six D4RL arrays (recipes.content_sha256: a v1 file's own bytes also depend on the
# h5py/HDF5 version), per CPU class (recipes.cpu_tag: bytes hold per class). CI runs this test
# on a fresh machine: where its CPU class is in the table, a pass is the same bytes reproduced
# on a second machine of that class.
AVX2_REDUCED_DIGESTS = {
    "AMD_EPYC-f26m2": {
        "v1": "eebc32078d856a96da996cad6f9437ac69a532c031f01cce29ad82df434e25f9",
        "v2": "77abac38ef48dec96816756dd2459412a2c4708ac0e09a8b0f62e412fba6e5de",
    },
}


@pytest.mark.long
def test_reduced_builds_reproduce_the_avx2_digests_of_this_cpu_class(tmp_path):
    want = AVX2_REDUCED_DIGESTS.get(recipes.cpu_tag())
    if want is None:
        pytest.skip(f"no reduced digests recorded for CPU class {recipes.cpu_tag()} "
                    f"({recipes.host_cpu()})")
    # exactly the cap: the suite's own XLA_FLAGS (if any) would compile other code
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_cpu_max_isa=AVX2")
    p = subprocess.run([sys.executable, "-m", "experiments.reduced_digest", "hopper-random",
                        "v1", "v2", "--root", str(tmp_path)], capture_output=True, text=True,
                       env=env, timeout=1800,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert p.returncode == 0, p.stderr[-3000:]
    got = {ln.split()[0]: ln.split()[1:] for ln in p.stdout.splitlines() if ln[:2] in ("v1", "v2")}
    for recipe, digest in want.items():
        assert got[recipe] == [f"cpu-AVX2-{recipes.cpu_tag()}", digest], (recipe, got.get(recipe))


# ----------------------------------------------------------------------------- Gymnasium

@pytest.mark.long
def test_policy_returns_in_gymnasium_and_the_port():
    """A trained snapshot (v1 hopper expert, deterministic; hopper's obs layout is the same in
    brax and Gymnasium) rolled in ``gymnasium.make("Hopper-v5")`` and in ``gym_mjx`` (float64)
    from the same start gives the same episode: same length and end, returns within 1e-6."""
    pytest.importorskip("imageio")
    flags = "--xla_backend_optimization_level=1 --xla_llvm_disable_expensive_passes=true"
    env = dict(os.environ, JAX_ENABLE_X64="1", JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flags).strip())
    p = subprocess.run([sys.executable, "-m", "experiments.gym_check", "hopper", "--steps",
                        "200"], capture_output=True, text=True, env=env, timeout=900,
                       cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    assert p.returncode == 0 and lines, p.stderr[-3000:]
    r = json.loads(lines[-1])
    assert r["x64"] and r["ends"][0] == r["ends"][1] == [200, False]
    assert abs(r["gymnasium_return"] - r["port_return"]) <= 1e-6 * abs(r["gymnasium_return"])
    assert r["max_obs_err"] < 1e-6 and r["gymnasium_return"] > 200.0  # it hops, not a fall


def test_sac_checkpoint_round_trips_zero_size_arrays(tmp_path):
    """orbax refuses zero-size arrays (MJX states hold some, e.g. pipeline_state.act): they are
    left out of the checkpoint and put back from the restore template, leaf for leaf."""
    _, init, _, _ = _toy_sac()

    def with_empty(ts):
        return ts._replace(env_state={"env": ts.env_state, "act": jnp.zeros((4, 0), jnp.float32)})

    ts = with_empty(init(jax.random.PRNGKey(0)))
    assert all(np.size(x) for x in jax.tree.leaves(sac._drop_empty(ts)))
    sac.save_train_state(str(tmp_path / "full"), ts, 0, with_buffer=True)
    back = sac.restore_train_state(str(tmp_path / "full"), with_empty(init(jax.random.PRNGKey(9))),
                                   with_buffer=True)
    assert back.env_state["act"].shape == (4, 0)
    assert jax.tree.structure(back) == jax.tree.structure(ts)
    for a, b in zip(jax.tree.leaves(ts), jax.tree.leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_reselect_from_the_full_snapshots_reproduces_the_scored_artefact(tmp_path,
                                                                         toy_physics):
    """`behaviour reselect ENV RUN/POLICIES.npz OUT/CURVE.json DIR` of a run scored under the
    current rule writes the same artefact (kept env steps, medium, expert leaf by leaf)
    without rolling the snapshots again; a pruned artefact or a non-run JSON is one line,
    exit 2, and nothing is written."""
    from experiments import behaviour
    cfg, kw = _resumable()
    run, out, again = str(tmp_path / "run"), str(tmp_path / "out"), str(tmp_path / "again")
    assert behaviour.train_resumable(ENV, "gym", run, out, 1e9, cfg, **kw) == "done"
    full, scored = os.path.join(run, f"{ENV}_policies.npz"), os.path.join(out, f"{ENV}_curve.json")
    assert behaviour.main(["reselect", ENV, full, scored, again]) == 0
    a, b = json.load(open(scored)), json.load(open(os.path.join(again, f"{ENV}_curve.json")))
    for k in ("expert_env_steps", "medium_index", "medium_env_steps", "snapshots_kept"):
        assert a[k] == b[k], k
    assert b["reselected_on"] and b["medium_replay_meets_d4rl_size"] is False
    x_steps, x = behaviour.read_snapshots(os.path.join(out, f"{ENV}_policies.npz"))
    y_steps, y = behaviour.read_snapshots(os.path.join(again, f"{ENV}_policies.npz"))
    assert x_steps == y_steps
    for p, q in zip(x, y):
        for k in p:
            np.testing.assert_array_equal(p[k], q[k])
    bad = str(tmp_path / "bad")
    pruned = os.path.join(out, f"{ENV}_policies.npz")
    assert behaviour.main(["reselect", ENV, pruned, scored, bad]) == 2
    assert behaviour.main(["reselect", ENV, full, os.path.join(run, f"{ENV}_curve.json"),
                           bad]) == 2   # the run record: not scored
    assert not os.path.exists(os.path.join(bad, f"{ENV}_policies.npz"))


def test_report_normalizes_an_info_written_before_its_references(tmp_path, monkeypatch):
    """An `info` row without a normalized score (its env's mjx_v2 references came later) is
    normalized in the report with the references committed now, marked †; a row that has one
    keeps it; with no references, or no recipe named in the row, there is none ('-')."""
    from qgdp_jax.envs import registry
    lo, hi = dict((r, (a, b)) for r, a, b in registry.env_references("ant"))["mjx_v2"]
    row = dict(task="ant-medium", transitions=1000, episodes=2, terminals=1, mean_return=0.0,
               std_return=1.0, min_return=-1.0, max_return=1.0, complete_episodes=1,
               complete_mean_return=(lo + hi) / 2, complete_std_return=0.0,
               normalized_score=None, recipe="v2", build_seconds=3.0)
    kept = dict(row, task="ant-expert", normalized_score=12.34)
    unnamed = {k: v for k, v in row.items() if k != "recipe"}   # which references: unknown
    path = tmp_path / "info.json"
    path.write_text(json.dumps([row, kept, unnamed]))
    lines = cli.report(str(path)).splitlines()
    assert lines[2].split(" | ")[7] == "50.0†"
    assert lines[3].split(" | ")[7] == "12.3"
    assert lines[4].split(" | ")[7] == "-"
    assert lines[-1].startswith("† normalized here with the references committed now")
    table = registry._reference_table()
    del table["mjx_v2"]["ant"]
    monkeypatch.setattr(registry, "_reference_table", lambda: table)
    lines = cli.report(str(path)).splitlines()
    assert lines[2].split(" | ")[7] == "-" and "†" not in lines[-1]


def test_replay_totals_pool_intervals_by_their_episode_counts():
    """replay_totals on constructed replay-check rows: means weighted by episode counts, from
    the given env step on; an interval without training episodes (train_return None or NaN)
    counts for none; no episodes at all gives None."""
    rows = [dict(from_env_step=0, replay_episodes=2, replay_return=10.0, train_episodes=1,
                 train_return=4.0),
            dict(from_env_step=100, replay_episodes=1, replay_return=40.0, train_episodes=0,
                 train_return=float("nan")),
            dict(from_env_step=200, replay_episodes=3, replay_return=0.0, train_episodes=3,
                 train_return=8.0)]
    assert datasets.replay_totals(rows) == dict(
        from_env_step=0, replay_episodes=6, replay_return=(20 + 40 + 0) / 6, train_episodes=4,
        train_return=(4 + 24) / 4)
    assert datasets.replay_totals(rows, 100) == dict(
        from_env_step=100, replay_episodes=4, replay_return=10.0, train_episodes=3,
        train_return=8.0)
    assert datasets.replay_totals(rows, 300)["replay_return"] is None
