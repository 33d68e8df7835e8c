#!/usr/bin/env bash
# Issue 15's 3D check: the seconds of a bubble_rise_3d step spent outside the linear solve, under
# the native pressure-Schur CG, measured with `cargo bench --bench step -- outside_solve` on this
# checkout and on be4232f (the issue's baseline), the same bench file dropped into both, built
# side by side and run one after the other. Run alone on a quiet machine (check `uptime`).
# Usage: [OUT=dir] docs/studies/default_strategy/outside_solve_3d.sh [baseline-rev]
# (results in OUT, this folder by default)
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
out=${OUT:-$here}
root=$(cd "$here/../../.." && pwd)
base=${1:-be4232f}
tree=$(mktemp -d)/baseline
git -C "$root" worktree add -f "$tree" "$base" > /dev/null
trap 'git -C "$root" worktree remove --force "$tree"' EXIT
cp "$root/benches/step.rs" "$tree/benches/step.rs"
(cd "$tree" && cargo bench --bench step --no-run)
(cd "$root" && cargo bench --bench step --no-run)
uptime | tee "$out/outside_solve_3d_load.txt"
for dir in "$tree" "$root"; do
  echo "== $(git -C "$dir" rev-parse --short HEAD) $( [ "$dir" = "$root" ] && echo '(this checkout)' || echo '(baseline)')"
  (cd "$dir" && cargo bench --bench step -- outside_solve 2>&1 | grep -E 'outside_solve$|time:')
done | tee "$out/outside_solve_3d.txt"
uptime | tee -a "$out/outside_solve_3d_load.txt"
