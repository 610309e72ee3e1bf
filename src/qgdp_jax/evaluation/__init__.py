"""Policy evaluation: the compiled (q, lambda) grid evaluator (``evaluator``) and grid
evaluation runs that write grid.json (``grid``: ``evaluate_grid``, ``evaluate_checkpoint``;
``evaluate_grids``: several policies' grids in one rollout)."""

from qgdp_jax.evaluation.evaluator import (
    BACKENDS, PAPER_GUIDANCE, PAPER_Q, SMALL_GUIDANCE, SMALL_Q, EvaluationError, GridEvaluator,
    JointEvaluator, Rollout, check_dims, compile_and_run, env_keys, episode_keys, eval_env_dims,
    finite_or_none, grid_pairs, held_out_pair, make_env_rollout, make_eval_env,
    make_grid_evaluator, make_joint_evaluator, make_joint_rollout, make_rollout, oracle_pair,
    pair_stats, parse_floats, policy_action, random_action, seed_params, selection_keys,
    selection_report, stack_seed_params, subset_mask, validate_grid)
from qgdp_jax.evaluation.grid import (GridMember, checkpoint_member, evaluate_checkpoint,
                                      evaluate_grid, evaluate_grids)

__all__ = ["BACKENDS", "PAPER_GUIDANCE", "PAPER_Q", "SMALL_GUIDANCE", "SMALL_Q",
           "EvaluationError", "GridEvaluator", "GridMember", "JointEvaluator", "Rollout",
           "check_dims", "checkpoint_member", "compile_and_run", "env_keys", "evaluate_checkpoint",
           "evaluate_grid", "evaluate_grids",
           "episode_keys", "eval_env_dims", "finite_or_none", "grid_pairs", "held_out_pair",
           "make_env_rollout", "make_eval_env", "make_grid_evaluator", "make_joint_evaluator",
           "make_joint_rollout", "make_rollout",
           "oracle_pair", "pair_stats", "parse_floats", "policy_action", "random_action",
           "seed_params", "selection_keys", "selection_report", "stack_seed_params",
           "subset_mask", "validate_grid"]
