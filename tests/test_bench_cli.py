"""experiments.bench runs its vmapped-seeds path (the benchmark of how the step cost grows with
seeds must not be the first place it runs). Timings are not asserted: speed is
reported by the benchmark itself, on the card it names."""
import os

import pytest

from experiments import bench


@pytest.mark.long
def test_bench_times_vmapped_seeds(tmp_path, monkeypatch, capsys):
    import jax

    out = tmp_path / "b.json"
    # (set once jax has started, so it is only recorded: the record names the XLA flags)
    jax.devices()
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true")
    rec = bench.main(["--steps", "2", "--repeats", "1", "--batch", "8", "--transitions", "64",
                      "--variants", "q", "--no-parts", "--seeds", "1,3",
                      "--critic-pass", "packed,split", "--out", str(out)])
    one, three = rec["results"]["q_unroll1"], rec["results"]["q_unroll1_seeds3"]
    assert three["seeds"] == 3 and three["num_quantiles"] == 11
    assert three["critic_ms_per_seed_step"] == pytest.approx(three["critic_step_ms"] / 3)
    for r in (one, three):
        assert r["critic_step_ms"] > 0 and r["actor_step_ms"] > 0
        assert r["critic_hlo"]["while_loops"] >= 1  # the scan is one compiled loop
    # XLA's per-step cost estimate: three vmapped seeds do three seeds' arithmetic
    assert three["critic_hlo"]["step_gflop"] == pytest.approx(
        3 * one["critic_hlo"]["step_gflop"], rel=0.05)
    assert three["critic_hlo"]["step_gbytes"] > 2 * one["critic_hlo"]["step_gbytes"]
    assert "--seeds 1,3" in rec["command"] and out.exists()
    assert rec["xla_flags"] == "--xla_gpu_deterministic_ops=true"
    # the split critic pass skips the backward of the three frozen members: ~28% fewer FLOPs
    for suffix in ("", "_seeds3"):
        packed = rec["results"]["q_unroll1" + suffix]
        split = rec["results"]["q_unroll1_split" + suffix]
        assert (packed["critic_pass"], split["critic_pass"]) == ("packed", "split")
        ratio = split["critic_hlo"]["step_gflop"] / packed["critic_hlo"]["step_gflop"]
        assert 0.6 < ratio < 0.8, ratio
    assert bench.main(["--steps", "2", "--critic-pass", "fused", "--transitions", "64"]) == 2
    assert "critic_pass" in capsys.readouterr().err
    # --mish-backward: a record key per setting, the setting inside it, a bad value refused first
    rec = bench.main(["--steps", "2", "--repeats", "1", "--batch", "8", "--transitions", "64",
                      "--variants", "q", "--no-parts", "--seeds", "3", "--critic-pass", "split",
                      "--mish-backward", "recompute", "--trace"])
    (name, res), = rec["results"].items()
    assert name == "q_unroll1_split_recompute_seeds3"
    assert (res["critic_pass"], res["mish_backward"]) == ("split", "recompute")
    assert res["critic_step_ms"] > 0 and res["actor_step_ms"] > 0
    # --trace: the profiled scan's kernels, summed per timeline line, per step (here on the
    # CPU: XLA's host threads); each line's top entries are sorted and sum to at most its total
    for phase in ("critic_kernels", "actor_kernels"):
        prof = res[phase]
        assert prof["source"] == "host XLA threads" and prof["steps"] == 2 and prof["lines"]
        for line in prof["lines"].values():
            times = [k["us_per_step"] for k in line["top"]]
            assert times == sorted(times, reverse=True) and times[0] > 0
            assert sum(times) <= line["us_per_step"] * (1 + 1e-9)
    assert bench.main(["--steps", "2", "--mish-backward", "remat", "--transitions", "64"]) == 2
    assert "mish_backward" in capsys.readouterr().err


def test_bench_times_folded_seeds_with_their_floor(tmp_path, capsys):
    """--seed-batching fold: a record per seed count, the dots of one seed's step at 3 seeds
    (each batched over one axis), 3 seeds' FLOPs by the lowered program's count, and the
    achieved TFLOP/s; the share of peak only on a card with known peaks (none on the CPU)."""
    rec = bench.main(["--steps", "2", "--repeats", "1", "--batch", "8", "--transitions", "64",
                      "--variants", "q", "--no-parts", "--seeds", "1,3",
                      "--seed-batching", "fold", "--out", str(tmp_path / "b.json")])
    one, three = rec["results"]["q_unroll1"], rec["results"]["q_unroll1_seeds3_fold"]
    assert three["seed_batching"] == "fold" and three["seeds"] == 3
    for phase in ("critic", "actor"):
        h1, h3 = one[f"{phase}_hlo"], three[f"{phase}_hlo"]
        assert h3["dots"] == h1["dots"] > 0
        assert set(h3["dot_batch_axes"]) <= {"0", "1"}
        assert h3["step_gflop_hlo"] == pytest.approx(3 * h1["step_gflop_hlo"], rel=0.05)
        floor = three[f"{phase}_floor"]
        assert floor["tflops"] == pytest.approx(h3["step_gflop_hlo"] / three[f"{phase}_step_ms"])
        assert not any(k.startswith("share") for k in floor)  # CPU: no peaks
    assert rec["peaks"] is None
    assert bench.card_peaks("NVIDIA H100 80GB HBM3")["tf32_tflops"] == 494.5
    assert bench.card_peaks("NVIDIA H200")["hbm_tbps"] == 4.8
    assert bench.card_peaks("NVIDIA H100 PCIe") is None
    capsys.readouterr()
    assert bench.main(["--steps", "2", "--seed-batching", "loop", "--transitions", "64"]) == 2
    assert "seed_batching" in capsys.readouterr().err  # one line, exit 2 (docs/cli_errors.md)


def test_write_json_keeps_the_earlier_file_when_a_write_fails(tmp_path):
    """experiments.common.write_json (bench, scaling, grid_eval, train's summary) writes to a
    temporary file and renames it: an object that cannot be serialized leaves the old file."""
    import json

    from experiments.common import write_json
    path = str(tmp_path / "sub" / "record.json")
    write_json(path, {"a": 1})
    with pytest.raises(TypeError):
        write_json(path, {"b": object()})
    with open(path) as f:
        assert json.load(f) == {"a": 1}
    write_json(path, {"c": [1, 2]}, indent=1)
    with open(path) as f:
        assert f.read() == '{\n "c": [\n  1,\n  2\n ]\n}\n'
    # default= as in json.dump (train's summary.json holds numpy scalars)
    import numpy as np
    write_json(path, {"d": np.float32(1.5)}, default=float)
    with open(path) as f:
        assert json.load(f) == {"d": 1.5}


def test_write_text_keeps_the_earlier_file_when_a_write_fails(tmp_path):
    """experiments.common.write_text (train's report.md, the suite's tables.md) writes to a
    temporary file and renames it: a write that fails once the file is open (here, text that is
    not a str) leaves the old file whole, where writing in place would have emptied it."""
    from experiments.common import write_text
    path = str(tmp_path / "report.md")
    write_text(path, "# old\n")
    with pytest.raises(TypeError):
        write_text(path, None)
    with open(path) as f:
        assert f.read() == "# old\n"
    write_text(path, "# new\n")
    with open(path) as f:
        assert f.read() == "# new\n"
    # atomic_open (under write_text, the suite's export, grid_eval's partial files): a block
    # that raises after writing leaves the earlier bytes; one that ends replaces them
    from experiments.common import atomic_open
    with pytest.raises(RuntimeError):
        with atomic_open(path, "wb") as f:
            f.write(b"half")
            raise RuntimeError("cut")
    with open(path) as f:
        assert f.read() == "# new\n"
    assert not os.path.exists(path + ".tmp")
    with atomic_open(path, "wb") as f:
        f.write(b"whole")
    with open(path, "rb") as f:
        assert f.read() == b"whole"


@pytest.mark.long
def test_bench_baselines_times_each_mish_backward(tmp_path, capsys):
    """experiments.bench_baselines --mish-backward: one record per setting for the Mish
    baselines (DQL here), one for the others (IQL), each with its setting and the step's HLO
    counts; the recomputed backward moves fewer bytes per DQL step by XLA's count (the reason
    for it), with the same dots; a bad setting is refused in one line."""
    import json

    from experiments import bench_baselines
    out = tmp_path / "bb.json"
    assert bench_baselines.main(["--profile", "tiny", "--algos", "dql,iql", "--seeds", "2",
                                 "--steps", "2", "--repeats", "1", "--transitions", "64",
                                 "--mish-backward", "autodiff,recompute",
                                 "--out", str(out)]) == 0
    res = json.loads(out.read_text())["results"]
    assert sorted(res) == ["dql", "dql_recompute", "iql"]
    assert [res[k]["mish_backward"] for k in sorted(res)] == ["autodiff", "recompute", None]
    auto, rec = res["dql"]["hlo"], res["dql_recompute"]["hlo"]
    assert rec["dots"] == auto["dots"] > 0
    assert rec["step_gbytes"] < 0.9 * auto["step_gbytes"]
    assert all(r["step_ms"] > 0 and r["algo"] in ("dql", "iql") for r in res.values())
    assert bench_baselines.main(["--mish-backward", "remat", "--transitions", "64"]) == 2
    assert "--mish-backward" in capsys.readouterr().err
