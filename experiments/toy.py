"""Section 5 toy-bandit study (Figures 1-3 analogues and summary.json).

    python -m experiments.toy [--quick] --out DIR

Writes DIR/summary.json (one record per dataset x method x setting), DIR/run_info.json
(settings, stage times, final losses, dataset metrics) and DIR/figure{1,2,3}.png.
All logic lives in ``qgdp_jax.studies.toy``; this is only the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

from experiments.common import write_json


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small smoke-test run (<= 3 min)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    p.add_argument("--cache-dir", default=os.environ.get(
        "QGDP_JAX_CACHE", str(Path.home() / ".cache" / "qgdp_jax" / "xla")),
        help="persistent XLA compilation cache ('' disables)")
    return p.parse_args(argv)


def main(argv=None) -> list[dict]:
    args = parse_args(argv)
    import jax
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    from tqdm import tqdm
    from qgdp_jax.studies import toy

    settings = dataclasses.replace(toy.QUICK if args.quick else toy.FULL, seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    stages_per_dataset = 11
    t0 = time.time()
    with tqdm(total=stages_per_dataset * len(settings.datasets), desc="toy study",
              unit="stage") as bar:
        def progress(stage):
            bar.set_postfix_str(stage)
            bar.update(1)
        records, samples, info = toy.run_study(settings, progress)
    train_s = time.time() - t0
    write_json(str(args.out / "summary.json"), records, indent=1)
    if not args.no_figures:
        toy.plot_figure1(info["data"], args.out / "figure1.png")
        toy.plot_figure2(info["data"], samples, settings, args.out / "figure2.png")
        if "increasing" in settings.datasets:
            toy.plot_figure3(info["data"], samples, settings, args.out / "figure3.png")
    run_info = {"quick": args.quick, "settings": dataclasses.asdict(settings),
                "study_seconds": train_s, "total_seconds": time.time() - t0,
                "stage_seconds": info["times_s"], "final_losses": info["losses"],
                "dataset_metrics": info["data_metrics"], "jax_backend": jax.default_backend()}
    write_json(str(args.out / "run_info.json"), run_info, indent=1)
    print(f"wrote {len(records)} records to {args.out}/summary.json in {time.time() - t0:.0f} s")
    return records


if __name__ == "__main__":
    main()
