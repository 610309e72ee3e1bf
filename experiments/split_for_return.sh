#!/usr/bin/env bash
# The device tool returns files of at most 16 MiB: each FILE larger than PART_BYTES (default
# 15,000,000) is split into FILE.part00, FILE.part01, ... (`cat FILE.part* > FILE` joins them;
# device_carry.sh does it) and removed. Used on the GPU machine by device_behaviour.sh (run
# tarballs) and device_parallel.sh (job tarballs).
#
#   bash experiments/split_for_return.sh FILE [FILE ...]
set -u
part=${PART_BYTES:-15000000}
for f in "$@"; do
  [ -f "$f" ] || continue
  if [ "$(stat -c %s "$f")" -gt "$part" ]; then
    split -b "$part" -d -a 2 "$f" "$f.part" && rm "$f" && echo "split $(basename "$f") into $(ls "$f".part* | wc -l) parts"
  fi
done
