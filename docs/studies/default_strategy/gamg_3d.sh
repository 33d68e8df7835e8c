#!/usr/bin/env bash
# 3D: the default (selfp, BoomerAMG on p) against GAMG on mphflow's S (`user`), in both orders
# within a process, twice. Run alone. Usage: gamg_3d.sh [path/to/mphflow]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
bin=${1:-"$here/../../../target/release/mphflow"}
cases="$here/../../../cases"
out="$here/gamg_3d"
mkdir -p "$out"
uptime | tee "$out/load.txt"
d=(--strategy 'default=')
g=(--strategy 'user-gamg=-pc_fieldsplit_schur_precondition user -fieldsplit_p_pc_type gamg')
for round in 1 2; do
  "$bin" bench "$cases/bubble_rise_3d.toml" --steps 2 "${d[@]}" "${g[@]}" \
    | grep '^|' > "$out/default_first_round$round.md"
  "$bin" bench "$cases/bubble_rise_3d.toml" --steps 2 "${g[@]}" "${d[@]}" \
    | grep '^|' > "$out/gamg_first_round$round.md"
done
uptime | tee -a "$out/load.txt"
