#!/usr/bin/env bash
# S stored over every carrier pair within 2 R_P (old) against the pattern of Cᵀ C (new):
# two binaries, alternately, twice; each run one `mphflow bench` per scene. Run alone.
# Usage: schur_pattern.sh OLD_BINARY NEW_BINARY OUT_DIR
set -euo pipefail
old=$1 new=$2 out=$3
cases="$(cd "$(dirname "$0")" && pwd)/../../../cases"
mkdir -p "$out"
uptime | tee "$out/load.txt"
for round in 1 2; do
  for which in old new; do
    bin=${!which}
    "$bin" bench "$cases/bubble_rise.toml" --set spacing=0.01 --steps 5 --strategy native \
      --strategy 'pressure-schur=native preconditioner=pressure-schur' \
      --strategy 'user=-pc_fieldsplit_schur_precondition user' --strategy 'default=' \
      | grep '^|' > "$out/${which}_0.01_round$round.md"
    "$bin" bench "$cases/bubble_rise_3d.toml" --steps 2 \
      --strategy 'pressure-schur=native preconditioner=pressure-schur' --strategy 'default=' \
      | grep '^|' > "$out/${which}_3d_round$round.md"
  done
done
uptime | tee -a "$out/load.txt"
