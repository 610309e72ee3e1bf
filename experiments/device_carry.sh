#!/usr/bin/env bash
# Here, between GPU calls: puts run state into .device_carry/, where the GPU runners look for
# it on a fresh machine (the behaviour runs' ENV_run.tar.gz, the AntMaze expert's
# ant_expert_state.npz, the controller's controller_success.json). The next call then names
# ".device_carry" in its carry.
#
#   bash experiments/device_carry.sh [--slim] DIR|JOB.tar.gz [...]
#
# --slim: each behaviour run travels without its snapshots (`python -m experiments.behaviour
# hold`): they are merged into .device_held/ENV_policies.npz here (not carried) and the run
# tarball keeps its record and light checkpoint (~3 MB instead of 12-13), so all four runs fit
# one call. Training goes on on the card; before scoring, put them back into the returned run
# (`python -m experiments.behaviour unhold ENV RUN .device_held/ENV_policies.npz`).
#
# Each DIR is either the files a GPU call returned (device_parallel.sh's JOB.tar.gz ...: each
# job's resume state is taken out; device_behaviour.sh's ENV_run.tar.gz: taken as it is; files
# that came back in parts, NAME.part00 ..., are joined first) or a behaviour run folder
# trained elsewhere (one holding ENV_curve.json: its curve, snapshots and newest light
# checkpoint are packed as ENV_run.tar.gz, what device_behaviour.sh restores). A single
# JOB.tar.gz takes that job only (a call carries ~20 MB beside the 32 MB tree and the 15 MB of
# slimmed wheels: ant's run of 2.4M env steps is 19.7 MB, 3.8 MB slimmed; a warm machine keeps
# the runs it has, so later calls can carry the others one by one).
# Exit status 2 for an argument that is none of these.
set -u
slim=0; [ "${1:-}" = --slim ] && { slim=1; shift; }
[ $# -gt 0 ] || { echo "usage: device_carry.sh [--slim] DIR|JOB.tar.gz [...]" >&2; exit 2; }
shopt -s nullglob
mkdir -p .device_carry
here=$(dirname "$0")
py=${PYTHON:-python3}; [ -z "${PYTHON:-}" ] && [ -x .venv/bin/python ] && py=.venv/bin/python
slim_run() {   # .device_carry/ENV_run.tar.gz without its snapshots (held in .device_held/)
  local env=$1 tmp
  tmp=$(mktemp -d)
  tar -xzf ".device_carry/${env}_run.tar.gz" -C "$tmp" &&
    "$py" -m experiments.behaviour hold "$env" "$tmp" ".device_held/${env}_policies.npz" > /dev/null &&
    bash "$here/pack_behaviour_run.sh" "$env" "$tmp" ".device_carry/${env}_run.tar.gz" &&
    echo "  ${env}: snapshots held in .device_held/${env}_policies.npz"
  local rc=$?
  rm -rf "$tmp"
  return $rc
}
joined=()
trap 'rm -rf "${joined[@]}"' EXIT
for dir in "$@"; do
  parts=(); [ -d "$dir" ] && parts=("$dir"/*.part00)
  if [ ${#parts[@]} -gt 0 ]; then   # files returned in parts (split_for_return.sh): joined
    tmp=$(mktemp -d); joined+=("$tmp")
    for f in "$dir"/*; do [[ $f == *.part[0-9][0-9] ]] || ln -s "$(realpath "$f")" "$tmp/"; done
    for p in "${parts[@]}"; do
      cat "${p%.part00}".part[0-9][0-9] > "$tmp/$(basename "${p%.part00}")" &&
        echo "$dir: $(basename "${p%.part00}") joined from its parts"
    done
    dir=$tmp
  fi
  if [ -f "$dir" ] && [[ $dir == *.tar.gz ]]; then tars=("$dir"); curves=()
  else tars=("$dir"/*.tar.gz); curves=("$dir"/*_curve.json); fi
  if [ ${#curves[@]} -eq 1 ] && [ -d "$dir/light" ]; then
    env=$(basename "${curves[0]}" _curve.json)
    bash "$here/pack_behaviour_run.sh" "$env" "$dir" ".device_carry/${env}_run.tar.gz" \
      && echo "$dir: ${env}_run.tar.gz"
    [ $slim = 1 ] && { slim_run "$env" || exit 2; }
  elif [ ${#tars[@]} -gt 0 ]; then
    for t in "${tars[@]}"; do
      if [[ $(basename "$t") =~ ^[a-z0-9]+_run\.tar\.gz$ ]]; then   # device_behaviour.sh's own
        e=$(basename "$t" _run.tar.gz)
        cp "$t" ".device_carry/${e}_run.tar.gz" && echo "$(basename "$t"): ${e}_run.tar.gz"
        [ $slim = 1 ] && { slim_run "$e" || exit 2; }
        continue
      fi
      for f in $(tar -tzf "$t" | grep -E '^\./([a-z0-9]+_run\.tar\.gz|ant_expert_state\.npz|controller_success\.json)$'); do
        tar -xzf "$t" -C .device_carry "$f" && echo "$(basename "$t"): $f"
        if [ $slim = 1 ] && [[ $f == *_run.tar.gz ]]; then
          e=$(basename "$f" _run.tar.gz); slim_run "$e" || exit 2
        fi
      done
    done
  else
    echo "$dir: not a job tar (NAME.tar.gz), a folder of them or a behaviour run folder" >&2; exit 2
  fi
done
du -sh .device_carry
