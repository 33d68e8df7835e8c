//! The pressure-Schur preconditioner (`solver::schur`): with no viscosity and an exact inner
//! solve it is the exact inverse of the velocity system (Sherman–Morrison–Woodbury), and CG
//! with it solves real scenes to the same answer as block-Jacobi CG.

use mphflow::scene::Scene;
use mphflow::solver::schur::{JacobiCg, PressureSchur};
use mphflow::solver::{LinearSolver, NativeCg, Preconditioner, SolverSettings};
use mphflow::step::{Simulation, SimulationOptions};
use mphflow::system::VelocitySystem;
use std::path::Path;

mod common;
use common::{case, rel_diff, system_of};

fn schur_solver(rtol: f64, inner_rtol: f64) -> Box<dyn LinearSolver> {
    Box::new(NativeCg::with_schur_inner(
        SolverSettings {
            rtol,
            max_iterations: 20_000,
        },
        Preconditioner::PressureSchur,
        Box::new(JacobiCg::new(inner_rtol, 20_000)),
    ))
}

/// The system of the third step, with the pressure coupling assembled. The pressure-Schur
/// CG takes `C Λ Cᵀ` implicit: the step assembles only `M + K`.
fn schur_system_of<const D: usize>(scene: Scene) -> VelocitySystem {
    let sys = system_of::<D>(scene, schur_solver(1e-8, 1e-10));
    assert!(sys.implicit_coupling);
    sys
}

/// `|B A x − x| / |x|` for a fixed pseudo-random `x`, inner solve to 1e-13.
fn inverse_error(sys: &VelocitySystem) -> f64 {
    let n = sys.unknowns();
    let x: Vec<f64> = (0..n)
        .map(|i| ((i * 7919) % 1000) as f64 / 1000.0 - 0.5)
        .collect();
    let mut ax = vec![0.0; n];
    sys.apply(&x, &mut ax);
    let mut pc = PressureSchur::new(Box::new(JacobiCg::new(1e-13, 100_000)));
    pc.setup(sys).unwrap();
    let mut z = vec![0.0; n];
    pc.apply(sys, &ax, &mut z).unwrap();
    rel_diff(&z, &x)
}

const INVISCID: [&str; 3] = [
    "phase.0.shear_viscosity=0.0",
    "phase.1.shear_viscosity=0.0",
    "wall.0.shear_viscosity=0.0",
];

#[test]
fn without_viscosity_the_preconditioner_inverts_the_system_2d_two_phase() {
    let mut o = vec!["spacing=0.04"];
    o.extend(INVISCID);
    let e = inverse_error(&schur_system_of::<2>(case("bubble_rise.toml", &o)));
    assert!(e < 1e-6, "B A x differs from x by {e:e}");
}

#[test]
fn without_viscosity_the_preconditioner_inverts_the_system_3d() {
    let e = inverse_error(&schur_system_of::<3>(case(
        "cube_collapse_3d.toml",
        &["phase.0.shear_viscosity=0.0", "wall.0.shear_viscosity=0.0"],
    )));
    assert!(e < 1e-6, "B A x differs from x by {e:e}");
}

#[test]
fn with_viscosity_the_preconditioner_is_not_exact_but_close() {
    // K is not in B: the error is ‖M⁻¹K‖-sized, small for water, never zero.
    let e = inverse_error(&schur_system_of::<2>(case(
        "bubble_rise.toml",
        &["spacing=0.04"],
    )));
    assert!(e > 1e-12 && e < 0.05, "B A x differs from x by {e:e}");
}

/// Solves the same system with block-Jacobi CG (on the copy with `C Λ Cᵀ` assembled) and
/// pressure-Schur CG (with `C Λ Cᵀ` implicit) at rtol 1e-10.
fn compare_with_block_jacobi(
    sys: &VelocitySystem,
    mut schur: Box<dyn LinearSolver>,
) -> (f64, usize, usize) {
    let mut reference = NativeCg::new(
        SolverSettings {
            rtol: 1e-10,
            max_iterations: 50_000,
        },
        Preconditioner::BlockJacobi,
    );
    let n = sys.unknowns();
    let mut x_ref = vec![0.0; n];
    let assembled = sys.explicit();
    assert!(!assembled.implicit_coupling);
    let r_ref = reference.solve(&assembled, &mut x_ref).unwrap();
    assert!(r_ref.converged);
    let mut x = vec![0.0; n];
    let r = schur.solve(sys, &mut x).unwrap();
    assert!(r.converged, "{r:?}");
    assert!(r.relative_residual <= 1e-10, "{r:?}");
    assert!(r.inner_iterations > 0, "{r:?}");
    (rel_diff(&x, &x_ref), r.iterations, r_ref.iterations)
}

#[test]
fn native_inner_solve_gives_the_block_jacobi_answer_in_few_iterations() {
    let sys = schur_system_of::<2>(case("bubble_rise.toml", &["spacing=0.04"]));
    let (diff, its, its_ref) = compare_with_block_jacobi(&sys, schur_solver(1e-10, 1e-8));
    assert!(diff < 1e-8, "solutions differ by {diff:e}");
    assert!(
        its * 20 < its_ref,
        "pressure-Schur {its} iterations, block Jacobi {its_ref}"
    );
}

#[cfg(feature = "petsc")]
#[test]
fn petsc_inner_solve_gives_the_block_jacobi_answer() {
    use mphflow::scene::PetscSettings;
    use mphflow::solver::petsc::{self, SchurKsp};
    use mphflow::solver::schur::SchurSolve;
    let _guard = common::petsc();
    petsc::initialize_for_tests().unwrap();
    let sys = schur_system_of::<2>(case("bubble_rise.toml", &["spacing=0.04"]));
    let inner = SchurKsp::new(&PetscSettings::default()).unwrap();
    assert_eq!(inner.name(), "cg+gamg");
    let solver = NativeCg::with_schur_inner(
        SolverSettings {
            rtol: 1e-10,
            max_iterations: 1000,
        },
        Preconditioner::PressureSchur,
        Box::new(inner),
    );
    let (diff, its, its_ref) = compare_with_block_jacobi(&sys, Box::new(solver));
    assert!(diff < 1e-8, "solutions differ by {diff:e}");
    assert!(
        its * 20 < its_ref,
        "pressure-Schur {its} iterations, block Jacobi {its_ref}"
    );
}

/// `-mphflow_near_null lattice` reaches GAMG: under the same smoother, the inner solve of `S`
/// gives the same answer in fewer iterations (42 against 86 at 0.02: GAMG's coarse spaces
/// hold the lattice's modes), and an unknown value is refused naming the option.
#[cfg(feature = "petsc")]
#[test]
fn the_lattice_near_null_space_reaches_gamg_and_a_bad_value_is_refused() {
    use mphflow::scene::PetscSettings;
    use mphflow::solver::petsc::{self, SchurKsp, NEAR_NULL_OPTION};
    use mphflow::solver::schur::SchurSolve;
    let _guard = common::petsc();
    petsc::initialize_for_tests().unwrap();
    let c = schur_system_of::<2>(case("bubble_rise.toml", &["spacing=0.02"])).coupling;
    let ns = c.schur_rows();
    let t: Vec<f64> = (0..ns)
        .map(|i| ((i * 53) % 97) as f64 / 97.0 - 0.5)
        .collect();
    let solve = |near_null: Option<&str>| {
        match near_null {
            Some(value) => petsc::set_option(NEAR_NULL_OPTION, Some(value)).unwrap(),
            None => petsc::clear_option(NEAR_NULL_OPTION).unwrap(),
        }
        let made = SchurKsp::new(&PetscSettings::default());
        let mut inner = match made {
            Ok(inner) => inner,
            Err(e) => {
                petsc::clear_option(NEAR_NULL_OPTION).unwrap();
                return Err(e.to_string());
            }
        };
        inner.set_near_null_space(&c.lattice_modes, c.lattice_mode_count());
        inner.setup(&c.schur).unwrap();
        let mut y = vec![0.0; ns];
        let its = inner.solve(&c.schur, &t, &mut y).unwrap();
        petsc::clear_option(NEAR_NULL_OPTION).unwrap();
        Ok((y, its))
    };
    // the same smoother both ways (GAMG's own, which the near-null space keeps)
    let chebyshev = [
        ("-schur_mg_levels_ksp_type", "chebyshev"),
        ("-schur_mg_levels_pc_type", "jacobi"),
    ];
    for (name, value) in chebyshev {
        petsc::set_option(name, Some(value)).unwrap();
    }
    let (plain, plain_its) = solve(None).unwrap();
    let (lattice, lattice_its) = solve(Some("lattice")).unwrap();
    assert!(
        rel_diff(&lattice, &plain) < 1e-5,
        "{}",
        rel_diff(&lattice, &plain)
    );
    for (name, _) in chebyshev {
        petsc::clear_option(name).unwrap();
    }
    assert!(
        lattice_its < plain_its,
        "GAMG with the lattice's modes {lattice_its} iterations, without {plain_its}"
    );
    let e = solve(Some("latice")).unwrap_err();
    assert!(
        e.contains("-mphflow_near_null latice") && e.contains("use lattice"),
        "{e}"
    );
}

#[test]
fn a_run_with_pressure_schur_follows_the_block_jacobi_run() {
    // 30 steps of the two-phase bubble: same particles, velocities within the solver tolerance,
    // and the mechanical energy of both runs decreases alike (method.md §7).
    let run = |solver: Box<dyn LinearSolver>| {
        let mut sim = Simulation::<2>::new(
            case("bubble_rise.toml", &["spacing=0.04"]),
            solver,
            SimulationOptions::default(),
        );
        let mut energy = vec![];
        for _ in 0..30 {
            let r = sim.step().unwrap();
            energy.push(r.total_h);
        }
        (sim.particles.u.clone(), energy)
    };
    let (u_ref, e_ref) = run(Box::new(NativeCg::new(
        SolverSettings {
            rtol: 1e-10,
            max_iterations: 50_000,
        },
        Preconditioner::BlockJacobi,
    )));
    let (u, e) = run(schur_solver(1e-10, 1e-8));
    let flat = |u: &[mphflow::Vector<2>]| u.iter().flat_map(|v| [v[0], v[1]]).collect::<Vec<_>>();
    let diff = rel_diff(&flat(&u), &flat(&u_ref));
    assert!(diff < 1e-6, "velocities differ by {diff:e}");
    for (k, (a, b)) in e.iter().zip(&e_ref).enumerate() {
        assert!(
            (a - b).abs() <= 1e-9 * b.abs(),
            "step {k}: H {a} against {b}"
        );
    }
    for (k, w) in e.windows(2).enumerate() {
        assert!(
            w[1] <= w[0] + 1e-9 * w[0].abs(),
            "H grew at step {}: {} → {}",
            k + 1,
            w[0],
            w[1]
        );
    }
}

#[test]
fn petsc_options_for_a_native_inner_solve_are_refused_with_the_fix() {
    let mut s = case("bubble_rise.toml", &["spacing=0.04"]).solver;
    s.preconditioner = Preconditioner::PressureSchur;
    s.schur_inner = mphflow::scene::SchurInnerKind::Native;
    let err = mphflow::solver::solver_for_scene(&s, &["-schur_pc_type".into(), "ml".into()])
        .err()
        .expect("refused");
    let msg = err.to_string();
    assert!(
        msg.contains("-schur_pc_type ml") && msg.contains("schur_inner = \"petsc\""),
        "{msg}"
    );
}

#[test]
fn a_scene_without_bulk_viscosity_has_no_pressure_system_and_still_solves() {
    // λ = 0 everywhere: S is empty and B = M⁻¹; the CG must still reach the block-Jacobi answer.
    let sys = schur_system_of::<2>(case(
        "bubble_rise.toml",
        &[
            "spacing=0.04",
            "phase.0.bulk_viscosity=0.0",
            "phase.1.bulk_viscosity=0.0",
            "wall.0.bulk_viscosity=0.0",
            "phase.0.bulk_modulus=0.0",
            "phase.1.bulk_modulus=0.0",
            "wall.0.bulk_modulus=0.0",
        ],
    ));
    assert_eq!(sys.coupling.schur_rows(), 0);
    let mut solver = schur_solver(1e-10, 1e-8);
    let mut x = vec![0.0; sys.unknowns()];
    let r = solver.solve(&sys, &mut x).unwrap();
    assert!(r.converged && r.relative_residual <= 1e-10, "{r:?}");
}

#[test]
fn c_and_c_transpose_are_adjoint_and_s_is_symmetric() {
    let sys = schur_system_of::<2>(case("bubble_rise.toml", &["spacing=0.04"]));
    let c = &sys.coupling;
    let (n, ns) = (sys.unknowns(), c.schur_rows());
    assert!(
        ns > sys.n_fluid,
        "walls near the fluid carry pressure too ({ns} rows)"
    );
    let w: Vec<f64> = (0..n)
        .map(|i| ((i * 37) % 101) as f64 / 101.0 - 0.5)
        .collect();
    let y: Vec<f64> = (0..ns)
        .map(|i| ((i * 53) % 97) as f64 / 97.0 - 0.5)
        .collect();
    let (mut cy, mut ctw) = (vec![0.0; n], vec![0.0; ns]);
    c.apply_c(&y, &mut cy);
    c.apply_ct(&w, &mut ctw);
    let a: f64 = cy.iter().zip(&w).map(|(p, q)| p * q).sum();
    let b: f64 = ctw.iter().zip(&y).map(|(p, q)| p * q).sum();
    assert!(
        (a - b).abs() <= 1e-12 * a.abs().max(b.abs()),
        "(Cy)·w = {a}, y·(Cᵀw) = {b}"
    );
    assert!(
        c.schur.asymmetry() < 1e-12,
        "S asymmetry {}",
        c.schur.asymmetry()
    );
    // S = Λ⁻¹ + Cᵀ M⁻¹ C, and it stores the pattern of Cᵀ C only: no pair of carriers
    // without a common fluid neighbour (every third pair within 2 R_P), which would be zeros
    let d = sys.dim;
    let m_inv_cy: Vec<f64> = cy
        .iter()
        .enumerate()
        .map(|(r, v)| v / c.inertia[r / d])
        .collect();
    let mut product = vec![0.0; ns];
    c.apply_ct(&m_inv_cy, &mut product);
    let mut sy = vec![0.0; ns];
    c.schur.mul_vec(&y, &mut sy);
    for s in 0..ns {
        let want = product[s] + y[s] / c.lambda[s];
        assert!(
            (sy[s] - want).abs() <= 1e-12 * want.abs().max(1e-300) + 1e-12 * c.schur_diagonal[s],
            "row {s}: (S y) = {} against {want}",
            sy[s]
        );
        let stored_zeros = (c.schur.row_ptr[s]..c.schur.row_ptr[s + 1])
            .filter(|&t| c.schur.col_idx[t] as usize != s && c.schur.values[t] == 0.0)
            .count();
        assert_eq!(stored_zeros, 0, "row {s} of S stores {stored_zeros} zeros");
    }
    // the separately summed diagonal (all the mixed form assembles of S) is S's own
    assert_eq!(c.schur_diagonal.len(), ns);
    for (s, d) in c.schur_diagonal.iter().enumerate() {
        let at = c.schur.row_cols(s).binary_search(&(s as u32)).unwrap();
        let own = c.schur.row_values(s)[at];
        assert!(
            (d - own).abs() <= 1e-13 * own.abs(),
            "row {s}: {d} against {own}"
        );
    }
}

#[test]
fn a_non_positive_inner_tolerance_is_refused_naming_the_key() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases/bubble_rise.toml");
    let err = Scene::load(&path, &["solver.schur_rtol=-1e-6".to_string()]).expect_err("refused");
    let msg = err.to_string();
    assert!(
        msg.contains("solver.schur_rtol") && msg.contains("bubble_rise.toml"),
        "{msg}"
    );
}

/// `zᵀ S z / zᵀ diag(S) z`: near 0 for a field `S` hardly sees, near 1 or more for a rough one.
fn energy_ratio(s: &mphflow::system::BlockCsr, z: &[f64]) -> f64 {
    let mut sz = vec![0.0; z.len()];
    s.mul_vec(z, &mut sz);
    let num: f64 = sz.iter().zip(z).map(|(a, b)| a * b).sum();
    let den: f64 = (0..z.len())
        .map(|r| {
            let at = s.row_cols(r).binary_search(&(r as u32)).unwrap();
            s.row_values(r)[at] * z[r] * z[r]
        })
        .sum();
    num / den
}

#[test]
fn the_lattice_modes_are_orthonormal_and_nearly_null_for_s() {
    for (scene, dim) in [
        (case("bubble_rise.toml", &["spacing=0.04"]), 2),
        (case("bubble_rise_3d.toml", &["spacing=0.1"]), 3),
    ] {
        let c = if dim == 2 {
            schur_system_of::<2>(scene).coupling
        } else {
            schur_system_of::<3>(scene).coupling
        };
        let (ns, count) = (c.schur_rows(), c.lattice_mode_count());
        assert_eq!(
            count,
            1 << dim,
            "{dim}D: the constant and every alternating pattern"
        );
        assert!(c.lattice_modes.iter().all(|&z| z == 1.0 || z == -1.0));
        let mut orthonormal = c.lattice_modes.clone();
        let kept = mphflow::system::pressure_coupling::orthonormalise(&mut orthonormal, ns);
        assert_eq!(kept, count, "{dim}D: the patterns are independent");
        let modes: Vec<&[f64]> = orthonormal.chunks_exact(ns).collect();
        for (a, u) in modes.iter().enumerate() {
            for (b, v) in modes.iter().enumerate() {
                let dot: f64 = u.iter().zip(*v).map(|(x, y)| x * y).sum();
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((dot - want).abs() < 1e-12, "{dim}D: modes {a}·{b} = {dot}");
            }
        }
        let rough: Vec<f64> = (0..ns)
            .map(|r| if (r * 7919) % 13 < 6 { 1.0 } else { -1.0 })
            .collect();
        // S sees every alternating pattern as little as the constant (in 2D 3.4e-2 each, a
        // rough field 1.45; in the small 3D tank the walls lift all of them to about 0.2,
        // against 0.58), which is what makes them GAMG's near-null space
        let rough_ratio = energy_ratio(&c.schur, &rough);
        let constant = energy_ratio(&c.schur, modes[0]);
        for (m, z) in modes.iter().enumerate() {
            let ratio = energy_ratio(&c.schur, z);
            assert!(
                ratio < 1.2 * constant && ratio < 0.5 * rough_ratio,
                "{dim}D mode {m}: zᵀSz/zᵀdiag(S)z = {ratio:.3e}, the constant's {constant:.3e}, a rough field's {rough_ratio:.3e}"
            );
            if dim == 2 {
                assert!(ratio < 0.05, "2D mode {m}: {ratio:.3e}");
            }
        }
    }
}

#[test]
fn orthonormalise_drops_a_dependent_vector() {
    use mphflow::system::pressure_coupling::orthonormalise;
    let mut v = vec![1.0, 1.0, 0.0, 2.0, 2.0, 0.0, 1.0, 0.0, 1.0];
    assert_eq!(
        orthonormalise(&mut v, 3),
        2,
        "the second is twice the first"
    );
    let (h, r) = (0.5f64.sqrt(), 1.5f64.sqrt());
    let want = [h, h, 0.0, 0.5 / r, -0.5 / r, 1.0 / r];
    for (got, want) in v[..6].iter().zip(want) {
        assert!((got - want).abs() < 1e-12, "{v:?}");
    }
}
