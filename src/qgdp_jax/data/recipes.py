"""Dataset recipe versions (v1: brax MJX physics, v2: Gymnasium-v5 physics), their committed
sha256 fingerprints, and the XLA CPU settings that make a CPU build reproducible bit for bit.

* ``v1`` (``GENERATOR_VERSION`` 1): brax's MJX envs (``qgdp_jax.envs``), D4RL-schema hdf5 in
  the cache; the existing results name these files. Stays buildable and loadable.
* ``v2``: generated and evaluated in ``qgdp_jax.envs.gym_mjx`` (Hopper/Walker2d/HalfCheetah/Ant-v5
  observations and rewards), behaviour artefacts in ``assets/behaviour_v2/``, stored as Minari
  datasets ``mjx/ENV/KIND-v2`` under ``$QGDP_DATA_DIR/minari`` (D4RL hdf5 is an export). The
  committed ``assets/recipes/v2.json`` holds per env the D4RL sizes the sets must reach and the
  content sha256 of every built set per platform; a build that does not reproduce a committed
  digest is refused (``RecipeMismatchError``) unless the caller accepts it.

``DEFAULT_RECIPE`` is ``"v2"``: hopper's, walker2d's and halfcheetah's behaviour artefacts
and digests are committed (ant's set is built once its artefact is; until then an ant-* task
of v2 fails with one line naming the missing artefact). ``experiments.train`` scores a policy
trained on generated data in the physics of its recipe (``generated.eval_target``).

Why CPU bytes differed between machines: XLA:CPU compiles for the host's instruction set
(LLVM ``-mcpu=native`` features). On an AVX-512 host the vectorized loops (reductions, the
small dots MJX's solver is made of) run 16 floats wide instead of 8, which reorders the float
additions, so the same program rounds differently, and the chaotic dynamics amplify that.
``--xla_cpu_max_isa=AVX2`` caps the features XLA may use; every 2-core x86 machine the project
builds on has AVX2 + FMA. ``pin_cpu_isa()`` adds the flag to ``XLA_FLAGS``; it must run before
JAX creates its CPU client (``experiments.datasets`` calls it first thing). The cap is not
enough on its own: a set whose rollout replays the SAC training gave other bytes on two AVX2
machines with the same code, so CPU digests are committed per CPU class
(``platform_key``: ``cpu-AVX2-<cpu_tag>``) and compared only within it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from importlib import resources

import numpy as np

from qgdp_jax.data import DataError

RECIPES = ("v1", "v2")
DEFAULT_RECIPE = "v2"
CPU_ISA = "AVX2"
_ISA_FLAG = "--xla_cpu_max_isa"
_GPU_DET_FLAG = "--xla_gpu_deterministic_ops"
CONTENT_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals",
                "timeouts")


class RecipeMismatchError(DataError):
    """A build does not reproduce the sha256 its committed recipe names."""


def check_recipe(recipe: str | None) -> str:
    r = DEFAULT_RECIPE if recipe is None else str(recipe)
    if r not in RECIPES:
        raise DataError(f"unknown dataset recipe {recipe!r}; known: {', '.join(RECIPES)}")
    return r


def recipe_path(recipe: str) -> str:
    return str(resources.files("qgdp_jax").joinpath(f"assets/recipes/{recipe}.json"))


def load_recipe(recipe: str) -> dict:
    """The committed recipe table of ``recipe`` (v2 only; v1 is the code of GENERATOR_VERSION 1)."""
    recipe = check_recipe(recipe)
    with open(recipe_path(recipe)) as f:
        return json.load(f)


# ----------------------------------------------------------------------------- CPU ISA

def _flag_value(name: str, flags: str | None = None, bare: str | None = None) -> str | None:
    """The value of XLA flag ``name`` in ``flags`` (default ``$XLA_FLAGS``): the last
    ``name=VALUE`` wins, as in XLA; a bare ``name`` counts as ``bare`` (None: not at all)."""
    flags = os.environ.get("XLA_FLAGS", "") if flags is None else flags
    value = None
    for tok in flags.split():
        if tok.startswith(name + "="):
            value = tok.split("=", 1)[1]
        elif tok == name and bare is not None:
            value = bare
    return value


def _add_flag(caller: str, name: str, value: str, strict: bool) -> bool:
    """Append ``name=value`` to ``XLA_FLAGS`` if JAX's backends do not exist yet (XLA reads its
    flags once, when the first client is created); else raise, or with ``strict=False`` leave
    ``XLA_FLAGS`` alone and return False."""
    from jax._src import xla_bridge
    if xla_bridge.backends_are_initialized():
        if not strict:
            return False
        raise RuntimeError(f"{caller}: JAX is already initialised; set "
                           f"XLA_FLAGS={name}={value} before the first JAX computation")
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" {name}={value}").strip()
    return True


def isa_cap(flags: str | None = None) -> str | None:
    """The ``--xla_cpu_max_isa`` value in ``flags`` (default ``$XLA_FLAGS``), or None."""
    cap = _flag_value(_ISA_FLAG, flags)
    return None if cap is None else cap.upper()


def pin_cpu_isa(isa: str = CPU_ISA, strict: bool = True) -> str | None:
    """Add ``--xla_cpu_max_isa=ISA`` to ``XLA_FLAGS`` unless a cap is already set (an explicit
    one wins); returns the cap in force. If JAX's backends already exist (XLA reads its flags
    once, when the first client is created) it raises, or with ``strict=False`` leaves
    ``XLA_FLAGS`` alone and returns None (builds then report platform ``cpu-native``)."""
    have = isa_cap()
    if have is not None:
        return have
    return isa if _add_flag("pin_cpu_isa", _ISA_FLAG, isa, strict) else None


def gpu_deterministic(flags: str | None = None) -> bool:
    """Whether ``flags`` (default ``$XLA_FLAGS``) turn on ``--xla_gpu_deterministic_ops``
    (the last occurrence wins, as in XLA)."""
    return (_flag_value(_GPU_DET_FLAG, flags, bare="true") or "").lower() in ("true", "1")


def pin_gpu_determinism(strict: bool = True) -> bool:
    """Add ``--xla_gpu_deterministic_ops=true`` to ``XLA_FLAGS`` unless the flag is already
    given (an explicit ``=false`` wins); returns whether it is in force. GPU scatter-adds and
    reductions otherwise run in an order that changes from run to run, so the same build on
    the same card gives other bytes; the flag leaves CPU programs unchanged. Like
    ``pin_cpu_isa`` it must run before JAX's backends exist (else raises, or with
    ``strict=False`` returns the flag's current state)."""
    if _flag_value(_GPU_DET_FLAG, bare="true") is not None:
        return gpu_deterministic()
    return _add_flag("pin_gpu_determinism", _GPU_DET_FLAG, "true", strict)


def _cpu_fields() -> dict:
    """The first processor's ``model name``, ``cpu family``, ``model`` and ``flags`` in
    ``/proc/cpuinfo`` ({} where there is none)."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                k, _, v = line.partition(":")
                k = k.strip()
                if k in ("model name", "cpu family", "model", "flags") and k not in fields:
                    fields[k] = v.strip()
                if not line.strip() and fields:
                    break  # the first processor's block is enough
    except OSError:
        pass
    return fields


def host_cpu() -> str:
    """The build machine's CPU, as the bytes depend on it: ``/proc/cpuinfo``'s model name,
    family and model, and whether it has AVX-512 (e.g. ``AMD EPYC, family 26 model 2,
    avx512f``); ``platform.processor()`` where there is no ``/proc/cpuinfo``."""
    fields = _cpu_fields()
    if not fields:
        import platform
        return platform.processor() or platform.machine()
    avx = "avx512f" if "avx512f" in fields.get("flags", "").split() else "no avx512f"
    return (f"{fields.get('model name', '?')}, family {fields.get('cpu family', '?')} "
            f"model {fields.get('model', '?')}, {avx}")


def cpu_tag() -> str:
    """A short name of the CPU class for a platform key: model name, family and model, e.g.
    ``AMD_EPYC-f26m2`` (letters, digits and ``_`` only)."""
    fields = _cpu_fields()
    if not fields:
        import platform
        name, fam = platform.processor() or platform.machine(), ""
    else:
        name = fields.get("model name", "unknown")
        fam = f"-f{fields.get('cpu family', '?')}m{fields.get('model', '?')}"
    return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", name)).strip("_") + fam


def platform_key() -> str:
    """Which platform class a build's bytes belong to: ``cpu-AVX2-<cpu_tag>`` (XLA capped to
    AVX2, on one CPU class: the same code on another CPU gave other bytes for a set whose
    rollout runs the SAC training, docs/datasets_v2.md), ``cpu-native`` (uncapped),
    ``gpu-<device kind>`` (deterministic GPU ops), or ``gpu-<device kind>-nondeterministic``
    (bytes that change from run to run). ``cpu-native`` and nondeterministic builds are never
    compared with a committed digest nor recorded."""
    import jax
    d = jax.devices()[0]
    if d.platform == "cpu":
        cap = isa_cap()
        return f"cpu-{cap}-{cpu_tag()}" if cap else "cpu-native"
    key = f"{d.platform}-{d.device_kind.replace(' ', '_')}"
    return key if gpu_deterministic() else key + "-nondeterministic"


# ----------------------------------------------------------------------------- fingerprints

def content_sha256(arrays: dict) -> str:
    """sha256 of a dataset's content, independent of its container: for each D4RL key in
    order, its name, dtype (float32 / bool as stored), shape and C-order bytes."""
    h = hashlib.sha256()
    for k in CONTENT_KEYS:
        v = np.asarray(arrays[k])
        v = v.astype(bool) if k in ("terminals", "timeouts") else v.astype(np.float32)
        v = np.ascontiguousarray(v)
        h.update(f"{k}:{v.dtype.str}:{v.shape};".encode())
        h.update(v.tobytes())
    return h.hexdigest()


def committed_sha256(table: dict, task: str, seed: int, platform: str, layout: str):
    """The digest the recipe commits for (task, seed, platform, layout), or None."""
    return table.get("sha256", {}).get(f"{task}-seed{seed}", {}).get(f"{platform}/{layout}")


def check_committed(table: dict, task: str, seed: int, platform: str, layout: str,
                    digest: str, accept: bool = False) -> str:
    """'match' | 'unrecorded' | 'accepted-mismatch'; raises RecipeMismatchError otherwise."""
    want = committed_sha256(table, task, seed, platform, layout)
    if want is None:
        return "unrecorded"
    if want == digest:
        return "match"
    if accept:
        return "accepted-mismatch"
    raise RecipeMismatchError(
        f"{task} (seed {seed}, {platform}, {layout}) does not reproduce the committed recipe: "
        f"sha256 {digest[:16]}... != {want[:16]}... in {os.path.basename(recipe_path('v2'))}; "
        f"nothing was written (pass --accept-sha256-mismatch to keep it)")


def recordable(platform: str, layout: str) -> bool:
    """Whether a build on ``platform`` with ``layout`` gives bytes another build reproduces."""
    return (platform != "cpu-native" and not platform.endswith("-nondeterministic")
            and not layout.endswith("-custom"))


def record_sha256(rows: list, path: str | None = None) -> dict:
    """Write the content sha256 of built v2 sets (``datasets info --recipe v2`` rows: task,
    seed, platform, layout, sha256) into the recipe file (default: the package's v2.json);
    an entry that is already there with another digest is an error, not overwritten, and so is
    a row whose bytes no other build would reproduce (``cpu-native``, a nondeterministic GPU
    build, a ``-custom`` layout). Nothing is written unless every row is accepted."""
    path = path or recipe_path("v2")
    with open(path) as f:
        table = json.load(f)
    shas = table.setdefault("sha256", {})
    need = ("task", "seed", "platform", "layout", "sha256")
    for r in rows:
        if not isinstance(r, dict) or any(k not in r for k in need):
            raise DataError(f"record_sha256: every row is a `datasets info --recipe v2` result "
                            f"with {', '.join(need)}; got {str(r)[:60]!r}")
        if r.get("recipe") != "v2":
            raise DataError(f"{r.get('task')}: not a v2 row (recipe {r.get('recipe')!r})")
        if not recordable(r["platform"], r["layout"]):
            raise DataError(f"{r['task']}: {r['platform']}/{r['layout']} bytes are not "
                            f"reproducible by another build; not recorded")
        slot = shas.setdefault(f"{r['task']}-seed{r['seed']}", {})
        k = f"{r['platform']}/{r['layout']}"
        if slot.get(k, r["sha256"]) != r["sha256"]:
            raise RecipeMismatchError(f"{r['task']} seed {r['seed']} {k}: the recipe already "
                                      f"commits {slot[k][:16]}..., this build gave "
                                      f"{r['sha256'][:16]}...")
        slot[k] = r["sha256"]
    from qgdp_jax.util.files import atomic_open
    with atomic_open(path) as f:
        f.write(json.dumps(table, indent=1) + "\n")
    return table
