"""A folder too big for one GPU call's carry, sent in parts over several calls of one warm
machine (docs/usage.md, "A package bigger than a call"), e.g. warp-lang's 149 MB wheel beside
the tracked tree's ~40 MiB under the call's 64 MiB.

    python experiments/carry_parts.py pack FOLDER --out .carry_parts/NAME [--max-mib 12]
    python experiments/carry_parts.py check .carry_parts/NAME
    python experiments/carry_parts.py unpack .carry_parts/NAME --into DEST

``pack`` writes FOLDER's files as one xz-compressed tar (the stdlib's lzma, which the GPU
machine's Python has), cut into ``part000``, ``part001``, ... of at most ``--max-mib`` MiB,
and ``manifest.json``: each part's size and sha256, the whole archive's, and the files it
holds. Each call then carries the manifest and the parts that fit (a warm machine keeps what
earlier calls brought: ignored files already there stay). ``check`` prints the parts that are
present and sound and those still missing, and exits 1 until every part is there; ``unpack``
refuses (one line, exit 2) a missing or damaged part or a DEST that is not empty, else
checks the joined archive's sha256 and extracts it into DEST. Packing the same files twice
gives the same bytes (sorted names, zeroed times and owners).
"""

from __future__ import annotations

import hashlib
import io
import json
import lzma
import os
import sys
import tarfile

from experiments.common import ArgumentParser, UserError, cli_main, exit_status, write_json

MANIFEST = "manifest.json"
MIB = 1 << 20


def part_name(i: int) -> str:
    return f"part{i:03d}"


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def archive_bytes(folder: str) -> tuple[bytes, list[str]]:
    """FOLDER's regular files as an xz tar of sorted relative paths, with times, owners and
    permissions normalised (0644, 0755 where executable) so equal files give equal bytes;
    returns (archive, the paths in it). Symbolic links and empty folders are left out."""
    paths = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        for f in sorted(files):
            full = os.path.join(root, f)
            if os.path.isfile(full) and not os.path.islink(full):
                paths.append(os.path.relpath(full, folder))
    if not paths:
        raise UserError(f"pack: {folder} holds no files")
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tar:
        for rel in paths:
            full = os.path.join(folder, rel)
            info = tarfile.TarInfo(rel)
            info.size = os.path.getsize(full)
            info.mode = 0o755 if os.access(full, os.X_OK) else 0o644
            info.mtime = 0
            with open(full, "rb") as fh:
                tar.addfile(info, fh)
    raw = buf.getvalue()
    return lzma.compress(raw, preset=9 | lzma.PRESET_EXTREME), paths


def pack(folder: str, out: str, max_mib: float) -> dict:
    """Writes the parts and ``manifest.json`` into OUT (which must not hold a manifest yet);
    returns the manifest."""
    if not os.path.isdir(folder):
        raise UserError(f"pack: {folder} is not a folder")
    if max_mib <= 0:
        raise UserError(f"--max-mib must be > 0, got {max_mib}")
    if os.path.exists(os.path.join(out, MANIFEST)):
        raise UserError(f"pack: {out} already holds a {MANIFEST}; remove it or pick another "
                        "--out")
    data, paths = archive_bytes(folder)
    step = max(1, int(max_mib * MIB))
    os.makedirs(out, exist_ok=True)
    parts = []
    for i, start in enumerate(range(0, len(data), step)):
        chunk = data[start:start + step]
        with open(os.path.join(out, part_name(i)), "wb") as fh:
            fh.write(chunk)
        parts.append({"name": part_name(i), "bytes": len(chunk), "sha256": _sha256(chunk)})
    manifest = {"format": "tar.xz in parts", "bytes": len(data), "sha256": _sha256(data),
                "files": paths, "parts": parts}
    write_json(os.path.join(out, MANIFEST), manifest, indent=1)
    return manifest


def read_manifest(folder: str) -> dict:
    path = os.path.join(folder, MANIFEST)
    try:
        with open(path) as fh:
            manifest = json.load(fh)
        manifest["parts"], manifest["sha256"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UserError(f"{path}: not a carry_parts manifest ({type(e).__name__})") from None
    return manifest


def part_states(folder: str, manifest: dict) -> dict[str, str]:
    """Each part's state: ``ok`` (present, its size and sha256 as the manifest says),
    ``missing`` or ``damaged``."""
    states = {}
    for p in manifest["parts"]:
        path = os.path.join(folder, p["name"])
        if not os.path.isfile(path):
            states[p["name"]] = "missing"
            continue
        with open(path, "rb") as fh:
            data = fh.read()
        ok = len(data) == p["bytes"] and _sha256(data) == p["sha256"]
        states[p["name"]] = "ok" if ok else "damaged"
    return states


def unpack(folder: str, into: str) -> list[str]:
    """Joins the parts, checks the archive's sha256 and extracts it into INTO (new or empty);
    returns the paths extracted."""
    manifest = read_manifest(folder)
    bad = {n: s for n, s in part_states(folder, manifest).items() if s != "ok"}
    if bad:
        raise UserError(f"unpack: {len(bad)} of {len(manifest['parts'])} parts not ready "
                        f"({', '.join(f'{n} {s}' for n, s in bad.items())})")
    if os.path.isdir(into) and os.listdir(into):
        raise UserError(f"--into {into} is not empty")
    data = b"".join(open(os.path.join(folder, p["name"]), "rb").read()
                    for p in manifest["parts"])
    if _sha256(data) != manifest["sha256"]:
        raise UserError(f"unpack: the joined parts' sha256 is not the manifest's")
    os.makedirs(into, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(lzma.decompress(data)), mode="r") as tar:
        names = tar.getnames()
        tar.extractall(into, filter="data")
    return names


@cli_main
def main(argv=None):
    p = ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    a = sub.add_parser("pack", help="a folder into parts and a manifest")
    a.add_argument("folder")
    a.add_argument("--out", required=True, help="folder for the parts and manifest.json")
    a.add_argument("--max-mib", type=float, default=12.0, help="largest part, MiB")
    c = sub.add_parser("check", help="which parts are here (exit 1 until all are)")
    c.add_argument("parts")
    u = sub.add_parser("unpack", help="join, check and extract the parts")
    u.add_argument("parts")
    u.add_argument("--into", required=True)
    args = p.parse_args(argv)
    if args.command == "pack":
        m = pack(args.folder, args.out, args.max_mib)
        print(f"{len(m['files'])} files, {m['bytes'] / MIB:.1f} MiB compressed, "
              f"{len(m['parts'])} parts in {args.out}")
        return 0
    if args.command == "check":
        states = part_states(args.parts, read_manifest(args.parts))
        for state in ("ok", "missing", "damaged"):
            names = [n for n, s in states.items() if s == state]
            if names:
                print(f"{state}: {' '.join(names)}")
        return 0 if all(s == "ok" for s in states.values()) else 1
    names = unpack(args.parts, args.into)
    print(f"{len(names)} files into {args.into}")
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
