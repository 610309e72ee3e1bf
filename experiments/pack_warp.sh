#!/usr/bin/env bash
# Here (any x86-64 machine with pip and the registry): warp-lang and mujoco-warp as the parts
# that experiments/device_warp.sh unpacks on the GPU machine, in .carry_parts/warp/ (ignored).
#
#   bash experiments/pack_warp.sh [MAX_MIB]
#
# Both wheels are pure Python plus prebuilt libraries (py3-none-*), so a --target install made
# here is what pip would make there. Left out: warp's and mujoco-warp's examples, tests and test
# models (never imported). MAX_MIB (11) per part: a call carries the tracked tree (~40 MiB)
# beside the parts, 64 MiB in all: two parts a call; beside .whl (14 MiB), in a fresh
# machine's first call, only the last, short part (part008, 5.6 MiB: 59.9 MiB with the tree;
# a full part would make 65.3); 94 MiB of parts in all (9 parts, 5 calls).
set -euo pipefail
max_mib=${1:-11}
python=${PYTHON:-.venv/bin/python}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$python" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --implementation cp --platform manylinux_2_28_x86_64 -d "$tmp/whl" \
  warp-lang==1.19.0 mujoco-warp==4.0.0 2>&1 | grep -v 'is ignored' || true
"$python" -m pip install -q --no-index --no-deps --no-compile --target "$tmp/site" \
  "$tmp"/whl/*.whl 2>&1 | grep -v 'is ignored' || true
rm -rf "$tmp/site/warp/examples" "$tmp/site/warp/tests" "$tmp/site/mujoco_warp/test_data" \
  "$tmp/site/bin"
rm -rf .carry_parts/warp
"$python" -m experiments.carry_parts pack "$tmp/site" --out .carry_parts/warp --max-mib "$max_mib"
