"""Build a reduced dataset (2,000 transitions, 4 streams) under the XLA flags of the calling
process and print one line per recipe: ``RECIPE PLATFORM_KEY CONTENT_SHA256`` (the content
digest of the six D4RL arrays, ``recipes.content_sha256``; a v1 hdf5 file's own bytes also
depend on the h5py that wrote it). Unlike the datasets CLI it caps nothing itself, so the
caller chooses the instruction set (``experiments/isa_check.sh``, the long digest test).

    XLA_FLAGS=--xla_cpu_max_isa=AVX2 JAX_PLATFORMS=cpu \\
        python -m experiments.reduced_digest hopper-random v1 v2 --root DIR
"""

from __future__ import annotations

import sys

from experiments.common import ArgumentParser, cli_main, exit_status, output_dir

TRANSITIONS, NUM_ENVS = 2000, 4


@cli_main
def main(argv=None) -> int:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("task")
    p.add_argument("recipes", nargs="+", choices=("v1", "v2"))
    p.add_argument("--root", required=True, help="a folder for the builds (one per recipe)")
    a = p.parse_args(argv)
    output_dir(a.root, "--root")
    from experiments.datasets import check_task
    from qgdp_jax.data import generated as datasets, recipes
    for recipe in a.recipes:
        check_task(a.task, recipe)
    for recipe in a.recipes:
        root = f"{a.root}/{recipe}"
        datasets.build(a.task, 0, root, transitions=TRANSITIONS, num_envs=NUM_ENVS, recipe=recipe)
        raw = datasets.load_arrays(a.task, 0, root, recipe=recipe, build_missing=False,
                                   transitions=TRANSITIONS, num_envs=NUM_ENVS)
        print(recipe, recipes.platform_key(), recipes.content_sha256(raw), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
