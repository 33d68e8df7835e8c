#!/usr/bin/env bash
# Issue 15's speed measurement of the PETSc default (the mixed formulation's Schur fieldsplit)
# against the native CG and the native pressure-Schur CG, each size in one `mphflow bench` run.
# Run alone on a quiet machine (check `uptime` first); writes bench_*.md / bench_*.csv here.
# Usage: docs/studies/default_strategy/run.sh [path/to/mphflow]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
bin=${1:-"$here/../../../target/release/mphflow"}
cases="$here/../../../cases"
uptime | tee "$here/load.txt"
# `consistent`: the default without the carried pressure start (q = Λ(Cᵀuⁿ + d^w) alone, as
# up to 3a593ac). Every spacing runs the same 10 steps, the same simulated time at this fixed
# Δt, so that the work per step compares across spacings (the counts change as the flow starts).
strategies=(--strategy native --strategy 'pressure-schur=native preconditioner=pressure-schur'
            --strategy 'default='
            --strategy 'consistent=-mphflow_pressure_start consistent')
for s in "0.02 10" "0.01 10" "0.005 10"; do
  set -- $s
  "$bin" bench "$cases/bubble_rise.toml" --set spacing=$1 --steps $2 "${strategies[@]}" \
    --csv "$here/bench_$1.csv" | grep '^|' > "$here/bench_$1.md"
done
"$bin" bench "$cases/bubble_rise_3d.toml" --steps 2 "${strategies[@]}" \
  --csv "$here/bench_3d.csv" | grep '^|' > "$here/bench_3d.md"
# the same spacings with Δt halved with l (a fixed Courant number): the default alone
for s in "0.02 1e-4" "0.01 5e-5" "0.005 2.5e-5"; do
  set -- $s
  "$bin" bench "$cases/bubble_rise.toml" --set spacing=$1 --set dt=$2 --steps 3 \
    --strategy 'default=' --csv "$here/courant_$1.csv" | grep '^|' > "$here/courant_$1.md"
done
uptime | tee -a "$here/load.txt"
