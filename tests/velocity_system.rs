//! The assembled velocity system is symmetric and positive definite (method.md §3.3), in 2D and
//! 3D, one- and two-phase, with fixed and moving walls; and the mixed system of the same step
//! eliminates to it.

mod common;
use common::*;
use mphflow::solver::{
    LinearSolver, NativeCg, Preconditioner, SolveReport, SolverError, SolverSettings,
};
use mphflow::step::{Simulation, SimulationOptions};
use mphflow::system::{MixedSystem, VelocitySystem};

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

/// Dense Gaussian elimination with partial pivoting: `x = A⁻¹ b` for a row-major `n × n` `A`.
fn dense_solve(mut a: Vec<f64>, mut b: Vec<f64>, n: usize) -> Vec<f64> {
    for c in 0..n {
        let p = (c..n)
            .max_by(|&i, &j| a[i * n + c].abs().total_cmp(&a[j * n + c].abs()))
            .unwrap();
        if p != c {
            for k in 0..n {
                a.swap(c * n + k, p * n + k);
            }
            b.swap(c, p);
        }
        let d = a[c * n + c];
        assert!(d != 0.0, "singular mixed system at column {c}");
        for i in c + 1..n {
            let f = a[i * n + c] / d;
            if f != 0.0 {
                for k in c..n {
                    a[i * n + k] -= f * a[c * n + k];
                }
                b[i] -= f * b[c];
            }
        }
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| a[i * n + k] * x[k]).sum();
        x[i] = (b[i] - s) / a[i * n + i];
    }
    x
}

fn dense_mixed_solution(sys: &MixedSystem) -> Vec<f64> {
    dense_solve(sys.matrix.to_dense(), sys.rhs.clone(), sys.unknowns())
}

/// Each step's start (scaled residual, and that of the start consistent with `uⁿ` alone).
type Starts = std::sync::Arc<std::sync::Mutex<Vec<(f64, f64)>>>;

/// Drives a simulation through the mixed formulation, solving each step's mixed system exactly;
/// with `Some(starts)` it starts `q` from the carried pressure and records each start there.
struct DenseMixed(Option<Starts>);

impl LinearSolver for DenseMixed {
    fn name(&self) -> String {
        "dense-mixed".into()
    }
    fn needs_pressure_coupling(&self) -> bool {
        true
    }
    fn solves_mixed(&self) -> bool {
        true
    }
    fn carries_pressure(&self) -> bool {
        self.0.is_some()
    }
    fn solve(&mut self, _: &VelocitySystem, _: &mut [f64]) -> Result<SolveReport, SolverError> {
        Err(SolverError::Backend("mixed only".into()))
    }
    fn solve_mixed(
        &mut self,
        sys: &MixedSystem,
        y: &mut [f64],
    ) -> Result<SolveReport, SolverError> {
        if let Some(starts) = &self.0 {
            // the carried start moves q only: the consistent one is rebuilt from its velocities
            let mut u = vec![0.0; sys.n_u];
            sys.velocities(y, &mut u);
            let mut consistent = vec![];
            sys.scaled_guess(&u, &mut consistent);
            starts
                .lock()
                .unwrap()
                .push((sys.relative_residual(y), sys.relative_residual(&consistent)));
        }
        y.copy_from_slice(&dense_mixed_solution(sys));
        Ok(SolveReport {
            iterations: 1,
            inner_iterations: 0,
            relative_residual: sys.relative_residual(y),
            converged: true,
            reason: "DENSE".into(),
            method: "dense".into(),
            preconditioner: "none".into(),
        })
    }
}

/// The mixed system of a step (issue 15) eliminates to that step's velocity system: for any
/// `u`, the velocity rows of the mixed residual with `q = Λ(Cᵀu + d^w)` are `b − A u`, and its
/// exact solution has the velocities of `A u = b` (CG to rtol 1e-13).
fn check_mixed_eliminates<const D: usize>(text: &str) {
    let n2 = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let gap =
        |a: &[f64], b: &[f64]| n2(&a.iter().zip(b).map(|(x, y)| x - y).collect::<Vec<_>>()) / n2(b);
    // step 1 from the same state: the mixed form's implicit A (C Λ Cᵀ never assembled) and its
    // b are those the velocity form assembles
    let mut velocity_form = sim::<D>(scene(text), 1e-12, SimulationOptions::default());
    let mut sim = Simulation::<D>::new(
        scene(text),
        Box::new(DenseMixed(None)),
        SimulationOptions::default(),
    );
    velocity_form.step().unwrap();
    sim.step().unwrap();
    assert!(
        sim.system.implicit_coupling,
        "{D}D: the mixed form assembles no C Λ Cᵀ"
    );
    let x: Vec<f64> = pseudo_random(sim.system.unknowns(), 3)
        .iter()
        .map(|r| r - 0.5)
        .collect();
    let (mut y1, mut y2, mut y3) = (vec![0.0; x.len()], vec![0.0; x.len()], vec![0.0; x.len()]);
    sim.system.apply(&x, &mut y1);
    velocity_form.system.matrix.mul_vec(&x, &mut y2);
    sim.system.explicit().matrix.mul_vec(&x, &mut y3);
    assert!(
        gap(&y1, &y2) < 1e-13,
        "{D}D: implicit A x off by {:e}",
        gap(&y1, &y2)
    );
    assert!(
        gap(&y3, &y2) < 1e-13,
        "{D}D: explicit() A x off by {:e}",
        gap(&y3, &y2)
    );
    let db = gap(&sim.system.rhs, &velocity_form.system.rhs);
    assert!(db < 1e-13, "{D}D: b off by {db:e}");
    eprintln!(
        "{D}D step 1: A x {:.1e}, explicit {:.1e}, b {db:.1e}",
        gap(&y1, &y2),
        gap(&y3, &y2)
    );
    // a second step, off the lattice
    sim.step().unwrap();
    let sys = &sim.system.explicit();
    let mixed = &sim.mixed;
    assert_eq!(mixed.n_u, sys.unknowns());
    assert!(
        mixed.n_q > sys.n_fluid,
        "{D}D: wall carriers are pressure unknowns too"
    );
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    // elimination, for a pseudo-random u
    let u: Vec<f64> = pseudo_random(sys.unknowns(), 7)
        .iter()
        .map(|r| r - 0.5)
        .collect();
    let mut au = vec![0.0; u.len()];
    sys.matrix.mul_vec(&u, &mut au);
    let r_velocity: Vec<f64> = sys.rhs.iter().zip(&au).map(|(b, a)| b - a).collect();
    let mut y = vec![];
    mixed.scaled_guess(&u, &mut y);
    let mut ky = vec![0.0; y.len()];
    mixed.matrix.mul_vec(&y, &mut ky);
    // the Krylov operator's product (u rows in dim × dim blocks, rebuilt into step 1's
    // buffers) is the scalar matrix's, up to the order of the C columns' sum
    let mut fast = vec![0.0; y.len()];
    mixed.mul_vec(&y, &mut fast);
    let product = gap(&fast, &ky);
    assert!(
        product < 1e-14,
        "{D}D: MixedSystem::mul_vec off by {product:e}"
    );
    let r_mixed: Vec<f64> = (0..mixed.n_u)
        .map(|k| (mixed.rhs[k] - ky[k]) / mixed.scale[k])
        .collect();
    let q_rows = norm(
        &(mixed.n_u..mixed.unknowns())
            .map(|k| mixed.rhs[k] - ky[k])
            .collect::<Vec<_>>(),
    );
    let diff: Vec<f64> = r_mixed
        .iter()
        .zip(&r_velocity)
        .map(|(a, b)| a - b)
        .collect();
    let elim = norm(&diff) / norm(&r_velocity);
    eprintln!("{D}D: elimination {elim:.2e}, pressure rows {q_rows:.2e}");
    assert!(
        elim < 1e-12,
        "{D}D: mixed u rows differ from b − A u by {elim:e}"
    );
    assert!(
        q_rows < 1e-9 * norm(&mixed.rhs).max(1.0),
        "{D}D: q rows not satisfied: {q_rows:e}"
    );
    // solution
    let mut u_ref = vec![0.0; sys.unknowns()];
    let mut cg = NativeCg::new(
        SolverSettings {
            rtol: 1e-13,
            max_iterations: 50_000,
        },
        Preconditioner::BlockJacobi,
    );
    assert!(cg.solve(sys, &mut u_ref).unwrap().converged);
    let mut u_mixed = vec![0.0; mixed.n_u];
    mixed.velocities(&dense_mixed_solution(mixed), &mut u_mixed);
    let diff: Vec<f64> = u_mixed.iter().zip(&u_ref).map(|(a, b)| a - b).collect();
    let d = norm(&diff) / norm(&u_ref);
    eprintln!("{D}D: mixed against velocity solve {d:.2e}");
    assert!(d < 1e-10, "{D}D: mixed velocities differ by {d:e}");
}

#[test]
fn mixed_system_eliminates_2d_single_phase_moving_walls() {
    check_mixed_eliminates::<2>(&scene_text(2, false, Some("[0.5, 0.0]")));
}

#[test]
fn mixed_system_eliminates_2d_density_ratio_1000() {
    check_mixed_eliminates::<2>(&scene_text(2, true, Some("[0.5, 0.0]")));
}

#[test]
fn mixed_system_eliminates_3d_density_ratio_1000_moving_walls() {
    check_mixed_eliminates::<3>(&scene_text(3, true, Some("[0.0, 0.0, 0.2]")));
}

/// The carried start (`CarriedPressure`) lies on a line through the consistent start, at least
/// residual: never further from the answer than the consistent start, and, where sound waves
/// carry the pressure (`κ Δt / λ = 0.1` here, as in the bubble scenes), at least ten times
/// closer from the third step on (measured: 30–150×). What it carries is the pressure of
/// method.md §4 that the solve left.
fn check_carried_start<const D: usize>(text: &str) {
    let starts = Starts::default();
    let mut sim = Simulation::<D>::new(
        scene(text),
        Box::new(DenseMixed(Some(starts.clone()))),
        SimulationOptions::default(),
    );
    for _ in 0..6 {
        sim.step().unwrap();
    }
    let starts = starts.lock().unwrap().clone();
    eprintln!("{D}D starts (carried, consistent): {starts:?}");
    assert_eq!(
        starts[0].0, starts[0].1,
        "{D}D: nothing is carried into step 1"
    );
    for (n, &(carried, consistent)) in starts.iter().enumerate() {
        assert!(
            carried <= consistent * (1.0 + 1e-9),
            "{D}D step {}: the carried start's residual {carried:e} exceeds the consistent one's {consistent:e}",
            n + 1
        );
    }
    for (n, &(carried, consistent)) in starts.iter().enumerate().skip(2) {
        assert!(
            carried < 0.1 * consistent,
            "{D}D step {}: the carried start's residual {carried:e} is not below a tenth of the consistent one's {consistent:e}",
            n + 1
        );
    }
    // Ψ_k = q_k + p'_k of the last solve is the pressure the step leaves (method.md §4)
    let pressure = sim.pressure();
    let scale = pressure.iter().fold(0.0f64, |m, p| m.max(p.abs()));
    let carried: Vec<usize> = sim.mixed.particle.iter().map(|&k| k as usize).collect();
    assert!(
        carried.len() > sim.particles.n_fluid,
        "{D}D: walls carry pressure too"
    );
    for &k in &carried {
        let psi = sim
            .carried_pressure()
            .get(k)
            .expect("every carrier is kept");
        assert!(
            (psi - pressure[k]).abs() <= 1e-9 * scale,
            "{D}D particle {k}: carried {psi:e}, pressure {:e}",
            pressure[k]
        );
    }
}

/// [`scene_text`] nearly incompressible: `λ Δt / (ρ l²) = 100` (`bubble_rise`: 250 at spacing
/// 0.02), `κ Δt / λ = 0.1` as before.
/// Each replacement must find its line, so that a change of the scene cannot leave it soft.
fn stiff(mut text: String) -> String {
    for (from, to) in [
        ("bulk_modulus = 1.0e5", "bulk_modulus = 1.0e8"),
        ("bulk_viscosity = 1.0e3", "bulk_viscosity = 1.0e6"),
        ("bulk_modulus = 1.0e3", "bulk_modulus = 1.0e6"),
        ("bulk_viscosity = 1.0e1", "bulk_viscosity = 1.0e4"),
    ] {
        assert!(
            text.contains(from),
            "the scene no longer sets `{from}`:\n{text}"
        );
        text = text.replace(from, to);
    }
    text
}

#[test]
fn the_carried_start_is_never_further_2d_density_ratio_1000_moving_walls() {
    check_carried_start::<2>(&stiff(scene_text(2, true, Some("[0.5, 0.0]"))));
}

#[test]
fn the_carried_start_is_never_further_3d_density_ratio_1000() {
    check_carried_start::<3>(&stiff(scene_text(3, true, None)));
}
