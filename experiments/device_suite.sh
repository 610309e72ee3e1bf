#!/usr/bin/env bash
# Paper-profile suite runs on a remote GPU machine in calls of bounded wall time, one at a time.
#
#   bash experiments/device_suite.sh BUDGET_S TASKS:SEEDS [TASKS:SEEDS ...]
#   e.g. bash experiments/device_suite.sh 280 hopper-medium-replay:2@1 hopper-medium:3@0
#
# For each spec in turn it runs `experiments.suite run --tasks TASKS --variants $VARIANTS
# --profile $PROFILE (default paper)` with, for SEEDS = N@S, one run of N seeds vmapped
# (`--seeds N --seed S`), or for SEEDS = S1,S2,... one 1-seed run per listed seed
# (`--seed-runs`); and stops everything BUDGET_S seconds after it started (SIGINT, which makes
# train checkpoint what it has, then KILL), so a call stays short. Everything that lasts lives
# under .device_cache/ in the checkout (git-ignored; it stays between calls while the machine
# stays up): the wheels installed once,
# the generated datasets, the XLA compile cache, and the suite's run folders with their orbax
# checkpoints. The next call with the same specs on a warm machine therefore skips the install,
# reuses the datasets and compiled programs, skips finished runs and resumes a cut run from its
# last checkpoint. What comes back in $OUT: suite.tar.gz (light files of every finished run),
# suite_log.txt, card.txt.
# VARIANTS (default q) and PROFILE (default paper) choose the runs; TRAIN_ARGS (word-split) is
# passed on to experiments.train, e.g. TRAIN_ARGS="--override critic_pass=split". ALGOS (default
# qgdp) adds baselines (suite --algos), SHARED the shared-parts ones of the first variant's
# qGDP runs (suite --shared), e.g. ALGOS=qgdp,iql,dql SHARED=diffusion_bc,idql_qgdp,iql_awr.
# JOINT (default 1) runs the suite with --joint-eval: a task's baselines train first and are
# scored in its qGDP run's rollout (JOINT=0: each run scored on its own).
# Each spec's datasets are built first by the datasets CLI (cached: once per machine; for the
# locomotion sets the recipe of a `--recipe R` in TRAIN_ARGS), which turns on XLA's
# deterministic GPU ops, so the runs train on data whose digest the recipe can record (a build
# inside train would run with train's own, faster, flags); their `info` comes back as
# $OUT/data_TASK.json.
set -u
budget=$1; shift
. "$(dirname "$0")/device_env.sh"   # wheels, PYTHONPATH, caches, $out, card.txt
end=$((SECONDS + budget))
recipe=$(printf '%s\n' "${TRAIN_ARGS:-}" | sed -n 's/.*--recipe[= ]\([a-z0-9]*\).*/\1/p')
for spec in "$@"; do
  left=$((end - SECONDS))
  [ "$left" -gt 20 ] || break
  seeds=${spec##*:}
  case $seeds in
    *@*) seed_args=(--seeds "${seeds%@*}" --seed "${seeds#*@}") ;;
    *) seed_args=(--seed-runs "$seeds") ;;
  esac
  tasks=$(python -c "import sys; from experiments import suite
print(' '.join(suite._tasks(sys.argv[1])))" "${spec%%:*}" 2>> "$out/suite_log.txt")
  for task in $tasks; do
    case $task in   # AntMaze sets have one generator of their own, no recipe
      antmaze-*) task_recipe=() ;;
      *) task_recipe=(${recipe:+--recipe "$recipe"}) ;;
    esac
    timeout -k 15 -s INT "$((end - SECONDS > 1 ? end - SECONDS : 1))" \
      python -m experiments.datasets info "$task" "${task_recipe[@]}" \
      --json-out "$out/data_${task}.json" \
      > /dev/null 2>> "$out/suite_log.txt" ||
      echo "[device_suite] $task: no dataset" >> "$out/suite_log.txt"
  done
  left=$((end - SECONDS))
  [ "$left" -gt 20 ] || break
  echo "[device_suite] $(date -u +%FT%TZ) ${spec%%:*} ${seed_args[*]} (${left} s left)" >> "$out/suite_log.txt"
  timeout -k 15 -s INT "$left" python -m experiments.suite run --tasks "${spec%%:*}" \
    --variants "${VARIANTS:-q}" --algos "${ALGOS:-qgdp}" ${SHARED:+--shared "$SHARED"} \
    $([ "${JOINT:-1}" = 1 ] && echo --joint-eval) \
    "${seed_args[@]}" --profile "${PROFILE:-paper}" \
    --root "$cache/suite" --export "$out/suite.tar.gz" ${TRAIN_ARGS:+-- $TRAIN_ARGS} \
    >> "$out/suite_log.txt" 2>&1
  echo "[device_suite] exit $? at $(date -u +%FT%TZ)" >> "$out/suite_log.txt"
done
date -u >> "$out/card.txt"
tail -c 1200 "$out/suite_log.txt"
