#!/usr/bin/python3
"""Solve a mixed system dumped by mphflow with a Schur fieldsplit, offline, in petsc4py.

    mphflow run cases/bubble_rise.toml --solver petsc --formulation mixed \
        --end-time 3e-4 --dump-system 3 --out runs/dump
    python3 examples/fieldsplit_mixed.py runs/dump/system_step_000003_mixed.bin [PETSc options]

The file holds the scaled saddle-point matrix, its right-hand side and the index sets of the
fields `u` and `p` (src/system/mixed.rs documents the layout). The script registers the two
fields by name, so every PCFIELDSPLIT option works as in mphflow itself, e.g.
`-pc_fieldsplit_schur_fact_type lower -fieldsplit_p_pc_type gamg -ksp_monitor`.
It prints the iterations, the converged reason and the true relative residual, and exits
non-zero if the solve did not converge.
"""
import sys

import petsc4py

petsc4py.init(sys.argv[:1] + sys.argv[2:])
from petsc4py import PETSc  # noqa: E402  (after init, which takes the options)


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    viewer = PETSc.Viewer().createBinary(sys.argv[1], mode="r")
    a = PETSc.Mat().load(viewer)
    b = PETSc.Vec().load(viewer)
    is_u = PETSc.IS().load(viewer)
    is_p = PETSc.IS().load(viewer)

    opts = PETSc.Options()
    # mphflow's default mixed strategy (src/solver/petsc/mixed.rs), below any option given
    defaults = {
        "pc_fieldsplit_type": "schur",
        "pc_fieldsplit_schur_fact_type": "full",
        "pc_fieldsplit_schur_precondition": "selfp",
        "fieldsplit_u_ksp_type": "preonly",
        "fieldsplit_u_pc_type": "jacobi",
        "fieldsplit_p_ksp_type": "preonly",
        "fieldsplit_p_pc_type": "hypre",
    }
    for name, value in defaults.items():
        if not opts.hasName(name):
            opts.setValue(name, value)

    ksp = PETSc.KSP().create()
    ksp.setOperators(a)
    ksp.setType("fgmres")
    ksp.setTolerances(rtol=1e-8, max_it=10000)
    pc = ksp.getPC()
    pc.setType("fieldsplit")
    pc.setFieldSplitIS(("u", is_u), ("p", is_p))
    ksp.setFromOptions()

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
        f"{ksp.getIterationNumber()} iterations, reason {reason}, "
        f"true relative residual {relres:.3e}"
    )
    return 0 if reason > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
