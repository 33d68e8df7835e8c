//! PETSc against the native CG on velocity systems assembled from real scenes: 2D and 3D,
//! single-phase and the two-phase `bubble_rise` (density ratio 1000), fixed and moving walls.
//!
//! The mixed formulation (`[solver] formulation = "mixed"`, PCFIELDSPLIT over `u` and `p`) against
//! the velocity form on the same systems and over 50 steps.
//!
//! PETSc is initialised once per test process and every test holds one lock (petsc-notes.md §6).
#![cfg(feature = "petsc")]

use mphflow::scene::{PetscSettings, Scene};
use mphflow::solver::petsc::{self, MixedKsp, PetscKsp};
use mphflow::solver::{LinearSolver, NativeCg, Preconditioner, SolverSettings};
use mphflow::step::{Simulation, SimulationOptions};
use mphflow::system::{MixedSystem, VelocitySystem};

mod common;
use common::{case, petsc, rel_diff, system_of};

fn native(rtol: f64) -> Box<dyn LinearSolver> {
    Box::new(NativeCg::new(
        SolverSettings {
            rtol,
            max_iterations: 50_000,
        },
        Preconditioner::BlockJacobi,
    ))
}

fn petsc_solver(rtol: f64, options: &str) -> PetscKsp {
    PetscKsp::new(
        &SolverSettings {
            rtol,
            max_iterations: 50_000,
        },
        &PetscSettings {
            options: options.into(),
            pc_lag: None,
        },
    )
    .unwrap()
}

/// A 3D two-phase box (density ratio 1000) whose walls move.
const THREE_D_MOVING_WALLS: &str = r#"
dim = 3
spacing = 0.1
dt = 1e-3
end_time = 1.0
gravity = [0.0, 0.0, -9.8]
[domain]
min = [-0.4, -0.4, -0.4]
max = [1.2, 1.2, 1.2]
[[phase]]
name = "heavy"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
surface_tension = 0.5
[[phase]]
name = "light"
density = 1.0
shear_viscosity = 0.01
bulk_modulus = 1.0e3
bulk_viscosity = 10.0
[[wall]]
name = "box"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
velocity = [0.0, 0.1, 0.0]
geometry = { shape = "tank", min = [0.0, 0.0, 0.0], max = [0.8, 0.8, 0.8] }
[[region]]
phase = "heavy"
geometry = { shape = "box", min = [0.0, 0.0, 0.0], max = [0.8, 0.8, 0.8] }
[[region]]
phase = "light"
geometry = { shape = "sphere", center = [0.4, 0.4, 0.4], radius = 0.25 }
[interaction.heavy]
light = 0.0
"#;

/// Solves `sys` with PETSc at rtol 1e-10 under `options` (set in the global database for this
/// solver only); returns the relative 2-norm difference from `reference`.
fn petsc_difference(label: &str, sys: &VelocitySystem, reference: &[f64], options: &str) -> f64 {
    let set: Vec<(&str, &str)> = options
        .split_whitespace()
        .collect::<Vec<_>>()
        .chunks(2)
        .map(|c| (c[0], c[1]))
        .collect();
    for (k, v) in &set {
        petsc::set_option(k, Some(v)).unwrap();
    }
    let ksp = petsc_solver(1e-10, "");
    for (k, _) in &set {
        petsc::clear_option(k).unwrap();
    }
    let mut ksp = ksp;
    let mut x = vec![0.0; sys.unknowns()];
    let rep = ksp.solve(sys, &mut x).unwrap();
    assert!(
        rep.converged && rep.reason == "CONVERGED_RTOL",
        "{label} [{options}]: {rep:?}"
    );
    assert!(
        rep.relative_residual <= 1.5e-10,
        "{label} [{options}]: true relative residual {:e}",
        rep.relative_residual
    );
    if options.is_empty() {
        assert_eq!(
            (rep.method.as_str(), rep.preconditioner.as_str()),
            ("gmres", "hypre")
        );
    }
    let d = rel_diff(&x, reference);
    eprintln!(
        "{label} [{options}]: {} its, true relres {:.3e}, difference {d:.3e}",
        rep.iterations, rep.relative_residual
    );
    d
}

/// PETSc `cg + jacobi` and the default `gmres + hypre` at rtol 1e-10 against the native CG.
fn compare(label: &str, sys: &VelocitySystem) {
    let mut reference = vec![0.0; sys.unknowns()];
    let r = native(1e-13).solve(sys, &mut reference).unwrap();
    assert!(
        r.converged,
        "{label}: native reference did not converge: {r:?}"
    );
    let d = petsc_difference(label, sys, &reference, "-ksp_type cg -pc_type jacobi");
    assert!(
        d < 1e-8,
        "{label} [cg+jacobi]: PETSc and native differ by {d:e}"
    );
    let d = petsc_difference(label, sys, &reference, "");
    assert!(
        d < 1e-8,
        "{label} [gmres+hypre]: PETSc and native differ by {d:e}"
    );
}

#[test]
fn bubble_rise_two_phase_system_agrees() {
    let _g = petsc();
    // Unscaled, GMRES's residual of 1e-10 leaves an error of 2.5e-8 here (gas rows ~1000 times
    // weaker); with the default diagonal scaling it is 7.6e-9 (measured), see solver::petsc.
    compare(
        "bubble_rise 2D two-phase",
        &system_of::<2>(case("bubble_rise.toml", &["spacing=0.04"]), native(1e-8)),
    );
}

#[test]
fn single_phase_2d_fixed_and_moving_walls_agree() {
    let _g = petsc();
    let single = ["spacing=0.04", "phase=[{name=\"liquid\", density=1000.0, shear_viscosity=1e-3, bulk_modulus=1e9, bulk_viscosity=1e6}]", "region=[{phase=\"liquid\", geometry={shape=\"box\", min=[0.0,0.0], max=[1.0,1.2]}}]", "interaction={}"];
    compare(
        "2D single-phase, fixed walls",
        &system_of::<2>(case("bubble_rise.toml", &single), native(1e-8)),
    );
    let mut moving = single.to_vec();
    let wall = "wall=[{name=\"tank\", density=1000.0, shear_viscosity=1e-3, bulk_modulus=1e9, bulk_viscosity=1e6, velocity=[0.2, 0.0], geometry={shape=\"tank\", min=[0.0,0.0], max=[1.0,2.0]}}]";
    moving.push(wall);
    moving.push("gravity=[0.0, 0.0]");
    compare(
        "2D single-phase, moving walls",
        &system_of::<2>(case("bubble_rise.toml", &moving), native(1e-8)),
    );
}

#[test]
fn three_d_two_phase_moving_walls_system_agrees() {
    let _g = petsc();
    let scene = Scene::from_toml_str(THREE_D_MOVING_WALLS, "3d", &[]).unwrap();
    compare(
        "3D two-phase, moving walls",
        &system_of::<3>(scene, native(1e-8)),
    );
}

/// The particles of two runs of one scene lie within 1e-6 spacings of each other.
fn assert_same_positions(label: &str, a: &Simulation<2>, b: &Simulation<2>, l: f64) {
    let worst = a
        .particles
        .x
        .iter()
        .zip(&b.particles.x)
        .map(|(p, q)| (p - q).norm())
        .fold(0.0, f64::max);
    eprintln!(
        "{label}: largest position difference {:.3e} spacings",
        worst / l
    );
    assert!(
        worst < 1e-6 * l,
        "{label}: positions differ by {worst:e} m = {:e} spacings",
        worst / l
    );
}

/// 50 steps of `bubble_rise` (spacing 0.04) with PETSc's default GMRES + BoomerAMG and with the
/// native CG, both at rtol 1e-10: particle positions agree to 1e-6 of the spacing.
#[test]
fn fifty_steps_of_bubble_rise_agree_with_native() {
    let _g = petsc();
    let scene = case("bubble_rise.toml", &["spacing=0.04", "solver.rtol=1e-10"]);
    let l = scene.spacing;
    let mut a = Simulation::<2>::new(scene.clone(), native(1e-10), SimulationOptions::default());
    let mut b = Simulation::<2>::new(
        scene,
        Box::new(petsc_solver(1e-10, "")),
        SimulationOptions::default(),
    );
    for _ in 0..50 {
        a.step().unwrap();
        let r = b.step().unwrap();
        assert_eq!(r.solve.method, "gmres");
    }
    assert_same_positions("50 steps", &a, &b, l);
    assert!(a.max_speed() > 0.0);
}

/// The velocity and mixed systems of the third step of a scene stepped in the mixed form.
fn mixed_pair<const D: usize>(scene: Scene) -> (VelocitySystem, MixedSystem) {
    let mut sim = Simulation::<D>::new(
        scene,
        Box::new(mixed_solver(1e-10)),
        SimulationOptions::default(),
    );
    for _ in 0..3 {
        let r = sim.step().unwrap();
        assert_eq!(
            (r.solve.method.as_str(), r.solve.preconditioner.as_str()),
            ("fgmres", "fieldsplit")
        );
    }
    assert!(
        sim.system.implicit_coupling,
        "the mixed form assembles no C Λ Cᵀ"
    );
    (sim.system.explicit(), sim.mixed.clone())
}

fn mixed_solver(rtol: f64) -> MixedKsp {
    lagged_mixed_solver(rtol, None)
}

fn lagged_mixed_solver(rtol: f64, pc_lag: Option<usize>) -> MixedKsp {
    MixedKsp::new(
        &SolverSettings {
            rtol,
            max_iterations: 50_000,
        },
        &PetscSettings {
            options: String::new(),
            pc_lag,
        },
    )
    .unwrap()
}

/// `pc_lag = 3` on the mixed system, with an exact LU preconditioner so that a fresh one
/// converges in one iteration and a kept (stale) one needs more: steps 1 and 4 build, 2, 3, 5
/// and 6 reuse, and the positions still follow the velocity form (native CG) to 1e-6 spacing,
/// as do those of the default fieldsplit under the same lag.
#[test]
fn mixed_pc_lag_keeps_the_preconditioner_and_the_answer() {
    let _g = petsc();
    let scene = case("bubble_rise.toml", &["spacing=0.04", "solver.rtol=1e-10"]);
    let l = scene.spacing;
    let mut reference =
        Simulation::<2>::new(scene.clone(), native(1e-10), SimulationOptions::default());
    for _ in 0..6 {
        reference.step().unwrap();
    }
    // the shell operator, and an AIJ copy as the operator (`-mat_type`)
    for extra in [None, Some(("-mat_type", "aij"))] {
        petsc::set_option("-pc_type", Some("lu")).unwrap();
        if let Some((name, value)) = extra {
            petsc::set_option(name, Some(value)).unwrap();
        }
        let mut lu = Simulation::<2>::new(
            scene.clone(),
            Box::new(lagged_mixed_solver(1e-10, Some(3))),
            SimulationOptions::default(),
        );
        let mut lu_iterations = vec![];
        for _ in 0..6 {
            let r = lu.step().unwrap();
            assert!(r.solve.converged, "{extra:?}: {:?}", r.solve);
            lu_iterations.push(r.solve.iterations);
        }
        petsc::clear_option("-pc_type").unwrap();
        if let Some((name, _)) = extra {
            petsc::clear_option(name).unwrap();
        }
        let fresh: Vec<bool> = lu_iterations.iter().map(|&n| n == 1).collect();
        assert_eq!(
            fresh,
            [true, false, false, true, false, false],
            "{extra:?}: iterations per step {lu_iterations:?}"
        );
        assert_same_positions("mixed, LU lagged 3", &reference, &lu, l);
    }
    let mut fieldsplit = Simulation::<2>::new(
        scene,
        Box::new(lagged_mixed_solver(1e-10, Some(3))),
        SimulationOptions::default(),
    );
    for _ in 0..6 {
        let r = fieldsplit.step().unwrap();
        assert!(
            r.solve.converged && r.solve.inner_iterations > 0,
            "{:?}",
            r.solve
        );
    }
    assert_same_positions("mixed default, lagged 3", &reference, &fieldsplit, l);
}

/// A kept (lagged) fieldsplit is not reused for a system whose fields have other sizes: two
/// scenes' mixed systems alternate through one solver with `pc_lag = 10`, and every solve
/// converges to the answer of a fresh solver.
#[test]
fn mixed_pc_lag_rebuilds_when_the_fields_change_size() {
    let _g = petsc();
    let systems = [
        mixed_pair::<2>(case("bubble_rise.toml", &["spacing=0.04"])).1,
        mixed_pair::<2>(case("bubble_rise.toml", &["spacing=0.05"])).1,
    ];
    assert_ne!(systems[0].n_q, systems[1].n_q);
    let solve = |ksp: &mut MixedKsp, sys: &MixedSystem| {
        let mut y = vec![];
        sys.scaled_guess(&vec![0.0; sys.n_u], &mut y);
        let rep = ksp.solve_mixed(sys, &mut y).unwrap();
        assert!(rep.converged, "{rep:?}");
        let mut u = vec![0.0; sys.n_u];
        sys.velocities(&y, &mut u);
        u
    };
    let mut lagged = lagged_mixed_solver(1e-10, Some(10));
    for k in [0, 1, 0, 1] {
        let u = solve(&mut lagged, &systems[k]);
        let fresh = solve(&mut mixed_solver(1e-10), &systems[k]);
        let d = rel_diff(&u, &fresh);
        assert!(d <= 1e-8, "system {k}: lagged and fresh differ by {d:e}");
    }
}

/// The mixed solve at rtol 1e-10 under each fieldsplit variant against the velocity form: the
/// velocities agree to 1e-8 (issue 15). The reference is the native CG at rtol 1e-13, as in
/// `compare`: at 1e-10 on the unscaled residual its own gas velocities are off by about
/// 1000 × 1e-10 at density ratio 1000 (measured here in 3D: 1.2e-8 from the mixed solve, which
/// agrees with the 1e-13 reference to 1.4e-9; the mixed residual is scaled row by row).
/// The `user` variant runs on a system stepped with that option set: only then does the step
/// assemble `S` (and neighbour lists to 2 R_P).
fn compare_mixed<const D: usize>(label: &str, scene: Scene) {
    compare_mixed_variants(
        label,
        mixed_pair::<D>(scene.clone()),
        &[
            "",
            "-fieldsplit_p_pc_type gamg",
            "-pc_fieldsplit_schur_fact_type lower -fieldsplit_u_pc_type sor",
            // the operator's own blocks: the AIJ operator instead of mphflow's shell
            "-pc_fieldsplit_off_diag_use_amat true",
        ],
    );
    petsc::set_option("-pc_fieldsplit_schur_precondition", Some("user")).unwrap();
    let pair = mixed_pair::<D>(scene);
    petsc::clear_option("-pc_fieldsplit_schur_precondition").unwrap();
    assert_eq!(
        pair.1.schur.block_rows(),
        pair.1.n_q,
        "{label}: S assembled"
    );
    compare_mixed_variants(label, pair, &["-pc_fieldsplit_schur_precondition user"]);
}

fn compare_mixed_variants(
    label: &str,
    (sys, mixed): (VelocitySystem, MixedSystem),
    variants: &[&str],
) {
    let mut reference = vec![0.0; sys.unknowns()];
    let rep = native(1e-13).solve(&sys, &mut reference).unwrap();
    assert!(rep.converged, "{label}: native {rep:?}");
    for &options in variants {
        let words: Vec<&str> = options.split_whitespace().collect();
        for c in words.chunks(2) {
            petsc::set_option(c[0], Some(c[1])).unwrap();
        }
        let mut ksp = mixed_solver(1e-10);
        let mut y = vec![];
        mixed.scaled_guess(&vec![0.0; mixed.n_u], &mut y);
        let rep = ksp.solve_mixed(&mixed, &mut y).unwrap();
        drop(ksp);
        for c in words.chunks(2) {
            petsc::clear_option(c[0]).unwrap();
        }
        assert!(rep.converged, "{label} [{options}]: {rep:?}");
        assert!(
            rep.relative_residual <= 1.5e-10,
            "{label} [{options}]: {rep:?}"
        );
        let mut u = vec![0.0; mixed.n_u];
        mixed.velocities(&y, &mut u);
        let d = rel_diff(&u, &reference);
        eprintln!(
            "{label} mixed [{options}]: {} its, difference {d:.3e}",
            rep.iterations
        );
        assert!(
            d <= 1e-8,
            "{label} mixed [{options}]: velocities differ by {d:e}"
        );
    }
}

#[test]
fn mixed_form_agrees_with_velocity_form_2d() {
    let _g = petsc();
    compare_mixed::<2>(
        "bubble_rise 2D, density ratio 1000",
        case("bubble_rise.toml", &["spacing=0.04"]),
    );
    let single = ["spacing=0.04", "phase=[{name=\"liquid\", density=1000.0, shear_viscosity=1e-3, bulk_modulus=1e9, bulk_viscosity=1e6}]", "region=[{phase=\"liquid\", geometry={shape=\"box\", min=[0.0,0.0], max=[1.0,1.2]}}]", "interaction={}", "wall=[{name=\"tank\", density=1000.0, shear_viscosity=1e-3, bulk_modulus=1e9, bulk_viscosity=1e6, velocity=[0.2, 0.0], geometry={shape=\"tank\", min=[0.0,0.0], max=[1.0,2.0]}}]"];
    compare_mixed::<2>(
        "2D density ratio 1, moving walls",
        case("bubble_rise.toml", &single),
    );
    let mut isotropic = single.to_vec();
    isotropic.push("kernel.divergence=\"isotropic\"");
    compare_mixed::<2>(
        "2D density ratio 1, moving walls, isotropic divergence",
        case("bubble_rise.toml", &isotropic),
    );
}

#[test]
fn mixed_form_agrees_with_velocity_form_3d_moving_walls() {
    let _g = petsc();
    let scene = Scene::from_toml_str(THREE_D_MOVING_WALLS, "3d", &[]).unwrap();
    compare_mixed::<3>("3D density ratio 1000, moving walls", scene);
}

/// 50 steps of `bubble_rise` (spacing 0.04) in the mixed form and in the velocity form (native
/// CG), both at rtol 1e-10: positions agree to 1e-6 of the spacing, the pressure field and the
/// energy budget agree, and the mixed run's H never rises.
#[test]
fn fifty_steps_of_bubble_rise_in_mixed_form_agree_with_velocity_form() {
    let _g = petsc();
    let scene = case("bubble_rise.toml", &["spacing=0.04", "solver.rtol=1e-10"]);
    let l = scene.spacing;
    let mut a = Simulation::<2>::new(scene.clone(), native(1e-10), SimulationOptions::default());
    let mut b = Simulation::<2>::new(
        scene,
        Box::new(mixed_solver(1e-10)),
        SimulationOptions::default(),
    );
    let mut h_last = f64::INFINITY;
    for _ in 0..50 {
        a.step().unwrap();
        let r = b.step().unwrap();
        assert_eq!(r.solve.preconditioner, "fieldsplit");
        assert!(
            r.total_h <= h_last * (1.0 + 1e-12),
            "H rose from {h_last} to {}",
            r.total_h
        );
        h_last = r.total_h;
    }
    assert_same_positions("mixed, 50 steps", &a, &b, l);
    let (pa, pb) = (a.pressure(), b.pressure());
    let dp = rel_diff(&pb, &pa);
    let (fa, fb) = (a.energy_flows, b.energy_flows);
    let budget = |f: &mphflow::system::EnergyFlows| [f.viscous, f.bulk, f.damping, f.wall_work];
    eprintln!(
        "pressure difference {dp:.3e}; flows {:?} against {:?}",
        budget(&fb),
        budget(&fa)
    );
    assert!(dp < 1e-6, "pressure fields differ by {dp:e}");
    for (x, y) in budget(&fb).iter().zip(budget(&fa)) {
        assert!(
            (x - y).abs() <= 1e-6 * y.abs().max(1e-12),
            "energy budget {x} against {y}"
        );
    }
    assert!(a.max_speed() > 0.0);
}

/// The default Schur fieldsplit asks the step for mphflow's `S` (its `user` Schur
/// preconditioner); a fieldsplit that is not Schur's, or `selfp`, does not, so the step
/// assembles no `S` and keeps its shorter neighbour lists. The defaults leave with the solver.
#[test]
fn only_a_schur_fieldsplit_on_user_asks_for_s() {
    let _g = petsc();
    let solver = mixed_solver(1e-6);
    assert!(solver.needs_schur_matrix(), "the default uses mphflow's S");
    // each option set over its default and then back to it (the solver clears the defaults)
    for (name, value, default, wanted) in [
        ("-pc_fieldsplit_type", "additive", "schur", false),
        ("-pc_fieldsplit_schur_precondition", "selfp", "user", false),
        ("-pc_fieldsplit_type", "SCHUR", "schur", true),
    ] {
        petsc::set_option(name, Some(value)).unwrap();
        let wants = solver.needs_schur_matrix();
        petsc::set_option(name, Some(default)).unwrap();
        assert_eq!(wants, wanted, "{name} {value}");
    }
    assert!(solver.needs_schur_matrix(), "the defaults are back");
    drop(solver);
    assert!(
        !MixedKsp::wants_schur_matrix(),
        "the default options leave with the solver"
    );
}
