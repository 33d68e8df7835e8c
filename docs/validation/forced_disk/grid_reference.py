#!/usr/bin/python3
"""Grid reference for issue 14's forced-disk probe (docs/validation/lattice-rigidity.md §5).

One incompressible fluid (rho 1000, mu 10) in the box [0,1] x [0,2]: no-slip at y = 0 and 2,
free slip at x = 0 and 1, at rest at t = 0. A body force F = 882 N/m^3 upwards acts on the
material disk of radius 0.25 that starts centred at (0.5, 0.5).
Prints t, y_c and v_c (the disk's mean vertical velocity) every 0.05 s.

Two ways to carry the disk (the third argument):
- "rigid": the force acts on a disk of fixed shape moved with the mean velocity of its fluid;
- "material" (the default): the disk is its fluid. 4 x 4 marker points per cell, each with its
  share of the disk's area, move with the bilinearly interpolated grid velocity; each spreads
  its force to the v faces with the same bilinear weights (so the total force is exact), and
  y_c, v_c are the markers' means, as for the particles. This is the problem the particle
  scene solves: the disk deforms with the flow.

A MAC grid, explicit central advection and diffusion, and a projection whose Neumann pressure
Poisson problem is factorised once by PETSc (petsc4py; Debian's python3-petsc4py).
Usage: /usr/bin/python3 grid_reference.py [cells across, default 100] [dt, default 1e-3]
       [rigid|material, default material] [force density, default 882 N/m^3]
"""
import sys
import numpy as np
from petsc4py import PETSc

nx = int(sys.argv[1]) if len(sys.argv) > 1 else 100
dt = float(sys.argv[2]) if len(sys.argv) > 2 else 1e-3
mode = sys.argv[3] if len(sys.argv) > 3 else "material"
assert mode in ("rigid", "material"), "the third argument is rigid or material"
force = float(sys.argv[4]) if len(sys.argv) > 4 else 882.0
ny, h = 2 * nx, 1.0 / nx
rho, mu, radius, t_end = 1000.0, 10.0, 0.25, 0.5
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


def bilinear(px, py, ox, oy, shape):
    """Indices and weights of the 4 nodes of a grid with origin (ox, oy), spacing h, around
    each point (clamped to the grid)."""
    fx, fy = (px - ox) / h, (py - oy) / h
    i0 = np.clip(np.floor(fx).astype(int), 0, shape[0] - 2)
    j0 = np.clip(np.floor(fy).astype(int), 0, shape[1] - 2)
    ax, ay = np.clip(fx - i0, 0.0, 1.0), np.clip(fy - j0, 0.0, 1.0)
    return [
        (i0, j0, (1 - ax) * (1 - ay)),
        (i0 + 1, j0, ax * (1 - ay)),
        (i0, j0 + 1, (1 - ax) * ay),
        (i0 + 1, j0 + 1, ax * ay),
    ]


def sample(field, nodes):
    return sum(w * field[i, j] for i, j, w in nodes)


# markers: 4 x 4 per cell inside the disk, each with area (h/4)^2 (only for "material")
hm = h / 4
g = (np.arange(round(1.0 / hm)) + 0.5) * hm
mx, my = np.meshgrid(g, g, indexing="ij")
inside = (mx - 0.5) ** 2 + (my - 0.5) ** 2 <= radius**2
mx, my = mx[inside], my[inside]
marker_area = np.pi * radius**2 / mx.size  # the disk's exact area, shared


def marker_velocities(px, py):
    uu = sample(u, bilinear(px, py, 0.0, 0.5 * h, u.shape))
    vv = sample(v, bilinear(px, py, 0.5 * h, 0.0, v.shape))
    return uu, vv


def marker_force_fraction(px, py):
    """The markers' area spread to the v faces, as a fraction of each face's cell (h^2)."""
    chi = np.zeros(v.shape)
    for i, j, w in bilinear(px, py, 0.5 * h, 0.0, v.shape):
        np.add.at(chi, (i, j), w * marker_area / h**2)
    return chi


xv = (np.arange(nx) + 0.5)[:, None] * h  # v faces
yv = np.arange(ny + 1)[None, :] * h
cy, t, step = 0.5, 0.0, 0
print("t y_c v_c")
while t < t_end - 1e-12:
    if mode == "rigid":
        chi = disk_fraction(xv, yv, 0.5, cy)
        vc = (chi * v).sum() / chi.sum()
    else:
        chi = marker_force_fraction(mx, my)
        mu_x, mv_y = marker_velocities(mx, my)
        cy, vc = my.mean(), mv_y.mean()
    if step % round(0.05 / dt) == 0:
        print(f"{t:.3f} {cy:.5f} {vc:.6g}", flush=True)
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
    if mode == "rigid":
        cy += dt * vc
    else:  # midpoint rule on the new velocity field
        hx, hy = mx + 0.5 * dt * mu_x, my + 0.5 * dt * mv_y
        ux, vy = marker_velocities(hx, hy)
        mx, my = mx + dt * ux, my + dt * vy
    t += dt
    step += 1
if mode == "rigid":
    chi = disk_fraction(xv, yv, 0.5, cy)
    print(f"{t:.3f} {cy:.5f} {(chi * v).sum() / chi.sum():.6g}")
else:
    print(f"{t:.3f} {my.mean():.5f} {marker_velocities(mx, my)[1].mean():.6g}")
