#!/usr/bin/env bash
# The mixed default with its preconditioner rebuilt every step, every 5 and every 10 steps
# (`[solver.petsc] pc_lag`, `--pc-lag`), against the native CG in the same `mphflow bench` run.
# Run alone on a quiet machine (check `uptime` first); writes lag_*.md / lag_*.csv here.
# Usage: docs/studies/default_strategy/lag.sh [path/to/mphflow]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
bin=${1:-"$here/../../../target/release/mphflow"}
cases="$here/../../../cases"
uptime | tee "$here/lag_load.txt"
strategies=(--strategy 'warm=' --strategy native --strategy 'default=' --strategy 'lag5=pc_lag=5'
            --strategy 'lag10=pc_lag=10')
for s in "0.02 20" "0.01 10" "0.005 5"; do
  set -- $s
  "$bin" bench "$cases/bubble_rise.toml" --set spacing=$1 --steps $2 "${strategies[@]}" \
    --csv "$here/lag_$1.csv" | grep '^|' > "$here/lag_$1.md"
done
"$bin" bench "$cases/bubble_rise_3d.toml" --steps 5 --strategy 'warm=' \
  --strategy 'pressure-schur=native preconditioner=pressure-schur' --strategy 'default=' \
  --strategy 'lag5=pc_lag=5' --csv "$here/lag_3d.csv" | grep '^|' > "$here/lag_3d.md"
uptime | tee -a "$here/lag_load.txt"
