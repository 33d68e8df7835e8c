//! The assembled velocity system is symmetric and positive definite (method.md §3.3), in 2D and
//! 3D, one- and two-phase, with fixed and moving walls.

mod common;
use common::*;
use mphflow::simulation::{Simulation, SimulationOptions};

/// Dense Cholesky; returns false if a pivot is not positive.
fn cholesky_ok(a: &[f64], n: usize) -> bool {
    let mut l = vec![0.0; n * n];
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= l[j * n + k] * l[j * n + k];
        }
        if d.is_nan() || d <= 0.0 {
            return false;
        }
        let d = d.sqrt();
        l[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            l[i * n + i.min(j)] = s / d;
        }
    }
    true
}

fn scene_text(dim: usize, two_phase: bool, wall_velocity: Option<&str>) -> String {
    let (min, max, imin, imax, bubble) = if dim == 2 {
        (
            "[-0.4, -0.4]",
            "[1.4, 1.4]",
            "[0.0, 0.0]",
            "[1.0, 1.0]",
            "center = [0.5, 0.5], radius = 0.3",
        )
    } else {
        (
            "[-0.4, -0.4, -0.4]",
            "[1.2, 1.2, 1.2]",
            "[0.0, 0.0, 0.0]",
            "[0.8, 0.8, 0.8]",
            "center = [0.4, 0.4, 0.4], radius = 0.25",
        )
    };
    let g = if dim == 2 {
        "[0.0, -9.8]"
    } else {
        "[0.0, 0.0, -9.8]"
    };
    let motion = wall_velocity
        .map(|v| format!("velocity = {v}\n"))
        .unwrap_or_default();
    let mut s = format!(
        "dim = {dim}\nspacing = 0.1\ndt = 1e-3\nend_time = 1.0\ngravity = {g}\n[domain]\nmin = {min}\nmax = {max}\n{TWO_PHASE}\n\
         [[wall]]\nname = \"box\"\ndensity = 1000.0\nshear_viscosity = 0.1\nbulk_modulus = 1.0e5\nbulk_viscosity = 1.0e3\nlayers = 4\n{motion}\
         geometry = {{ shape = \"tank\", min = {imin}, max = {imax} }}\n\
         [[region]]\nphase = \"heavy\"\ngeometry = {{ shape = \"box\", min = {imin}, max = {imax} }}\nvelocity = {}\n",
        if dim == 2 { "[0.3, -0.2]" } else { "[0.3, -0.2, 0.1]" }
    );
    if two_phase {
        s += &format!("[[region]]\nphase = \"light\"\ngeometry = {{ shape = \"circle\", {bubble} }}\n[interaction.heavy]\nlight = 0.0\n");
    }
    s
}

fn check_spd<const D: usize>(text: &str) {
    let mut sim: Simulation<D> = sim::<D>(scene(text), 1e-10, SimulationOptions::default());
    // a few steps so particles leave the lattice and walls move
    for _ in 0..3 {
        sim.step().unwrap();
    }
    let a = &sim.system.matrix;
    let n = a.rows();
    assert!(n > 0 && n < 3000, "test system has {n} unknowns");
    let asym = a.asymmetry();
    assert!(asym < 1e-12, "{D}D relative asymmetry {asym:e}");
    let dense = a.to_dense();
    assert!(
        cholesky_ok(&dense, n),
        "{D}D matrix is not positive definite"
    );
    // the smallest diagonal entry is at least the inertia rho/dt of the lightest phase
    let min_diag = (0..n)
        .map(|i| dense[i * n + i])
        .fold(f64::INFINITY, f64::min);
    assert!(
        min_diag >= 1.0 / 1e-3 * (1.0 - 1e-12),
        "diagonal {min_diag} below rho/dt"
    );
}

#[test]
fn spd_2d_single_phase_fixed_walls() {
    check_spd::<2>(&scene_text(2, false, None));
}

#[test]
fn spd_2d_two_phase_fixed_walls() {
    check_spd::<2>(&scene_text(2, true, None));
}

#[test]
fn spd_2d_two_phase_moving_walls() {
    check_spd::<2>(&scene_text(2, true, Some("[0.5, 0.0]")));
}

#[test]
fn spd_3d_single_phase_moving_walls() {
    check_spd::<3>(&scene_text(3, false, Some("[0.0, 0.0, 0.2]")));
}

#[test]
fn spd_3d_two_phase_fixed_walls() {
    check_spd::<3>(&scene_text(3, true, None));
}
