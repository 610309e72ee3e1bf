"""Score a checkpoint on a whole (q, lambda) grid x episodes in one compiled MJX rollout.

    python -m experiments.grid_eval --checkpoint DIR [--q 0.5,0.7 --guidance 0.3,1 --episodes 10
                                    --report-episodes 10 --seed 0 --steps 1000 --out DIR]

Default grid: the paper's 10 q x 7 lambda (Table 5 / Figure 4). Every pair is rolled out on
``--episodes`` selection episodes plus ``--report-episodes`` fresh episodes (other seeds), all in
one call. Writes OUT/grid.json, OUT/heatmap.png, OUT/score_vs_q.png and prints a table with the
oracle pair (chosen and scored on the selection episodes, as the paper reports), the held-out pair
(chosen on the selection episodes, scored on the fresh ones), for the full grid and for Table 3's
small grid. Bad input: a one-line message on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import os
import sys

from experiments.common import ArgumentParser, cli_main, output_dir


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="python -m experiments.grid_eval", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True,
                   help="checkpoint directory (qgdp_jax.runs.checkpoint)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: newest)")
    p.add_argument("--task", default=None,
                   help="task, e.g. walker2d-medium-replay (default: the checkpoint's extra.task)")
    p.add_argument("--q", default=None, help="comma-separated q values (default: paper's 10)")
    p.add_argument("--guidance", default=None,
                   help="comma-separated guidance lambda values (default: paper's 7)")
    p.add_argument("--episodes", type=int, default=10, help="selection episodes per pair")
    p.add_argument("--report-episodes", type=int, default=None,
                   help="fresh episodes per pair for the held-out score (default: --episodes; "
                        "0 = no held-out selection)")
    p.add_argument("--steps", type=int, default=1000, help="env steps per episode (D4RL: 1000)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed")
    p.add_argument("--reference", choices=("auto", "mjx", "mjx_v2", "d4rl"), default="auto",
                   help="normalization references (auto: the checkpoint's extra.reference, the "
                        "training data's; else MJX if measured, else D4RL's)")
    p.add_argument("--backend", choices=("auto", "brax", "gym", "antmaze"), default="auto",
                   help="env: brax's MJX envs (generated datasets) or the MJX port of Gymnasium v5 "
                        "(policies trained on D4RL/Minari data); auto: the checkpoint's "
                        "extra.backend")
    p.add_argument("--final-episodes", type=int, default=0,
                   help="score the oracle and held-out pairs again on N fresh episodes per seed "
                        "(AntMaze's protocol: 100; make train does so for AntMaze tasks)")
    p.add_argument("--out", default=None, help="output directory (default runs/grid_eval/TASK)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNGs")
    p.add_argument("--seeds-per-rollout", type=int, default=None,
                   help="training seeds rolled out together (default: all in one batch)")
    return p


def run(args) -> dict:
    from qgdp_jax import evaluation as ev
    from qgdp_jax.evaluation.grid import evaluate_checkpoint

    # cheap validation first (no JAX compile, no checkpoint restore)
    q_axis = ev.PAPER_Q if args.q is None else ev.parse_floats(args.q, "q")
    l_axis = ev.PAPER_GUIDANCE if args.guidance is None else ev.parse_floats(args.guidance,
                                                                              "guidance")
    q_axis, l_axis = ev.validate_grid(q_axis, l_axis)
    n_sel = args.episodes
    n_rep = n_sel if args.report_episodes is None else args.report_episodes
    if n_sel < 1:
        raise ev.EvaluationError(f"--episodes must be >= 1, got {n_sel}")
    if n_rep < 0:
        raise ev.EvaluationError(f"--report-episodes must be >= 0, got {n_rep}")
    if args.steps < 1:
        raise ev.EvaluationError(f"--steps must be >= 1, got {args.steps}")
    if args.seeds_per_rollout is not None and args.seeds_per_rollout < 1:
        raise ev.EvaluationError(f"--seeds-per-rollout must be >= 1, got {args.seeds_per_rollout}")
    if args.final_episodes < 0:
        raise ev.EvaluationError(f"--final-episodes must be >= 0, got {args.final_episodes}")
    if args.step is not None and args.step < 0:
        raise ev.EvaluationError(f"--step must be >= 0, got {args.step}")
    if args.out:
        output_dir(args.out, "--out")
    # an unset axis stays None: a baseline checkpoint's default is its knob grid
    return evaluate_checkpoint(args.checkpoint, args.step, args.task,
                               None if args.q is None else q_axis,
                               None if args.guidance is None else l_axis,
                               episodes=n_sel, report_episodes=n_rep, steps=args.steps,
                               seed=args.seed, reference=args.reference, backend=args.backend,
                               out_dir=args.out, plots=not args.no_plots,
                               seeds_per_rollout=args.seeds_per_rollout,
                               final_episodes=args.final_episodes)


@cli_main
def main(argv=None) -> int:
    run(_parser().parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())
