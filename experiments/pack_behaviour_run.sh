#!/usr/bin/env bash
# Packs what a fresh machine resumes a behaviour run from (experiments.behaviour --run-dir):
# the curve, the snapshots so far (unless held back on the home machine: `experiments.behaviour
# hold`) and the newest light checkpoint only (orbax keeps two), as
# the ENV_run.tar.gz that device_behaviour.sh restores. Used by device_behaviour.sh (on the GPU
# machine) and device_carry.sh (here).
#
#   bash experiments/pack_behaviour_run.sh ENV RUN_DIR TARBALL
set -u
env=$1; run=$2; tarball=$3
newest=$(ls "$run/light" 2>/dev/null | grep -E '^[0-9]+$' | sort -n | tail -1)
npz=; [ -f "$run/${env}_policies.npz" ] && npz=${env}_policies.npz   # absent: held back (hold)
tar -czf "$tarball" -C "$run" "${env}_curve.json" ${npz:+$npz} ${newest:+light/$newest}
