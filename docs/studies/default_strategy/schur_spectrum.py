#!/usr/bin/python3
"""The bottom of the spectrum of `selfp`, the default's Schur preconditioning matrix.

    mphflow run cases/bubble_rise.toml --set spacing=0.02 --solver petsc --formulation mixed \
        --end-time 3e-4 --dump-system 3 --out runs/dump
    python3 schur_spectrum.py runs/dump/system_step_000003_mixed.bin [eigenpairs]

Forms `selfp = A11 - A10 diag(A00)^-1 A01` of the dumped (scaled) mixed matrix, as PETSc's
PCFIELDSPLIT does, and prints its smallest eigenvalues (shift-invert Lanczos) with two numbers
per eigenvector x:
- roughness: x.L x / x.D x over the graph of carriers within 2 R_P (the pattern of Cᵀ C, L its
  graph Laplacian, D its degrees): about 0 for a smooth x, about 1 for neighbours uncorrelated,
  up to 2 for signs that alternate between neighbours;
- |C x| / |x|: how much of x the discrete gradient sees.
Needs python3-scipy and python3-petsc4py.
"""
import sys

import numpy as np
import petsc4py
import scipy.sparse as sp
import scipy.sparse.linalg as sla

petsc4py.init([])
from petsc4py import PETSc  # noqa: E402


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    viewer = PETSc.Viewer().createBinary(sys.argv[1], mode="r")
    a = PETSc.Mat().load(viewer)
    PETSc.Vec().load(viewer)  # the right-hand side, not needed here
    iu = PETSc.IS().load(viewer).getIndices()
    ip = PETSc.IS().load(viewer).getIndices()
    ai, aj, av = a.getValuesCSR()
    m = sp.csr_matrix((av, aj, ai), shape=a.getSize())
    a00, a01 = m[iu][:, iu], m[iu][:, ip]
    a10, a11 = m[ip][:, iu], m[ip][:, ip]
    # the pressure rows are negated in mphflow's layout, so this is Λ⁻¹ + Cᵀ diag(M + K)⁻¹ C
    s = (a11 - a10 @ sp.diags(1.0 / a00.diagonal()) @ a01).tocsr()
    s = 0.5 * (s + s.T)
    print(f"velocity unknowns {len(iu)}, pressure unknowns {len(ip)}")
    print(f"diag(selfp) in [{s.diagonal().min():.4f}, {s.diagonal().max():.4f}]; "
          f"scaled Λ⁻¹ in [{a11.diagonal().min():.2e}, {a11.diagonal().max():.2e}]")
    graph = (abs(a10) @ abs(a01)).tocsr()
    graph.data[:] = 1.0
    degree = np.asarray(graph.sum(axis=1)).ravel()
    laplacian = sp.diags(degree) - graph
    k = int(sys.argv[2]) if len(sys.argv) > 2 else 12
    w, x = sla.eigsh(s, k=k, sigma=0, which="LM")
    for i in np.argsort(w):
        v = x[:, i]
        rough = v @ (laplacian @ v) / (v @ (degree * v))
        seen = np.linalg.norm(a01 @ v) / np.linalg.norm(v)
        print(f"eigenvalue {w[i]:.3e}  roughness {rough:.3f}  |C x|/|x| {seen:.3e}")
    top = sla.eigsh(s, k=1, which="LA", return_eigenvectors=False)[0]
    print(f"largest eigenvalue {top:.4f}; condition number {top / w.min():.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
