#!/usr/bin/env bash
# Same bytes on every machine of a class: build one small dataset under several XLA CPU
# instruction-set caps and print the content sha256 of each (recipes.content_sha256 of the six
# D4RL arrays: a v1 hdf5 file's own bytes also depend on the h5py/HDF5 that wrote it).
#
#   bash experiments/isa_check.sh [TASK] [RECIPE] [CAPS...]
#   e.g. bash experiments/isa_check.sh hopper-random v1 native AVX2 AVX SSE4_2
#
# "native" is XLA's default (the host's full instruction set). The AVX2 row is what the
# datasets CLI builds (it caps XLA to AVX2); the rows below it show that the cap is in force
# (other caps, other bytes). Run it on a second machine and compare its AVX2 row with
# docs/results/datasets_v2.md ("Bytes across machines"; digests hold per CPU class).
set -eu
task=${1:-hopper-random}; recipe=${2:-v1}; shift $(( $# < 2 ? $# : 2 ))
caps=${*:-native AVX2 AVX}
tmp=$(mktemp -d)
grep -m1 "model name" /proc/cpuinfo || true
echo "avx512f: $(grep -c avx512f /proc/cpuinfo || true) cores, avx2: $(grep -c avx2 /proc/cpuinfo || true) cores"
for cap in $caps; do
  flags=""
  [ "$cap" = native ] || flags="--xla_cpu_max_isa=$cap"
  XLA_FLAGS="$flags" JAX_PLATFORMS=cpu python -m experiments.reduced_digest "$task" "$recipe" \
    --root "$tmp/$cap" 2>/dev/null | grep -E "^v[12] " | sed "s/^/$(printf '%7s' "$cap") /"
done
rm -rf "$tmp"
