"""Rewrites the GPU call's wheels (.whl/) without the parts the project never imports, so a
call's 64 MiB carry has room for run state beside the tracked tree.

    python experiments/slim_wheels.py .whl

Dropped (GUI, viewers and test models; none is imported by ``mujoco``, ``mujoco.mjx`` or brax
at import or by the project): ``mujoco/experimental/`` (studio, imgui, web client),
``mujoco/_render_filament*`` and ``mujoco/_simulate*`` (mujoco's ``__init__`` imports its
renderers under ``try``), ``mujoco/mjx/test_data/``. The RECORD keeps only the files left (pip
writes its own on install). A wheel with nothing to drop is left as it is; running twice is a
no-op.
"""
import argparse
import os
import sys
import zipfile

DROP_PREFIXES = ("mujoco/experimental/", "mujoco/_render_filament", "mujoco/_simulate",
                 "mujoco/mjx/test_data/")


def dropped(name):
    """True for a wheel member the project does not need."""
    return name.startswith(DROP_PREFIXES)


def slim(path):
    """Rewrites one wheel in place without the dropped members; returns (bytes before, after)."""
    before = os.path.getsize(path)
    with zipfile.ZipFile(path) as src:
        infos = src.infolist()
        if not any(dropped(i.filename) for i in infos):
            return before, before
        tmp = path + ".tmp"
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as dst:
            for info in infos:
                if dropped(info.filename):
                    continue
                data = src.read(info)
                if info.filename.endswith(".dist-info/RECORD"):
                    lines = data.decode().splitlines(keepends=True)
                    data = "".join(l for l in lines if not dropped(l.split(",", 1)[0])).encode()
                dst.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
    os.replace(tmp, path)
    return before, os.path.getsize(path)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("folder", help="folder of .whl files (rewritten in place)")
    a = p.parse_args(argv)
    if not os.path.isdir(a.folder):
        print(f"error: no folder {a.folder}", file=sys.stderr)
        return 2
    total = [0, 0]
    for name in sorted(os.listdir(a.folder)):
        if name.endswith(".whl"):
            b, after = slim(os.path.join(a.folder, name))
            total[0] += b
            total[1] += after
            if after != b:
                print(f"{name}: {b / 1e6:.1f} -> {after / 1e6:.1f} MB")
    print(f"all wheels: {total[0] / 1e6:.1f} -> {total[1] / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
