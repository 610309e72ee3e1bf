#!/usr/bin/env bash
# Here, between GPU calls: puts run state into .device_carry/, where the GPU runners look for
# it on a fresh machine (the behaviour runs' ENV_run.tar.gz, the AntMaze expert's
# ant_expert_state.npz, the controller's controller_success.json). The next call then names
# ".device_carry" in its carry.
#
#   bash experiments/device_carry.sh DIR|JOB.tar.gz [...]
#
# Each DIR is either the files a device_parallel.sh call returned (JOB.tar.gz ...: each job's
# resume state is taken out) or a behaviour run folder trained elsewhere (one holding
# ENV_curve.json: its curve, snapshots and newest light checkpoint are packed as
# ENV_run.tar.gz, what device_behaviour.sh restores). A single JOB.tar.gz takes that job only
# (a call carries ~23 MB beside the tree and the slimmed wheels: one behaviour run of 12-13 MB;
# a warm machine keeps the runs it has, so later calls can carry the others one by one).
# Exit status 2 for an argument that is none of these.
set -u
[ $# -gt 0 ] || { echo "usage: device_carry.sh DIR [DIR ...]" >&2; exit 2; }
shopt -s nullglob
mkdir -p .device_carry
for dir in "$@"; do
  if [ -f "$dir" ] && [[ $dir == *.tar.gz ]]; then tars=("$dir"); curves=()
  else tars=("$dir"/*.tar.gz); curves=("$dir"/*_curve.json); fi
  if [ ${#curves[@]} -eq 1 ] && [ -d "$dir/light" ]; then
    env=$(basename "${curves[0]}" _curve.json)
    bash "$(dirname "$0")/pack_behaviour_run.sh" "$env" "$dir" ".device_carry/${env}_run.tar.gz" \
      && echo "$dir: ${env}_run.tar.gz"
  elif [ ${#tars[@]} -gt 0 ]; then
    for t in "${tars[@]}"; do
      for f in $(tar -tzf "$t" | grep -E '^\./([a-z0-9]+_run\.tar\.gz|ant_expert_state\.npz|controller_success\.json)$'); do
        tar -xzf "$t" -C .device_carry "$f" && echo "$(basename "$t"): $f"
      done
    done
  else
    echo "$dir: not a job tar (NAME.tar.gz), a folder of them or a behaviour run folder" >&2; exit 2
  fi
done
du -sh .device_carry
