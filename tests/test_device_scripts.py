"""The GPU runners' shell (experiments/device_*.sh), run here without a GPU: their shared
preamble (device_env.sh) and the AntMaze runner's exit 2 on an unknown mode."""
import hashlib
import os
import shutil
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("device_env.sh", "device_suite.sh", "device_behaviour.sh", "device_antmaze.sh")


def test_every_runner_parses_and_sources_the_shared_preamble():
    for name in SCRIPTS:
        path = os.path.join(ROOT, "experiments", name)
        assert subprocess.run(["bash", "-n", path]).returncode == 0, name
        if name != "device_env.sh":
            assert '. "$(dirname "$0")/device_env.sh"' in open(path).read(), name


def test_device_env_sets_the_paths_and_writes_card_txt(tmp_path):
    """In a copy of the layout (sources, installed wheels marked done, a stand-in nvidia-smi):
    the exports, $out and card.txt's card, date and sources hash (sha256 of the sorted files'
    sha256sum lines, 16 hex digits)."""
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "a.py").write_text("x = 1\n")
    (tmp_path / "experiments").mkdir()
    shutil.copy(os.path.join(ROOT, "experiments", "device_env.sh"), tmp_path / "experiments")
    (tmp_path / ".device_cache" / "site").mkdir(parents=True)
    (tmp_path / ".device_cache" / "site" / ".installed").touch()
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "nvidia-smi").write_text("#!/bin/sh\necho 'Stand-in GPU'\n")
    (bin_dir / "nvidia-smi").chmod(0o755)
    out = tmp_path / "out"
    out.mkdir()
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}", OUT=str(out))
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
