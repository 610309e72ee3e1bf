"""The GPU runners' shell (experiments/device_*.sh), run here without a GPU: their shared
preamble (device_env.sh), the AntMaze runner's exit 2 on an unknown mode, the Warp runner's
parts."""
import hashlib
import os
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("device_env.sh", "device_suite.sh", "device_behaviour.sh", "device_antmaze.sh",
           "device_parallel.sh", "device_carry.sh", "pack_behaviour_run.sh",
           "split_for_return.sh", "device_warp.sh", "pack_warp.sh")


def _stand_in_layout(tmp_path, scripts=("device_env.sh", "device_parallel.sh")):
    """A copy of the runners' layout (``scripts`` from experiments/) with the wheels marked
    installed and a stand-in nvidia-smi; returns the environment to run a runner in."""
    (tmp_path / "experiments").mkdir()
    for name in scripts:
        shutil.copy(os.path.join(ROOT, "experiments", name), tmp_path / "experiments")
    (tmp_path / ".device_cache" / "site").mkdir(parents=True)
    (tmp_path / ".device_cache" / "site" / ".installed").touch()
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "nvidia-smi").write_text("#!/bin/sh\necho 'Stand-in GPU'\n")
    (bin_dir / "nvidia-smi").chmod(0o755)
    return dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}")


def test_every_runner_parses_and_sources_the_shared_preamble():
    for name in SCRIPTS:
        path = os.path.join(ROOT, "experiments", name)
        assert subprocess.run(["bash", "-n", path]).returncode == 0, name
        if name not in ("device_env.sh", "device_carry.sh", "pack_behaviour_run.sh",
                        "split_for_return.sh", "pack_warp.sh"):  # helpers
            assert '. "$(dirname "$0")/device_env.sh"' in open(path).read(), name


def test_device_env_sets_the_paths_and_writes_card_txt(tmp_path):
    """In a copy of the layout (sources, installed wheels marked done, a stand-in nvidia-smi):
    the exports, $out and card.txt's card, date and sources hash (sha256 of the sorted files'
    sha256sum lines, 16 hex digits)."""
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "a.py").write_text("x = 1\n")
    out = tmp_path / "out"
    out.mkdir()
    env = dict(_stand_in_layout(tmp_path, ("device_env.sh",)), OUT=str(out))
    env.pop("QGDP_DATA_DIR", None)
    p = subprocess.run(["bash", "-c", '. experiments/device_env.sh; echo "$PYTHONPATH|'
                        '$QGDP_DATA_DIR|$JAX_COMPILATION_CACHE_DIR|$out|$src_hash"'],
                       cwd=tmp_path, env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    cache = tmp_path / ".device_cache"
    pythonpath, data, xla, got_out, src_hash = p.stdout.strip().split("|")
    assert pythonpath == f"{cache}/site:{tmp_path}/src:{tmp_path}"
    assert (data, xla, got_out) == (f"{cache}/data", f"{cache}/xla", str(out))
    files = sorted(["experiments/device_env.sh", "src/a.py"])
    lines = "".join(f"{hashlib.sha256((tmp_path / f).read_bytes()).hexdigest()}  {f}\n"
                    for f in files)
    assert src_hash == hashlib.sha256(lines.encode()).hexdigest()[:16]
    card = (out / "card.txt").read_text().splitlines()
    assert card[0] == "Stand-in GPU" and card[2] == f"sources {src_hash}" and "UTC" in card[1]


def test_device_antmaze_refuses_an_unknown_mode_before_installing_anything(tmp_path):
    script = os.path.join(ROOT, "experiments", "device_antmaze.sh")
    p = subprocess.run(["bash", script, "100", "train"], cwd=tmp_path, capture_output=True,
                       text=True)
    assert p.returncode == 2 and p.stderr.strip() == "unknown mode train (expert|evaluate|build)"
    assert list(tmp_path.iterdir()) == []          # no .device_cache, no card.txt


def test_device_parallel_runs_every_job_with_its_share_and_packs_each_folder(tmp_path):
    """Two jobs of a stand-in runner: each gets the budget, its words, its own OUT and 0.45 of
    the card's memory; each folder comes back as NAME.tar.gz holding the job's files and
    card.txt; the log has an exit line per job (the runner's own status)."""
    import tarfile
    env = _stand_in_layout(tmp_path)
    (tmp_path / "experiments" / "device_fake.sh").write_text(
        '. "$(dirname "$0")/device_env.sh"\n'
        'echo "$* $XLA_PYTHON_CLIENT_MEM_FRACTION" > "$out/args.txt"\n'
        '[ "$3" = one ] || exit 3\n')
    out = tmp_path / "out"
    out.mkdir()
    p = subprocess.run(["bash", "experiments/device_parallel.sh", "90", "fake train one",
                        "fake train two x"], cwd=tmp_path, env=dict(env, OUT=str(out)),
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in out.iterdir()) == [
        "card.txt", "fake_train_one.tar.gz", "fake_train_two_x.tar.gz", "parallel_log.txt"]
    for name, args in (("fake_train_one", "90 train one 0.45"),
                       ("fake_train_two_x", "90 train two x 0.45")):
        with tarfile.open(out / f"{name}.tar.gz") as tar:
            members = {m.name.lstrip("./") for m in tar.getmembers() if m.isfile()}
            assert members == {"args.txt", "card.txt", "runner_stdout.txt"}
            assert tar.extractfile("./args.txt").read().decode().strip() == args
    log = (out / "parallel_log.txt").read_text().splitlines()
    ends = sorted(line.split()[1] + " " + line.split()[-1] for line in log
                  if line.startswith("end "))
    assert ends == ["fake_train_one 0", "fake_train_two_x 3"]


def test_device_parallel_refuses_a_bad_job_list_in_one_line(tmp_path):
    env = _stand_in_layout(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    for args, msg in (
            (["90"], "usage: device_parallel.sh BUDGET_S \"RUNNER MODE [ARG ...]\" [...]"),
            (["x", "suite a"], "usage: device_parallel.sh BUDGET_S "
                               "\"RUNNER MODE [ARG ...]\" [...]"),
            (["90", "nope train"], "unknown runner 'nope' in job 'nope train' "
                                   "(behaviour|antmaze|suite)"),
            (["90", "parallel a"], "unknown runner 'parallel' in job 'parallel a' "
                                   "(behaviour|antmaze|suite)"),
            (["90"] + [f"env {i}" for i in range(8)], "at most 7 jobs (8 given): the tool "
                                                      "returns 8 files")):
        p = subprocess.run(["bash", "experiments/device_parallel.sh", *args], cwd=tmp_path,
                           env=dict(env, OUT=str(out)), capture_output=True, text=True)
        assert (p.returncode, p.stderr.strip()) == (2, msg), args
    assert list(out.iterdir()) == []                  # nothing written


def test_slim_wheels_drops_the_gui_parts_and_their_record_lines(tmp_path):
    """A constructed wheel: the dropped members and their RECORD lines go, every other member
    keeps its bytes; a second pass leaves the file byte for byte; a wheel with nothing to drop
    is not rewritten."""
    import zipfile
    from experiments import slim_wheels
    keep = {"mujoco/__init__.py": b"x = 1\n", "mujoco/libmujoco.so.3": b"\x7fELF" * 100,
            "mujoco/mjx/_src/io.py": b"y = 2\n"}
    drop = {"mujoco/experimental/studio/ux.so": b"z" * 1000,
            "mujoco/_simulate.cpython-312.so": b"s" * 500,
            "mujoco/_render_filament.cpython-312.so": b"f" * 500,
            "mujoco/mjx/test_data/humanoid.xml": b"<mujoco/>"}
    record = "".join(f"{n},sha256=x,{len(b)}\n" for n, b in {**keep, **drop}.items())
    record += "mujoco-3.17.0.dist-info/RECORD,,\n"
    wheel = tmp_path / "mujoco-3.17.0-cp312-cp312-linux_x86_64.whl"
    with zipfile.ZipFile(wheel, "w") as z:
        for n, b in {**keep, **drop}.items():
            z.writestr(n, b)
        z.writestr("mujoco-3.17.0.dist-info/RECORD", record)
    other = tmp_path / "brax-0.14.2-py3-none-any.whl"
    with zipfile.ZipFile(other, "w") as z:
        z.writestr("brax/__init__.py", b"")
    other_bytes = other.read_bytes()
    assert slim_wheels.main([str(tmp_path)]) == 0
    with zipfile.ZipFile(wheel) as z:
        assert sorted(z.namelist()) == sorted([*keep, "mujoco-3.17.0.dist-info/RECORD"])
        assert all(z.read(n) == b for n, b in keep.items())
        lines = z.read("mujoco-3.17.0.dist-info/RECORD").decode().splitlines()
    assert [l.split(",")[0] for l in lines] == [*keep, "mujoco-3.17.0.dist-info/RECORD"]
    once = wheel.read_bytes()
    assert slim_wheels.main([str(tmp_path)]) == 0
    assert wheel.read_bytes() == once and other.read_bytes() == other_bytes
    assert slim_wheels.main([str(tmp_path / "missing")]) == 2


def test_device_carry_takes_each_jobs_resume_state_and_nothing_else(tmp_path):
    """From two job tars: the run tarball and the expert's state land in .device_carry/, the
    logs do not; a run folder is packed as its newest state; a folder of neither is exit 2."""
    import tarfile
    calls = tmp_path / "files"
    calls.mkdir()
    for name, members in (("behaviour_train_hopper", ("hopper_run.tar.gz", "hopper_log.txt")),
                          ("antmaze_expert", ("ant_expert_state.npz", "ant_expert.npz",
                                              "expert_log.txt"))):
        folder = tmp_path / name
        folder.mkdir()
        for m in members:
            (folder / m).write_text(m)
        with tarfile.open(calls / f"{name}.tar.gz", "w:gz") as tar:
            tar.add(folder, arcname=".")
    script = os.path.join(ROOT, "experiments", "device_carry.sh")
    p = subprocess.run(["bash", script, str(calls)], cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    carry = tmp_path / ".device_carry"
    assert sorted(f.name for f in carry.iterdir()) == ["ant_expert_state.npz", "hopper_run.tar.gz"]
    assert (carry / "hopper_run.tar.gz").read_text() == "hopper_run.tar.gz"
    # a behaviour run folder trained elsewhere: curve, snapshots, the newest light checkpoint
    run = tmp_path / "walker2d_run"
    for f in ("walker2d_curve.json", "walker2d_policies.npz", "light/44800/a", "light/51200/b",
              "full/51200/c"):
        (run / f).parent.mkdir(parents=True, exist_ok=True)
        (run / f).write_text(f)
    p = subprocess.run(["bash", script, str(run)], cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    with tarfile.open(carry / "walker2d_run.tar.gz") as tar:
        assert sorted(m.name for m in tar.getmembers() if m.isfile()) == [
            "light/51200/b", "walker2d_curve.json", "walker2d_policies.npz"]
    empty = tmp_path / "empty"
    empty.mkdir()
    p = subprocess.run(["bash", script, str(empty)], cwd=tmp_path, capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.strip() == (f"{empty}: not a job tar (NAME.tar.gz), a folder of them or a "
                                "behaviour run folder")
    # one job tar named alone: that job's state only
    shutil.rmtree(carry)
    p = subprocess.run(["bash", script, str(calls / "antmaze_expert.tar.gz")], cwd=tmp_path,
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert sorted(f.name for f in carry.iterdir()) == ["ant_expert_state.npz"]


def test_runners_exit_with_the_trainers_status(tmp_path):
    """device_antmaze.sh expert and device_behaviour.sh train with a stand-in python that
    exits 3 (a cut run): each runner exits 3 and logs it, so device_parallel.sh's log shows
    the trainer's status."""
    env = _stand_in_layout(tmp_path)
    for name in ("device_antmaze.sh", "device_behaviour.sh", "pack_behaviour_run.sh"):
        shutil.copy(os.path.join(ROOT, "experiments", name), tmp_path / "experiments")
    (tmp_path / "bin" / "python").write_text("#!/bin/sh\nexit 3\n")
    (tmp_path / "bin" / "python").chmod(0o755)
    for args, log in ((["device_antmaze.sh", "100", "expert"], "expert_log.txt"),
                      (["device_behaviour.sh", "100", "train", "hopper"], "hopper_log.txt")):
        out = tmp_path / ("out_" + args[0])
        out.mkdir()
        p = subprocess.run(["bash", f"experiments/{args[0]}", *args[1:]], cwd=tmp_path,
                           env=dict(env, OUT=str(out)), capture_output=True, text=True)
        assert p.returncode == 3, (args, p.stderr)
        assert " exit 3 at " in (out / log).read_text()


def test_device_suite_builds_each_specs_datasets_with_the_datasets_cli_first(tmp_path):
    """device_suite.sh runs `experiments.datasets info TASK` (deterministic GPU builds) for
    every task of a spec before its suite run, with the recipe TRAIN_ARGS names (none for an
    AntMaze task: its sets have no recipe)."""
    env = _stand_in_layout(tmp_path, ("device_env.sh", "device_suite.sh"))
    calls = tmp_path / "calls.txt"
    (tmp_path / "bin" / "python").write_text(
        '#!/bin/sh\nif [ "$1" = -c ]; then echo hopper-medium walker2d-medium antmaze-umaze; exit 0; fi\n'
        f'echo "$@" >> {calls}\n')
    (tmp_path / "bin" / "python").chmod(0o755)
    for train_args, want in (("", []), ("--recipe v1 --no-progress", ["--recipe", "v1"])):
        out = tmp_path / f"out{len(want)}"
        out.mkdir()
        calls.write_text("")
        p = subprocess.run(["bash", "experiments/device_suite.sh", "100", "table1:3@0"],
                           cwd=tmp_path, capture_output=True, text=True,
                           env=dict(env, OUT=str(out), TRAIN_ARGS=train_args))
        assert p.returncode == 0, p.stderr
        lines = calls.read_text().splitlines()
        tasks = ("hopper-medium", "walker2d-medium", "antmaze-umaze")
        assert [ln.split()[:4] for ln in lines[:3]] == [
            ["-m", "experiments.datasets", "info", t] for t in tasks]
        for ln, task in zip(lines[:3], tasks):
            words = ln.split()
            recipe = [] if task.startswith("antmaze-") else want
            assert words[4:4 + len(recipe)] == recipe and "--json-out" in words
            assert ("--recipe" in words) == bool(recipe)
        assert lines[3].split()[:3] == ["-m", "experiments.suite", "run"] and len(lines) == 4


def test_behaviour_runner_defers_scoring_on_request(tmp_path):
    """DEFER_SCORING=1: device_behaviour.sh train passes --defer-scoring to the trainer (with
    the GPU settings: 1024 envs, in-loop eval groups) and exits with its status 4 (trained)."""
    env = _stand_in_layout(tmp_path)
    for name in ("device_behaviour.sh", "pack_behaviour_run.sh"):
        shutil.copy(os.path.join(ROOT, "experiments", name), tmp_path / "experiments")
    args_file = tmp_path / "args.txt"
    (tmp_path / "bin" / "python").write_text(f'#!/bin/sh\necho "$@" > {args_file}\nexit 4\n')
    (tmp_path / "bin" / "python").chmod(0o755)
    for defer in ("0", "1"):
        out = tmp_path / f"out{defer}"
        out.mkdir()
        p = subprocess.run(["bash", "experiments/device_behaviour.sh", "100", "train", "ant"],
                           cwd=tmp_path, env=dict(env, OUT=str(out), DEFER_SCORING=defer),
                           capture_output=True, text=True)
        assert p.returncode == 4, p.stderr
        words = args_file.read_text().split()
        assert words[words.index("--num-envs") + 1] == "1024"
        assert words[words.index("--eval-groups") + 1] == "8"
        assert ("--defer-scoring" in words) == (defer == "1")


def test_device_carry_slim_holds_the_snapshots_here(tmp_path):
    """--slim: the run tarball in .device_carry/ keeps its record and newest light checkpoint,
    its snapshots go to .device_held/ENV_policies.npz (merged with what is there), and the
    record says how many are held and the last one's step."""
    import json
    import tarfile
    import numpy as np
    from experiments import behaviour
    from qgdp_jax.data import behaviour_sac as sac
    run = tmp_path / "hopper_run"
    (run / "light" / "60").mkdir(parents=True)
    (run / "light" / "60" / "x").write_text("ckpt")
    steps = [20, 40, 60]
    snaps = [{"Dense_0/kernel": np.full((2, 2), i, np.float16)} for i in range(3)]
    cfg = sac.SACConfig()
    behaviour._write_snapshots(str(run / "hopper_policies.npz"), steps, snaps, cfg)
    rec = dict(config=json.loads(json.dumps(cfg._asdict())), env_steps=60,
               curve=[{"env_steps": t} for t in steps])
    (run / "hopper_curve.json").write_text(json.dumps(rec))
    calls = tmp_path / "files"
    calls.mkdir()
    job = tmp_path / "job"
    job.mkdir()
    subprocess.run(["bash", os.path.join(ROOT, "experiments", "pack_behaviour_run.sh"), "hopper",
                    str(run), str(job / "hopper_run.tar.gz")], check=True)
    with tarfile.open(calls / "behaviour_train_hopper.tar.gz", "w:gz") as tar:
        tar.add(job, arcname=".")
    env = dict(os.environ, PYTHON=sys.executable, PYTHONPATH=f"{ROOT}:{ROOT}/src")
    p = subprocess.run(["bash", os.path.join(ROOT, "experiments", "device_carry.sh"), "--slim",
                        str(calls)], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    with tarfile.open(tmp_path / ".device_carry" / "hopper_run.tar.gz") as tar:
        names = sorted(m.name for m in tar.getmembers() if m.isfile())
        carried = json.load(tar.extractfile("hopper_curve.json"))
    assert names == ["hopper_curve.json", "light/60/x"]
    assert carried["snapshots_held_back"] == {"count": 3, "last_step": 60}
    got_steps, got = behaviour.read_snapshots(
        str(tmp_path / ".device_held" / "hopper_policies.npz"))
    assert got_steps == steps and [int(s["Dense_0/kernel"][0, 0]) for s in got] == [0, 1, 2]


def test_a_returned_file_over_the_limit_comes_in_parts_and_device_carry_joins_them(tmp_path):
    """split_for_return.sh cuts a file over PART_BYTES into NAME.part00, .part01, ... (the
    device tool returns files of at most 16 MiB) and leaves a smaller one whole; device_carry.sh
    joins the parts of a returned folder back, byte for byte, and takes a device_behaviour.sh
    ENV_run.tar.gz as it is."""
    import tarfile
    run = tmp_path / "run"
    (run / "light" / "64").mkdir(parents=True)
    (run / "ant_curve.json").write_text("{}")
    (run / "light" / "64" / "ckpt").write_bytes(os.urandom(5000))   # incompressible
    files = tmp_path / "files"
    files.mkdir()
    subprocess.run(["bash", os.path.join(ROOT, "experiments", "pack_behaviour_run.sh"), "ant",
                    str(run), str(files / "ant_run.tar.gz")], check=True)
    whole = (files / "ant_run.tar.gz").read_bytes()
    (files / "card.txt").write_text("card")
    small = tmp_path / "small.txt"
    small.write_text("x" * 100)
    split = os.path.join(ROOT, "experiments", "split_for_return.sh")
    p = subprocess.run(["bash", split, str(files / "ant_run.tar.gz"), str(small)],
                       env=dict(os.environ, PART_BYTES="2000"), capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    parts = sorted(f.name for f in files.iterdir() if ".part" in f.name)
    assert parts == [f"ant_run.tar.gz.part{i:02d}" for i in range(len(parts))] and len(parts) >= 3
    assert all((files / n).stat().st_size <= 2000 for n in parts)
    assert not (files / "ant_run.tar.gz").exists() and small.read_text() == "x" * 100
    os.chmod(files, 0o555)   # the tool's files_at folder is read-only
    try:
        p = subprocess.run(["bash", os.path.join(ROOT, "experiments", "device_carry.sh"),
                            str(files)], cwd=tmp_path, capture_output=True, text=True)
    finally:
        os.chmod(files, 0o755)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / ".device_carry" / "ant_run.tar.gz").read_bytes() == whole
    assert sorted(f.name for f in (tmp_path / ".device_carry").iterdir()) == ["ant_run.tar.gz"]
    with tarfile.open(tmp_path / ".device_carry" / "ant_run.tar.gz") as tar:
        assert sorted(m.name for m in tar.getmembers() if m.isfile()) == [
            "ant_curve.json", "light/64/ckpt"]


def test_device_warp_waits_for_every_part_then_unpacks_once_and_runs_the_bench(tmp_path):
    """device_warp.sh: exit 3 naming the missing part while one is missing (no unpacking, no
    bench); with all parts, the package unpacked once into .device_cache/site_warp, put first
    on PYTHONPATH, and bench_warp run with the default flags and its JSON in $OUT."""
    env = _stand_in_layout(tmp_path, ("device_env.sh", "device_warp.sh"))
    for name in ("__init__.py", "common.py", "carry_parts.py"):
        shutil.copy(os.path.join(ROOT, "experiments", name), tmp_path / "experiments")
    calls = tmp_path / "calls.txt"
    (tmp_path / "bin" / "python").write_text(
        '#!/bin/sh\nif [ "$2" = experiments.carry_parts ]; then '
        f'exec {sys.executable} "$@"; fi\necho "$PYTHONPATH $@" >> {calls}\n')
    (tmp_path / "bin" / "python").chmod(0o755)
    pkg = tmp_path / "pkg_src" / "warp"
    pkg.mkdir(parents=True)
    (pkg / "warp.so").write_bytes(os.urandom(5000))
    parts = tmp_path / ".carry_parts" / "warp"
    from experiments import carry_parts
    carry_parts.pack(str(tmp_path / "pkg_src"), str(parts), 2048 / carry_parts.MIB)
    os.replace(parts / "part001", tmp_path / "part001")
    out = tmp_path / "out"
    out.mkdir()
    run = lambda: subprocess.run(["bash", "experiments/device_warp.sh", "300"], cwd=tmp_path,
                                 env=dict(env, OUT=str(out)), capture_output=True, text=True)
    p = run()
    assert p.returncode == 3, p.stderr
    assert "missing: part001" in p.stdout.splitlines()
    site = tmp_path / ".device_cache" / "site_warp"
    assert not site.exists() and not calls.exists()
    os.replace(tmp_path / "part001", parts / "part001")
    for _ in range(2):
        p = run()
        assert p.returncode == 0, p.stderr
        assert (site / "warp" / "warp.so").read_bytes() == (pkg / "warp.so").read_bytes()
        (site / "marker").touch()   # a second call must not unpack again
    assert (site / "marker").exists()
    lines = calls.read_text().splitlines()
    assert len(lines) == 2
    pythonpath, *words = lines[0].split()
    assert pythonpath.split(":")[0] == str(site)
    assert words == ["-m", "experiments.bench_warp", "--batch", "700", "7000", "--steps", "200",
                     "--parity-steps", "300", "--json-out", f"{out}/bench_warp.json"]
