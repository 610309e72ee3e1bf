"""Section 5 toy-bandit study (Figures 1-3 analogues and summary.json).

    python -m experiments.toy [--quick] [--seeds S] [--label-unit lower|upper] [--qgdp-only]
        [--datasets A,B] [--compare NAME=DIR] --out DIR

Writes DIR/summary.json (one record per dataset x method x setting: each metric's mean and std
over the S seeds, and every seed's mean_reward and frac_outside), DIR/run_info.json (settings,
stage times, every seed's final losses, dataset metrics), DIR/figure{1,2,3}.png (the first seed's
samples) and DIR/figure4.png (mean reward vs q with std bands over seeds; ``--compare NAME=DIR``
adds another run's curves, e.g. the other label unit) and DIR/tables.md (the tables, mean ± std).
All logic lives in ``qgdp_jax.studies.toy``; this is only the command line.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

from experiments.common import (ArgumentParser, UserError, at_least, choice_list, cli_main,
                                exit_status, output_dir, read_json, write_json)


def parse_args(argv=None):
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small smoke-test run (2 seeds, few steps)")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--seed", type=int, default=0, help="first seed; seeds are seed..seed+S-1")
    p.add_argument("--seeds", type=int, default=None,
                   help="number of seeds S, vmapped in every stage (default 5; --quick 2)")
    p.add_argument("--label-unit", choices=("lower", "upper"), default="lower",
                   help="qGDP label of k exceeded quantiles: (k-1)/(N-1) or k/(N-1)")
    p.add_argument("--qgdp-only", action="store_true",
                   help="train qGDP-Q and qGDP-GeQ only (the baselines read no label)")
    p.add_argument("--datasets", default=None, metavar="A,B",
                   help="comma-separated subset of increasing,decreasing,middle (default all)")
    p.add_argument("--compare", action="append", default=[], metavar="NAME=DIR",
                   help="also draw DIR/summary.json's curves in figure4, named NAME")
    p.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    p.add_argument("--cache-dir", default=os.environ.get(
        "QGDP_JAX_CACHE", str(Path.home() / ".cache" / "qgdp_jax" / "xla")),
        help="persistent XLA compilation cache ('' disables)")
    args = p.parse_args(argv)
    at_least(args.seed, 0, "--seed")
    if args.seeds is not None:
        at_least(args.seeds, 1, "--seeds")
    from qgdp_jax.studies.toy import DATASETS
    if args.datasets is not None:
        args.datasets = tuple(choice_list(args.datasets, "--datasets", DATASETS))
    args.compare_runs = {}
    for item in args.compare:
        name, sep, folder = item.partition("=")
        summary = Path(folder) / "summary.json"
        if not (sep and name and summary.is_file()):
            raise UserError(f"--compare wants NAME=DIR with DIR/summary.json, got {item!r}")
        args.compare_runs[name] = read_json(str(summary), f"--compare {name}")
    output_dir(str(args.out), "--out")
    if args.cache_dir:
        output_dir(args.cache_dir, "--cache-dir")
    return args


@cli_main
def main(argv=None) -> list[dict]:
    """The study's records (2 on bad input: one line on stderr, nothing written)."""
    args = parse_args(argv)
    import jax
    if args.cache_dir:
        jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    from tqdm import tqdm
    from qgdp_jax.studies import toy

    base = toy.QUICK if args.quick else toy.FULL
    settings = dataclasses.replace(base, seed=args.seed, label_unit=args.label_unit,
                                   num_seeds=args.seeds or base.num_seeds,
                                   baselines=not args.qgdp_only,
                                   datasets=args.datasets or base.datasets)
    args.out.mkdir(parents=True, exist_ok=True)
    stages_per_dataset = toy.QGDP_STAGES + (toy.BASELINE_STAGES if settings.baselines else 0)
    t0 = time.time()
    with tqdm(total=stages_per_dataset * len(settings.datasets), desc="toy study",
              unit="stage") as bar:
        def progress(stage):
            bar.set_postfix_str(stage)
            bar.update(1)
        records, samples, info = toy.run_study(settings, progress)
    train_s = time.time() - t0
    write_json(str(args.out / "summary.json"), records, indent=1)
    (args.out / "tables.md").write_text(toy.markdown_tables(records))
    if not args.no_figures:
        toy.plot_figure1(info["data"], args.out / "figure1.png")
        if settings.baselines:
            toy.plot_figure2(info["data"], samples, settings, args.out / "figure2.png")
        if "increasing" in settings.datasets:
            toy.plot_figure3(info["data"], samples, settings, args.out / "figure3.png")
        toy.plot_reward_vs_q({f"label_unit={settings.label_unit}": records, **args.compare_runs},
                             args.out / "figure4.png")
    run_info = {"quick": args.quick, "settings": dataclasses.asdict(settings),
                "seeds": info["seeds"],
                "study_seconds": train_s, "total_seconds": time.time() - t0,
                "stage_seconds": info["times_s"], "final_losses": info["losses"],
                "dataset_metrics": info["data_metrics"], "jax_backend": jax.default_backend()}
    write_json(str(args.out / "run_info.json"), run_info, indent=1)
    print(f"wrote {len(records)} records to {args.out}/summary.json in {time.time() - t0:.0f} s")
    return records


if __name__ == "__main__":
    sys.exit(exit_status(main()))
