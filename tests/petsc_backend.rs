//! PETSc backend against the native CG on synthetic SPD block systems.
//!
//! PETSc is initialised once per process and is not thread-safe, so every test holds [`petsc()`]'s
//! lock. The options database is global: a test sets the options it needs through [`Options`],
//! which clears them again when dropped (before the lock is released).
#![cfg(feature = "petsc")]

use mphflow::scene::PetscSettings;
use mphflow::solver::petsc::{self, PetscKsp};
use mphflow::solver::{LinearSolver, NativeCg, Preconditioner, SolverError, SolverSettings};
use mphflow::system::{BlockCsr, VelocitySystem};

mod common;
use common::petsc;

/// Global PETSc options set for one test and cleared on drop.
struct Options(Vec<String>);

impl Options {
    fn set(options: &[(&str, Option<&str>)]) -> Options {
        for (name, value) in options {
            petsc::set_option(name, *value).expect("option is set");
        }
        Options(options.iter().map(|(n, _)| n.to_string()).collect())
    }

    /// Also clears `names` on drop (options a scene string inserted).
    fn clearing(mut self, names: &[&str]) -> Options {
        self.0.extend(names.iter().map(|n| n.to_string()));
        self
    }
}

impl Drop for Options {
    fn drop(&mut self) {
        for name in &self.0 {
            let _ = petsc::clear_option(name);
        }
    }
}

/// xorshift64*: deterministic jitter without a dependency.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Particles on a jittered `side^dim` lattice (spacing 1, jitter ±0.3), pair blocks
/// `K_ij = -w(r)(I + α e eᵀ)` with `w = (1 - r/h)²` for `r < h`, diagonal blocks
/// `m_i I + Σ_j w(I + α e eᵀ)`, plus a small skew part `∓w γ S` in each pair block so that blocks
/// are not symmetric while `A` is (as in `C Λ Cᵀ`); the mass jumps ×1000 between stripes of 4 lattice columns
/// (density ratio 1000). `b = A x_exact` for a smooth `x_exact`.
const SKEW: f64 = 0.05;

fn lattice_system(dim: usize, side: usize, seed: u64) -> VelocitySystem {
    let (h, alpha) = (2.1, 0.5);
    // Antisymmetric 3×3 (its top-left 2×2 in 2D); A_ji = A_ijᵀ still holds.
    let skew = [0.0, 3.0, -2.0, -3.0, 0.0, 1.0, 2.0, -1.0, 0.0];
    let mut rng = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    let n = side.pow(dim as u32);
    let mut pos = vec![0.0; n * dim];
    for i in 0..n {
        let mut rest = i;
        for k in 0..dim {
            pos[i * dim + k] = (rest % side) as f64 + 0.6 * (rng.uniform() - 0.5);
            rest /= side;
        }
    }
    let mass = |i: usize| {
        if ((i % side) / 4).is_multiple_of(2) {
            1e-3
        } else {
            1.0
        }
    };
    let b2 = dim * dim;
    let mut a = BlockCsr {
        bs: dim,
        row_ptr: vec![0],
        col_idx: vec![],
        values: vec![],
    };
    for i in 0..n {
        let mut diagonal = vec![0.0; b2];
        let mut row: Vec<(u32, Vec<f64>)> = Vec::new();
        for j in 0..n {
            if j == i {
                continue;
            }
            let d: Vec<f64> = (0..dim)
                .map(|k| pos[j * dim + k] - pos[i * dim + k])
                .collect();
            let r = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            if r >= h {
                continue;
            }
            let w = (1.0 - r / h).powi(2);
            let pair_sign = if i < j { 1.0 } else { -1.0 };
            let mut block = vec![0.0; b2];
            for p in 0..dim {
                for q in 0..dim {
                    let kpq = w * (f64::from(u8::from(p == q)) + alpha * d[p] * d[q] / (r * r));
                    block[p * dim + q] = -kpq - pair_sign * w * SKEW * skew[p * 3 + q];
                    diagonal[p * dim + q] += kpq;
                }
            }
            row.push((j as u32, block));
        }
        for p in 0..dim {
            diagonal[p * dim + p] += mass(i);
        }
        row.push((i as u32, diagonal));
        row.sort_by_key(|(c, _)| *c);
        for (c, block) in row {
            a.col_idx.push(c);
            a.values.extend(block);
        }
        a.row_ptr.push(a.col_idx.len());
    }
    let x_exact: Vec<f64> = (0..n * dim)
        .map(|u| ((u / dim) as f64 * 0.05 + (u % dim) as f64).sin() + 0.5 * (u % dim) as f64)
        .collect();
    let mut rhs = vec![0.0; n * dim];
    a.mul_vec(&x_exact, &mut rhs);
    VelocitySystem {
        dim,
        n_fluid: n,
        matrix: a,
        rhs,
        coupling: Default::default(),
        divergence: Default::default(),
        implicit_coupling: false,
    }
}

fn settings(rtol: f64) -> SolverSettings {
    SolverSettings {
        rtol,
        max_iterations: 20_000,
    }
}

fn scene_options(options: &str, pc_lag: Option<usize>) -> PetscSettings {
    PetscSettings {
        options: options.into(),
        pc_lag,
    }
}

/// The native block-Jacobi CG solution at rtol 1e-12.
fn reference_solution(system: &VelocitySystem) -> Vec<f64> {
    let mut x = vec![0.0; system.unknowns()];
    let report = NativeCg::new(settings(1e-12), Preconditioner::BlockJacobi)
        .solve(system, &mut x)
        .unwrap();
    assert!(
        report.converged,
        "native CG reference converges: {report:?}"
    );
    x
}

fn relative_difference(x: &[f64], y: &[f64]) -> f64 {
    let diff: f64 = x.iter().zip(y).map(|(a, b)| (a - b) * (a - b)).sum();
    let norm: f64 = y.iter().map(|b| b * b).sum();
    (diff / norm).sqrt()
}

fn systems() -> Vec<VelocitySystem> {
    vec![lattice_system(2, 30, 1), lattice_system(3, 10, 2)]
}

/// Solves each system with a fresh PetscKsp at rtol 1e-10 and compares with the native CG.
fn assert_matches_native(options: &str, method: &str, preconditioner: &str) {
    for system in systems() {
        let mut solver = PetscKsp::new(&settings(1e-10), &scene_options(options, None)).unwrap();
        let mut x = vec![0.0; system.unknowns()];
        let report = solver.solve(&system, &mut x).unwrap();
        let error = relative_difference(&x, &reference_solution(&system));
        eprintln!(
            "dim {} {options:?}: {report:?}, difference from native {error:.2e}",
            system.dim
        );
        assert!(system.matrix.asymmetry() < 1e-15);
        assert_eq!(report.reason, "CONVERGED_RTOL");
        assert!(report.converged);
        assert_eq!(
            (report.method.as_str(), report.preconditioner.as_str()),
            (method, preconditioner)
        );
        assert!((report.relative_residual - system.relative_residual(&x)).abs() < 1e-15);
        assert!(
            error < 1e-8,
            "dim {}: PETSc and native CG differ by {error:e}",
            system.dim
        );
    }
}

#[test]
fn cg_jacobi_matches_native_cg_in_2d_and_3d() {
    let _petsc = petsc();
    let _cleanup = Options(vec![]).clearing(&["-ksp_type", "-pc_type"]);
    assert_matches_native("-ksp_type cg -pc_type jacobi", "cg", "jacobi");
}

#[test]
fn default_gmres_hypre_matches_native_cg_in_2d_and_3d() {
    let _petsc = petsc();
    assert_matches_native("", "gmres", "hypre");
}

#[test]
fn iteration_cap_is_reported_as_diverged_its_not_an_error() {
    let _petsc = petsc();
    let _options = Options::set(&[("-ksp_max_it", Some("2"))]);
    let system = lattice_system(2, 30, 3);
    let mut solver = PetscKsp::new(&settings(1e-10), &PetscSettings::default()).unwrap();
    let mut x = vec![0.0; system.unknowns()];
    let report = solver.solve(&system, &mut x).unwrap();
    assert!(!report.converged);
    assert_eq!(report.reason, "DIVERGED_ITS");
    assert_eq!(report.iterations, 2);
    assert!(report.relative_residual > 1e-10);
}

#[test]
fn unknown_ksp_type_is_a_backend_error_with_petscs_message() {
    let _petsc = petsc();
    let _options = Options::set(&[("-ksp_type", Some("nonsense"))]);
    match PetscKsp::new(&settings(1e-10), &PetscSettings::default()) {
        Err(SolverError::Backend(message)) => {
            eprintln!("PETSc error as reported: {message}");
            assert!(
                message.contains("Unable to find requested KSP type nonsense"),
                "message: {message}"
            );
        }
        Err(other) => panic!("expected a backend error, got {other:?}"),
        Ok(_) => panic!("an unknown KSP type was accepted"),
    }
}

#[test]
fn scene_options_lose_to_options_already_set() {
    let _petsc = petsc();
    // `-ksp_type cg` stands for the environment or the command line, set before the scene's.
    let _options =
        Options::set(&[("-ksp_type", Some("cg"))]).clearing(&["-pc_type", "-ksp_max_it"]);
    let scene = scene_options("-ksp_type bcgs -pc_type jacobi -ksp_max_it 77", None);
    let solver = PetscKsp::new(&settings(1e-7), &scene).unwrap();
    assert_eq!(solver.method().unwrap(), "cg");
    assert_eq!(solver.preconditioner().unwrap(), "jacobi");
    assert_eq!(solver.tolerances().unwrap(), (1e-7, 77));
}

#[test]
fn scene_defaults_come_from_solver_settings() {
    let _petsc = petsc();
    let solver = PetscKsp::new(
        &SolverSettings {
            rtol: 3e-9,
            max_iterations: 123,
        },
        &PetscSettings::default(),
    )
    .unwrap();
    assert_eq!(solver.tolerances().unwrap(), (3e-9, 123));
    assert_eq!(
        (solver.method().unwrap(), solver.preconditioner().unwrap()),
        ("gmres".into(), "hypre".into())
    );
}

/// Three steps whose matrices differ (new jitter), solved with an exact LU preconditioner: a
/// rebuilt LU converges in one iteration, a lagged (stale) one needs more.
#[test]
fn pc_lag_reuses_the_preconditioner_and_keeps_the_solution() {
    let _petsc = petsc();
    let _options = Options::set(&[("-pc_type", Some("lu"))]);
    let steps: Vec<VelocitySystem> = (10..13).map(|seed| lattice_system(2, 20, seed)).collect();
    for (pc_lag, expect_fresh) in [(None, [true, true, true]), (Some(2), [true, false, true])] {
        let mut solver = PetscKsp::new(&settings(1e-10), &scene_options("", pc_lag)).unwrap();
        for (system, fresh) in steps.iter().zip(expect_fresh) {
            let mut x = vec![0.0; system.unknowns()];
            let report = solver.solve(system, &mut x).unwrap();
            assert_eq!(report.reason, "CONVERGED_RTOL");
            assert_eq!(
                report.iterations == 1,
                fresh,
                "pc_lag {pc_lag:?}: {report:?}"
            );
            let error = relative_difference(&x, &reference_solution(system));
            assert!(
                error < 1e-8,
                "pc_lag {pc_lag:?}: differs from native by {error:e}"
            );
        }
    }
}

#[test]
fn a_change_of_size_rebuilds_the_krylov_solver() {
    let _petsc = petsc();
    let _options = Options::set(&[("-pc_type", Some("lu"))]);
    let mut solver = PetscKsp::new(&settings(1e-10), &scene_options("", Some(10))).unwrap();
    for system in [
        lattice_system(2, 20, 4),
        lattice_system(2, 15, 5),
        lattice_system(3, 6, 6),
    ] {
        let mut x = vec![0.0; system.unknowns()];
        let report = solver.solve(&system, &mut x).unwrap();
        assert_eq!(
            (report.iterations, report.reason.as_str()),
            (1, "CONVERGED_RTOL"),
            "{report:?}"
        );
        assert!(relative_difference(&x, &reference_solution(&system)) < 1e-8);
    }
}

#[test]
fn blocked_matrix_formats_from_options_give_the_same_solution() {
    let _petsc = petsc();
    let system = lattice_system(3, 8, 7);
    let reference = reference_solution(&system);
    for mat_type in ["baij", "sbaij"] {
        let _options = Options::set(&[
            ("-mat_type", Some(mat_type)),
            ("-ksp_type", Some("cg")),
            ("-pc_type", Some("jacobi")),
        ]);
        let mut solver = PetscKsp::new(&settings(1e-10), &PetscSettings::default()).unwrap();
        let mut x = vec![0.0; system.unknowns()];
        let report = solver.solve(&system, &mut x).unwrap();
        assert_eq!(report.reason, "CONVERGED_RTOL", "{mat_type}");
        assert!(relative_difference(&x, &reference) < 1e-8, "{mat_type}");
    }
}

#[test]
fn initial_guess_is_used() {
    let _petsc = petsc();
    let system = lattice_system(2, 20, 8);
    let mut x = reference_solution(&system);
    let mut solver = PetscKsp::new(&settings(1e-6), &PetscSettings::default()).unwrap();
    let report = solver.solve(&system, &mut x).unwrap();
    assert_eq!(report.iterations, 0, "{report:?}");
    assert!(report.converged);
}

#[test]
fn zero_rhs_gives_zero_velocity_without_iterating() {
    let _petsc = petsc();
    let mut system = lattice_system(2, 10, 9);
    system.rhs.iter_mut().for_each(|b| *b = 0.0);
    let mut x = vec![1.0; system.unknowns()];
    let report = PetscKsp::new(&settings(1e-10), &PetscSettings::default())
        .unwrap()
        .solve(&system, &mut x)
        .unwrap();
    assert!(report.converged && report.iterations == 0);
    assert!(x.iter().all(|&v| v == 0.0));
}

#[test]
fn non_finite_systems_are_rejected_before_petsc() {
    let _petsc = petsc();
    let mut system = lattice_system(2, 10, 10);
    system.rhs[5] = f64::NAN;
    let mut x = vec![0.0; system.unknowns()];
    let result = PetscKsp::new(&settings(1e-10), &PetscSettings::default())
        .unwrap()
        .solve(&system, &mut x);
    assert!(
        matches!(result, Err(SolverError::NonFinite(_))),
        "{result:?}"
    );
}

#[test]
fn dumped_systems_read_back_equal() {
    let _petsc = petsc();
    let dir = tempfile::tempdir().unwrap();
    for (stem, mut system) in [
        ("step2d", lattice_system(2, 12, 11)),
        ("step3d", lattice_system(3, 5, 12)),
    ] {
        // Distinct values everywhere, so a transposed or misplaced entry cannot go unnoticed.
        system
            .matrix
            .values
            .iter_mut()
            .enumerate()
            .for_each(|(k, v)| *v += k as f64 * 1e-3);
        let path = petsc::dump_system(&system, dir.path(), stem).unwrap();
        assert_eq!(path, dir.path().join(format!("{stem}.bin")));
        assert!(dir.path().join(format!("{stem}.bin.info")).is_file());
        let loaded = petsc::load_system(&path).unwrap();
        assert_eq!((loaded.dim, loaded.n_fluid), (system.dim, system.n_fluid));
        assert_eq!(loaded.matrix.row_ptr, system.matrix.row_ptr);
        assert_eq!(loaded.matrix.col_idx, system.matrix.col_idx);
        assert_eq!(loaded.matrix.values, system.matrix.values);
        assert_eq!(loaded.rhs, system.rhs);
    }
}

#[test]
fn dump_into_a_missing_directory_is_a_backend_error() {
    let _petsc = petsc();
    let system = lattice_system(2, 4, 13);
    let result = petsc::dump_system(&system, std::path::Path::new("/nonexistent/dir"), "x");
    assert!(
        matches!(&result, Err(SolverError::Backend(m)) if m.contains("/nonexistent/dir/x.bin")),
        "{result:?}"
    );
}

/// The mixed solver's operator is a shell over mphflow's own product (`Mat::shell_over`): its
/// `MatMult` and `MatMultTranspose` equal those of PETSc's AIJ copy of the same matrix (one made
/// over `CsrArrays`, one by insertion), on a non-symmetric matrix with empty and full rows.
#[test]
fn shell_operator_products_equal_petscs_aij() {
    let _lock = petsc();
    // 6 × 6, row 2 empty, row 5 full, no symmetry
    let rows: [&[(u32, f64)]; 6] = [
        &[(0, 4.0), (3, -1.5)],
        &[(1, 2.0), (2, 0.25), (5, 3.0)],
        &[],
        &[(0, -2.0), (3, 5.0), (4, 1.0)],
        &[(1, 0.5), (4, -3.0)],
        &[(0, 1.0), (1, -1.0), (2, 2.0), (3, -2.0), (4, 3.0), (5, 7.0)],
    ];
    let mut a = BlockCsr {
        bs: 1,
        row_ptr: vec![0],
        ..Default::default()
    };
    for row in rows {
        for &(c, v) in row {
            a.col_idx.push(c);
            a.values.push(v);
        }
        a.row_ptr.push(a.col_idx.len());
    }
    let x: Vec<f64> = (0..6)
        .map(|i| 1.0 + 0.5 * i as f64 - 0.1 * (i * i) as f64)
        .collect();
    let mut dense_ax = vec![0.0; 6];
    let mut dense_atx = vec![0.0; 6];
    for (i, row) in rows.iter().enumerate() {
        for &(c, v) in row.iter() {
            dense_ax[i] += v * x[c as usize];
            dense_atx[c as usize] += v * x[i];
        }
    }
    let mut arrays = petsc::CsrArrays::default();
    arrays.refill(&a).unwrap();
    let over_arrays = petsc::Mat::over_csr_arrays(&mut arrays).unwrap();
    let inserted = petsc::Mat::from_block_csr_unsymmetric(&a).unwrap();
    // SAFETY: `a` outlives `shell`, and nothing else holds it.
    let shell = unsafe { petsc::Mat::shell_over(&a) }.unwrap();
    let (mut xv, mut yv) = shell.create_vecs().unwrap();
    xv.copy_from(&x).unwrap();
    for (name, m) in [
        ("shell", &shell),
        ("aij over arrays", &over_arrays),
        ("aij inserted", &inserted),
    ] {
        let mut y = vec![0.0; 6];
        m.mult(&xv, &mut yv).unwrap();
        yv.copy_to(&mut y).unwrap();
        assert!(
            relative_difference(&y, &dense_ax) < 1e-15,
            "{name}: A x = {y:?}, expected {dense_ax:?}"
        );
        m.mult_transpose(&xv, &mut yv).unwrap();
        yv.copy_to(&mut y).unwrap();
        assert!(
            relative_difference(&y, &dense_atx) < 1e-15,
            "{name}: Aᵀ x = {y:?}, expected {dense_atx:?}"
        );
    }
    // a block matrix is refused, not multiplied wrongly
    let blocked = BlockCsr {
        bs: 2,
        row_ptr: vec![0, 1],
        col_idx: vec![0],
        values: vec![1.0, 0.0, 0.0, 1.0],
    };
    // SAFETY: refused before PETSc keeps any pointer.
    let refused = unsafe { petsc::Mat::shell_over(&blocked) };
    assert!(refused.is_err());
    let mut arrays = petsc::CsrArrays::default();
    let bad = BlockCsr {
        bs: 1,
        row_ptr: vec![0, 2, 2],
        col_idx: vec![1, 0],
        values: vec![1.0, 2.0],
    };
    let err = arrays.refill(&bad).unwrap_err().to_string();
    assert!(err.contains("row 0"), "{err}");
    // a row_ptr that does not end at the stored entries is refused, not followed
    let short = BlockCsr {
        bs: 1,
        row_ptr: vec![0, 1, 3],
        col_idx: vec![0, 1],
        values: vec![1.0, 2.0],
    };
    let err = arrays.refill(&short).unwrap_err().to_string();
    assert!(err.contains("malformed"), "{err}");
}
