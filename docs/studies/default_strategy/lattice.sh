#!/usr/bin/env bash
# The default's pressure CG with the lattice's modes (2D, one process: LATTICE_AGGREGATION in
# src/solver/petsc/mixed.rs) against the default before them (`previous`: no modes, smoothed
# aggregation): the V-cycles per step at a fixed dt over the same 5 and 10 steps at every spacing,
# then the hard cases of study 4 (density ratio 10^4, the viscous tank). One `mphflow bench`
# per row of the README's tables; `warm` pays the process's warm-up. Run alone.
# Usage: lattice.sh [path/to/mphflow]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
bin=${1:-"$here/../../../target/release/mphflow"}
cases="$here/../../../cases"
out="$here/lattice"
mkdir -p "$out"
uptime | tee "$out/load.txt"
prev='-mphflow_near_null none -fieldsplit_p_ksp_pc_gamg_agg_nsmooths 1'
st=(--strategy 'warm=' --strategy 'default=' --strategy "previous=$prev")
for h in 0.02 0.01 0.005; do
  "$bin" bench "$cases/bubble_rise.toml" --set spacing=$h --steps 5 "${st[@]}" \
    --csv "$out/growth_$h.csv" 2>&1 | grep '^|' > "$out/growth_$h.md"
done
# the same over 10 steps (a later stretch of the flow)
for h in 0.02 0.01 0.005; do
  "$bin" bench "$cases/bubble_rise.toml" --set spacing=$h --steps 10 "${st[@]}" \
    --csv "$out/growth10_$h.csv" 2>&1 | grep '^|' > "$out/growth10_$h.md"
done
"$bin" bench "$cases/bubble_rise.toml" --set spacing=0.02 --set phase.gas.density=0.1 --steps 20 \
  --strategy native --strategy 'pressure-schur=native preconditioner=pressure-schur' "${st[@]:2}" \
  --csv "$out/ratio_1e4.csv" 2>&1 | grep '^|' > "$out/ratio_1e4.md"
"$bin" bench "$cases/hydrostatic.toml" --steps 10 --strategy native "${st[@]:2}" \
  --csv "$out/hydrostatic.csv" 2>&1 | grep '^|' > "$out/hydrostatic.md"
uptime | tee -a "$out/load.txt"
