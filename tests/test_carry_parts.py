"""experiments.carry_parts: a folder cut into parts, checked and joined back byte for byte."""

import json
import os

import numpy as np

from experiments import carry_parts


def _folder(tmp_path):
    """A small package-like folder: incompressible bytes (so there are several parts), a text
    file in a subfolder, an executable."""
    src = tmp_path / "site"
    (src / "pkg" / "bin").mkdir(parents=True)
    (src / "pkg" / "bin" / "lib.so").write_bytes(
        np.random.default_rng(0).bytes(9000))
    (src / "pkg" / "__init__.py").write_text("VERSION = '1.0'\n")
    tool = src / "pkg" / "bin" / "tool"
    tool.write_text("#!/bin/sh\necho hi\n")
    tool.chmod(0o755)
    return src


def test_pack_cuts_parts_within_the_limit_and_unpack_restores_every_byte(tmp_path):
    src = _folder(tmp_path)
    out = tmp_path / "parts"
    max_mib = 2048 / carry_parts.MIB  # 2 KiB parts
    m = carry_parts.pack(str(src), str(out), max_mib)
    assert m["files"] == ["pkg/__init__.py", "pkg/bin/lib.so", "pkg/bin/tool"]
    sizes = [p["bytes"] for p in m["parts"]]
    assert len(sizes) == -(-m["bytes"] // 2048) >= 5  # 9 KB of random bytes do not compress
    assert all(s == 2048 for s in sizes[:-1]) and 0 < sizes[-1] <= 2048
    assert sorted(os.listdir(out)) == ["manifest.json"] + [f"part{i:03d}"
                                                          for i in range(len(sizes))]
    dest = tmp_path / "dest"
    names = carry_parts.unpack(str(out), str(dest))
    assert sorted(names) == m["files"]
    for rel in m["files"]:
        assert (dest / rel).read_bytes() == (src / rel).read_bytes()
    assert os.access(dest / "pkg" / "bin" / "tool", os.X_OK)
    assert not os.access(dest / "pkg" / "__init__.py", os.X_OK)


def test_packing_the_same_files_twice_gives_the_same_parts(tmp_path):
    src = _folder(tmp_path)
    a = carry_parts.pack(str(src), str(tmp_path / "a"), 0.01)
    os.utime(src / "pkg" / "__init__.py", (1, 1))  # times are not in the archive
    b = carry_parts.pack(str(src), str(tmp_path / "b"), 0.01)
    assert a == b
    (src / "pkg" / "__init__.py").write_text("VERSION = '1.1'\n")
    c = carry_parts.pack(str(src), str(tmp_path / "c"), 0.01)
    assert c["sha256"] != a["sha256"]


def test_check_exits_1_until_every_part_is_there(tmp_path, capsys):
    out = tmp_path / "parts"
    m = carry_parts.pack(str(_folder(tmp_path)), str(out), 2048 / carry_parts.MIB)
    held = tmp_path / "held"
    held.mkdir()
    os.replace(out / "part001", held / "part001")
    assert carry_parts.main(["check", str(out)]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert "missing: part001" in lines
    assert lines[0].startswith("ok: part000 part002")
    os.replace(held / "part001", out / "part001")
    assert carry_parts.main(["check", str(out)]) == 0
    assert capsys.readouterr().out.strip() == "ok: " + " ".join(p["name"] for p in m["parts"])


def test_unpack_refuses_a_damaged_or_missing_part_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "parts"
    carry_parts.pack(str(_folder(tmp_path)), str(out), 2048 / carry_parts.MIB)
    data = bytearray((out / "part002").read_bytes())
    data[10] ^= 1
    (out / "part002").write_bytes(bytes(data))
    os.remove(out / "part000")
    dest = tmp_path / "dest"
    assert carry_parts.main(["unpack", str(out), "--into", str(dest)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "part000 missing" in err and "part002 damaged" in err
    assert not dest.exists()


def test_refusals_leave_files_as_they_were(tmp_path, capsys):
    src = _folder(tmp_path)
    out = tmp_path / "parts"
    carry_parts.pack(str(src), str(out), 0.01)
    before = {f: (out / f).read_bytes() for f in os.listdir(out)}
    assert carry_parts.main(["pack", str(src), "--out", str(out)]) == 2  # a manifest is there
    assert carry_parts.main(["pack", str(tmp_path / "nope"), "--out", str(tmp_path / "x")]) == 2
    assert carry_parts.main(["pack", str(src), "--out", str(tmp_path / "y"),
                             "--max-mib", "0"]) == 2
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "keep").write_text("mine")
    assert carry_parts.main(["unpack", str(out), "--into", str(dest)]) == 2
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "manifest.json").write_text(json.dumps({"parts": []}))
    assert carry_parts.main(["check", str(tmp_path / "bad")]) == 2
    errs = capsys.readouterr().err.splitlines()
    assert len(errs) == 5 and all(e.startswith("error: ") for e in errs)
    assert {f: (out / f).read_bytes() for f in os.listdir(out)} == before
    assert os.listdir(dest) == ["keep"] and not (tmp_path / "x").exists()
    assert not (tmp_path / "y").exists()
