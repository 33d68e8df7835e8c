#!/usr/bin/env bash
# The p split's solver: one BoomerAMG V-cycle on `selfp` (the default before 482820d) against
# a CG on mphflow's S with GAMG inside PCKSP (the default since), at three inner tolerances,
# and BoomerAMG inside that CG; the pressure-Schur CG as the baseline; then density ratio 10^4
# and the viscous tank. One `bench` per size;
# `warm` (the default) first pays the process's warm-up. Run alone.
# Usage: pressure_cg.sh [path/to/mphflow]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
bin=${1:-"$here/../../../target/release/mphflow"}
cases="$here/../../../cases"
out="$here/pressure_cg"
mkdir -p "$out"
uptime | tee "$out/load.txt"
cg='-pc_fieldsplit_schur_precondition user -fieldsplit_p_pc_type ksp -fieldsplit_p_ksp_ksp_type cg'
s=(--strategy 'warm=' --strategy 'pressure-schur=native preconditioner=pressure-schur'
   --strategy 'selfp-boomeramg=-pc_fieldsplit_schur_precondition selfp -fieldsplit_p_pc_type hypre'
   --strategy 'default='
   --strategy "cg-rtol-0.3=$cg -fieldsplit_p_ksp_ksp_rtol 0.3"
   --strategy "cg-rtol-0.01=$cg -fieldsplit_p_ksp_ksp_rtol 0.01")
# BoomerAMG inside the CG: PETSc's settings, then the velocity form's with two sweeps (2D)
amg='-fieldsplit_p_ksp_pc_hypre_boomeramg'
tuned="$amg""_coarsen_type HMIS $amg""_interp_type ext+i $amg""_P_max 4 $amg""_agg_nl 1 $amg""_strong_threshold 0.5"
h=(--strategy "cg-boomeramg=$cg -fieldsplit_p_ksp_pc_type hypre"
   --strategy "cg-boomeramg-tuned=$cg -fieldsplit_p_ksp_pc_type hypre $tuned $amg""_grid_sweeps_all 2")
"$bin" bench "$cases/bubble_rise.toml" --set spacing=0.02 --steps 20 --strategy native "${s[@]}" "${h[@]}" \
  --csv "$out/0.02.csv" | grep '^|' > "$out/0.02.md"
"$bin" bench "$cases/bubble_rise.toml" --set spacing=0.01 --steps 6 "${s[@]}" "${h[@]}" \
  --csv "$out/0.01.csv" | grep '^|' > "$out/0.01.md"
"$bin" bench "$cases/bubble_rise.toml" --set spacing=0.005 --steps 3 "${s[@]}" "${h[2]}" "${h[3]}" \
  --csv "$out/0.005.csv" | grep '^|' > "$out/0.005.md"
"$bin" bench "$cases/bubble_rise_3d.toml" --steps 4 "${s[@]}" --strategy "cg-boomeramg-tuned=$cg -fieldsplit_p_ksp_pc_type hypre $tuned" \
  --csv "$out/3d.csv" | grep '^|' > "$out/3d.md"
# the hard cases of study 4: density ratio 10^4 at 0.02, and the viscous tank (mu = lambda)
o=(--strategy 'pressure-schur=native preconditioner=pressure-schur'
   --strategy 'selfp-boomeramg=-pc_fieldsplit_schur_precondition selfp -fieldsplit_p_pc_type hypre'
   --strategy 'default=')
"$bin" bench "$cases/bubble_rise.toml" --set spacing=0.02 --set phase.gas.density=0.1 --steps 20 \
  --strategy native "${o[@]}" --csv "$out/ratio_1e4.csv" | grep '^|' > "$out/ratio_1e4.md"
"$bin" bench "$cases/hydrostatic.toml" --steps 10 --strategy native "${o[@]}" \
  --csv "$out/hydrostatic.csv" | grep '^|' > "$out/hydrostatic.md"
uptime | tee -a "$out/load.txt"
