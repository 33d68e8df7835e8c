#!/usr/bin/env bash
# GAMG on S with and without the lattice's pressure modes as its near-null space
# (`-mphflow_near_null lattice`), against the default, one `mphflow bench` per size. Run alone.
# Usage: near_null.sh [path/to/mphflow]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
bin=${1:-"$here/../../../target/release/mphflow"}
cases="$here/../../../cases"
out="$here/near_null"
mkdir -p "$out"
uptime | tee "$out/load.txt"
user='-pc_fieldsplit_schur_precondition user -fieldsplit_p_pc_type gamg'
st=(--strategy 'default=' --strategy "user-gamg=$user"
    --strategy "user-gamg-lattice=$user -mphflow_near_null lattice"
    --strategy 'pressure-schur=native preconditioner=pressure-schur'
    --strategy 'pressure-schur-lattice=native preconditioner=pressure-schur -mphflow_near_null lattice')
for s in "0.02 10" "0.01 5" "0.005 2"; do
  set -- $s
  "$bin" bench "$cases/bubble_rise.toml" --set spacing=$1 --steps $2 "${st[@]}" \
    --csv "$out/bench_$1.csv" | grep '^|' > "$out/bench_$1.md"
done
"$bin" bench "$cases/bubble_rise_3d.toml" --steps 2 "${st[@]}" \
  --csv "$out/bench_3d.csv" | grep '^|' > "$out/bench_3d.md"
uptime | tee -a "$out/load.txt"
