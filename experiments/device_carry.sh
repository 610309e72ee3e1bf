#!/usr/bin/env bash
# Here, after a device_parallel.sh call: puts the resume state of each returned job into
# .device_carry/, where the GPU runners look for it on a fresh machine (the behaviour runs'
# ENV_run.tar.gz, the AntMaze expert's ant_expert_state.npz, the controller's
# controller_success.json). The next call then names ".device_carry" in its carry.
#
#   bash experiments/device_carry.sh DIR     # DIR: the call's files (JOB.tar.gz ...)
#
# Exit status 2 when DIR holds no job tar.
set -u
dir=${1:?usage: device_carry.sh DIR}
shopt -s nullglob
tars=("$dir"/*.tar.gz)
[ ${#tars[@]} -gt 0 ] || { echo "no job tar (NAME.tar.gz) in $dir" >&2; exit 2; }
mkdir -p .device_carry
for t in "${tars[@]}"; do
  for f in $(tar -tzf "$t" | grep -E '^\./([a-z0-9]+_run\.tar\.gz|ant_expert_state\.npz|controller_success\.json)$'); do
    tar -xzf "$t" -C .device_carry "$f" && echo "$(basename "$t"): $f"
  done
done
du -sh .device_carry
