#!/usr/bin/python3
"""Grid reference for issue 14's forced-disk probe (docs/validation/lattice-rigidity.md §5).

One incompressible fluid (rho 1000, mu 10) in the box [0,1] x [0,2]: no-slip at y = 0 and 2,
free slip at x = 0 and 1, at rest at t = 0. A body force F = 882 N/m^3 upwards acts on the
material disk of radius 0.25 that starts centred at (0.5, 0.5); the disk is carried with the
mean velocity of its own fluid (it moves about 0.05 by t = 0.5, a fifth of its radius).
Prints t, y_c and v_c (the disk's mean vertical velocity) every 0.05 s.

A MAC grid, explicit central advection and diffusion, and a projection whose Neumann pressure
Poisson problem is factorised once by PETSc (petsc4py; Debian's python3-petsc4py).
Usage: /usr/bin/python3 grid_reference.py [cells across, default 100] [dt, default 1e-3]
"""
import sys
import numpy as np
from petsc4py import PETSc

nx = int(sys.argv[1]) if len(sys.argv) > 1 else 100
dt = float(sys.argv[2]) if len(sys.argv) > 2 else 1e-3
ny, h = 2 * nx, 1.0 / nx
rho, mu, force, radius, t_end = 1000.0, 10.0, 882.0, 0.25, 0.5
nu = mu / rho
assert dt <= 0.2 * h * h / nu, "explicit diffusion needs dt <= 0.2 h^2 / nu"

u = np.zeros((nx + 1, ny))  # x-velocity on vertical faces
v = np.zeros((nx, ny + 1))  # y-velocity on horizontal faces

# Neumann Laplacian on the cell centres (one value pinned), factorised once
n = nx * ny
A = PETSc.Mat().createAIJ([n, n], nnz=5)
for i in range(nx):
    for j in range(ny):
        r = i * ny + j
        if r == 0:
            A.setValue(r, r, 1.0)
            continue
        diag = 0.0
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            a, b = i + di, j + dj
            if 0 <= a < nx and 0 <= b < ny:
                A.setValue(r, a * ny + b, 1.0 / h**2)
                diag -= 1.0 / h**2
        A.setValue(r, r, diag)
A.assemble()
ksp = PETSc.KSP().create()
ksp.setOperators(A)
ksp.setType("preonly")
ksp.getPC().setType("lu")
ksp.setFromOptions()
rhs, phi = A.createVecs()


def disk_fraction(xc, yc, cx, cy):
    """Area fraction of the disk in the cells of side h centred at (xc, yc), 4 x 4 samples."""
    s = (np.arange(4) + 0.5) / 4 - 0.5
    frac = np.zeros(np.broadcast(xc, yc).shape)
    for a in s:
        for b in s:
            frac += ((xc + a * h - cx) ** 2 + (yc + b * h - cy) ** 2 <= radius**2)
    return frac / 16.0


xv = (np.arange(nx) + 0.5)[:, None] * h  # v faces
yv = np.arange(ny + 1)[None, :] * h
cy, t, step = 0.5, 0.0, 0
print("t y_c v_c")
while t < t_end - 1e-12:
    chi = disk_fraction(xv, yv, 0.5, cy)
    vc = (chi * v).sum() / chi.sum()
    if step % round(0.05 / dt) == 0:
        print(f"{t:.3f} {cy:.5f} {vc:.5f}", flush=True)
    # ghost values: free slip at x = 0, 1 (dv/dx = 0); no slip at y = 0, 2 (u = 0 on the wall)
    vg = np.pad(v, ((1, 1), (0, 0)), mode="edge")
    ug = np.pad(u, ((0, 0), (1, 1)))
    ug[:, 0], ug[:, -1] = -u[:, 0], -u[:, -1]
    # u (interior faces): diffusion and advection
    lap_u = (u[2:, :] - 2 * u[1:-1, :] + u[:-2, :]) / h**2 + (
        ug[1:-1, 2:] - 2 * ug[1:-1, 1:-1] + ug[1:-1, :-2]
    ) / h**2
    v_at_u = 0.25 * (v[1:, :-1] + v[1:, 1:] + v[:-1, :-1] + v[:-1, 1:])
    adv_u = u[1:-1, :] * (u[2:, :] - u[:-2, :]) / (2 * h) + v_at_u * (
        ug[1:-1, 2:] - ug[1:-1, :-2]
    ) / (2 * h)
    # v (interior faces)
    lap_v = (vg[2:, 1:-1] - 2 * v[:, 1:-1] + vg[:-2, 1:-1]) / h**2 + (
        v[:, 2:] - 2 * v[:, 1:-1] + v[:, :-2]
    ) / h**2
    u_at_v = 0.25 * (u[:-1, :-1] + u[1:, :-1] + u[:-1, 1:] + u[1:, 1:])
    adv_v = u_at_v * (vg[2:, 1:-1] - vg[:-2, 1:-1]) / (2 * h) + v[:, 1:-1] * (
        v[:, 2:] - v[:, :-2]
    ) / (2 * h)
    u[1:-1, :] += dt * (nu * lap_u - adv_u)
    v[:, 1:-1] += dt * (nu * lap_v - adv_v + force / rho * chi[:, 1:-1])
    # projection
    div = ((u[1:, :] - u[:-1, :]) + (v[:, 1:] - v[:, :-1])) / h
    b = (div / dt).ravel()
    b[0] = 0.0
    rhs.setArray(b)
    ksp.solve(rhs, phi)
    p = phi.getArray().reshape(nx, ny)
    u[1:-1, :] -= dt * (p[1:, :] - p[:-1, :]) / h
    v[:, 1:-1] -= dt * (p[:, 1:] - p[:, :-1]) / h
    cy += dt * vc
    t += dt
    step += 1
chi = disk_fraction(xv, yv, 0.5, cy)
print(f"{t:.3f} {cy:.5f} {(chi * v).sum() / chi.sum():.5f}")
