#!/usr/bin/python3
"""Solve a mixed system dumped by mphflow with a Schur fieldsplit, offline, in petsc4py.

    mphflow run cases/bubble_rise.toml --solver petsc --formulation mixed \
        --end-time 3e-4 --dump-system 3 --out runs/dump
    python3 examples/fieldsplit_mixed.py runs/dump/system_step_000003_mixed.bin [PETSc options]

The file holds the scaled saddle-point matrix, its right-hand side and the index sets of the
fields `u` and `p` (src/system/mixed.rs documents the layout); where the step assembled it, then
mphflow's scaled `S` and its lattice near-null vectors (the JSON sidecar beside the file says
so). The script registers the two fields by name, so every PCFIELDSPLIT option works as in
mphflow itself, e.g. `-pc_fieldsplit_schur_fact_type lower -fieldsplit_p_ksp_pc_type hypre
-ksp_monitor`. Without options it runs mphflow's default (`MIXED_DEFAULTS`, `PRESSURE_CG_GAMG`
and `LATTICE_AGGREGATION` in src/solver/petsc/mixed.rs): FGMRES, an upper Schur
factorisation, Jacobi on `u`, and on `p` a CG to rtol 0.1 with GAMG on the file's `S`
(`user`), which gets the file's near-null vectors in 2D; `-mphflow_near_null none` or
`lattice` decides, as in mphflow.
It prints the iterations, the pressure CG's iterations (one V-cycle each), the converged reason
and the true relative residual, and exits non-zero if the solve did not converge.
"""
import json
import os
import sys

import petsc4py

petsc4py.init(sys.argv[:1] + sys.argv[2:])
from petsc4py import PETSc  # noqa: E402  (after init, which takes the options)

# mphflow's default mixed strategy, below any option given (MIXED_DEFAULTS in
# src/solver/petsc/mixed.rs; a test there checks that the two agree)
DEFAULTS = {
    "pc_fieldsplit_type": "schur",
    "pc_fieldsplit_schur_fact_type": "upper",
    "pc_fieldsplit_schur_precondition": "user",
    "fieldsplit_u_ksp_type": "preonly",
    "fieldsplit_u_pc_type": "jacobi",
    "fieldsplit_p_ksp_type": "preonly",
    "fieldsplit_p_pc_type": "ksp",
    "fieldsplit_p_ksp_ksp_type": "cg",
    "fieldsplit_p_ksp_ksp_rtol": "0.1",
    "fieldsplit_p_ksp_pc_type": "gamg",
}
# GAMG's smoother in that CG (PRESSURE_CG_GAMG): one Richardson + SOR sweep per level, with a
# diagonal shift for the coarse rows the lattice's modes can leave empty
GAMG = {
    "fieldsplit_p_ksp_mg_levels_ksp_type": "richardson",
    "fieldsplit_p_ksp_mg_levels_pc_type": "sor",
    "fieldsplit_p_ksp_mg_levels_ksp_max_it": "1",
    "fieldsplit_p_ksp_mg_levels_pc_sor_diagonal_shift": "1e-12",
}
# with the lattice's modes, plain aggregation (LATTICE_AGGREGATION)
LATTICE = {
    "fieldsplit_p_ksp_pc_gamg_agg_nsmooths": "0",
    "fieldsplit_p_ksp_pc_gamg_square_graph": "10",
}


def sidecar(path):
    """The JSON sidecar of a dump (system_step_N.json beside it)."""
    stem = os.path.basename(path).removesuffix("_mixed.bin")
    try:
        with open(os.path.join(os.path.dirname(path), stem + ".json")) as f:
            return json.load(f)
    except (OSError, ValueError):
        return {}


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    dump = sidecar(sys.argv[1])
    info = dump.get("mixed", {})
    viewer = PETSc.Viewer().createBinary(sys.argv[1], mode="r")
    a = PETSc.Mat().load(viewer)
    b = PETSc.Vec().load(viewer)
    is_u = PETSc.IS().load(viewer)
    is_p = PETSc.IS().load(viewer)
    s, modes = None, []
    if info.get("schur_preconditioner"):
        s = PETSc.Mat().load(viewer)
        modes = [PETSc.Vec().load(viewer) for _ in range(info.get("near_null_vectors", 0))]

    opts = PETSc.Options()
    # unset, mphflow gives S the lattice's modes in 2D only (PRESSURE_CG_GAMG)
    near_null = opts.getString("mphflow_near_null", "lattice" if dump.get("dim") == 2 else "none")
    opts.delValue("mphflow_near_null")
    if near_null not in ("none", "lattice"):
        print(f"-mphflow_near_null {near_null}: use lattice or none", file=sys.stderr)
        return 2
    defaults = dict(DEFAULTS, **GAMG, **(LATTICE if near_null == "lattice" else {}))
    if s is None:
        # a dump from a step that did not assemble S: PETSc's own approximation instead
        defaults["pc_fieldsplit_schur_precondition"] = "selfp"
    for name, value in defaults.items():
        if not opts.hasName(name):
            opts.setValue(name, value)
    user = (
        opts.getString("pc_fieldsplit_type").lower() == "schur"
        and opts.getString("pc_fieldsplit_schur_precondition").lower() == "user"
    )
    if user and s is None:
        print("-pc_fieldsplit_schur_precondition user needs S, which this dump lacks "
              "(its step did not assemble it)", file=sys.stderr)
        return 2

    ksp = PETSc.KSP().create()
    ksp.setOperators(a)
    ksp.setType("fgmres")
    ksp.setTolerances(rtol=1e-8, max_it=10000)
    pc = ksp.getPC()
    pc.setType("fieldsplit")
    pc.setFieldSplitIS(("u", is_u), ("p", is_p))
    ksp.setFromOptions()
    if user and pc.getType() == "fieldsplit":
        if near_null == "lattice" and modes:
            s.setNearNullSpace(PETSc.NullSpace().create(vectors=modes))
        pc.setFieldSplitSchurPreType(PETSc.PC.SchurPreType.USER, s)
    ksp.setUp()
    # count the pressure CG's iterations (PCKSP inside the p split), one V-cycle each
    v_cycles = [0]
    if pc.getType() == "fieldsplit" and len(pc.getFieldSplitSubKSP()) == 2:
        p_pc = pc.getFieldSplitSubKSP()[1].getPC()
        if p_pc.getType() == "ksp":
            def count(_ksp, it, _rnorm):
                if it > 0:
                    v_cycles[0] += 1
            inner = p_pc.getKSP()
            # PCKSP reads its KSP's options only when it creates that KSP itself, at its first
            # application; asked for it earlier, it hands out one without them
            inner.setFromOptions()
            inner.setMonitor(count)

    x = b.duplicate()
    x.set(0.0)
    ksp.solve(b, x)
    r = b.duplicate()
    a.mult(x, r)
    r.aypx(-1.0, b)  # r = b - A x
    relres = r.norm() / b.norm()
    reason = ksp.getConvergedReason()
    print(
        f"unknowns {a.getSize()[0]} (u {is_u.getSize()}, p {is_p.getSize()}): "
        f"{ksp.getIterationNumber()} iterations ({v_cycles[0]} in the pressure CG), "
        f"reason {reason}, "
        f"true relative residual {relres:.3e}"
    )
    return 0 if reason > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
