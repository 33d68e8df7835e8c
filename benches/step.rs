//! Criterion benchmarks of every stage of one step, on two fixed scenes at two sizes each:
//! `bubble_rise` (two phases, surface tension, gravity, walls) and the E3 tank
//! `validation/hydrostatic` (one phase, gravity, walls; its domain fits both spacings), each at a coarse and a twice-finer spacing. Stages: neighbour search,
//! densities (ε, and n^a, G), each explicit effect (surface tension, gravity), assembly of the
//! velocity system, each linear solver (native CG, and PETSc GMRES + BoomerAMG and CG + Jacobi
//! with the `petsc` feature), the energy flows, and the whole step. A 3D group,
//! `bubble_rise_3d_*/outside_solve`, times what a step spends outside the linear solve
//! (`docs/studies/default_strategy/outside_solve_3d.sh` runs it against an older commit).
//!
//! The machines are shared: compare stages and sizes against each other within one run
//! (`cargo bench --bench step`, or `-- hydrostatic` for one group), not against old runs.

use criterion::{criterion_group, criterion_main, BenchmarkGroup, Criterion};
use mphflow::effects::{Gravity, SurfaceTension};
use mphflow::particles::densities;
use mphflow::scene::Scene;
use mphflow::solver::{LinearSolver, NativeCg, Preconditioner, SolverSettings};
use mphflow::step::{Simulation, SimulationOptions};
use mphflow::system::{assemble_velocity_system, step_energy_flows, SystemTerms};
use mphflow::Vector;
use std::path::Path;

/// The solver settings of every solve here: rtol 1e-6, as in the shipped scenes' defaults.
fn settings() -> SolverSettings {
    SolverSettings {
        rtol: 1e-6,
        max_iterations: 20_000,
    }
}

/// `case` at `spacing`, advanced 5 steps so that the state is not the perfect lattice.
/// The pressure-Schur CG (its inner solve PETSc's when built with it).
fn pressure_schur() -> Box<dyn LinearSolver> {
    let mut solver = mphflow::scene::Solver {
        backend: mphflow::solver::Backend::Native,
        rtol: settings().rtol,
        max_iterations: settings().max_iterations,
        preconditioner: Preconditioner::PressureSchur,
        ..Default::default()
    };
    if !cfg!(feature = "petsc") {
        solver.schur_inner = mphflow::scene::SchurInnerKind::Native;
    }
    mphflow::solver::solver_for_scene(&solver, &[]).unwrap()
}

fn scene_at(case: &str, spacing: f64) -> Simulation<2> {
    scene_with(
        case,
        spacing,
        Box::new(NativeCg::new(settings(), Preconditioner::BlockJacobi)),
    )
}

fn scene_with(case: &str, spacing: f64, solver: Box<dyn LinearSolver>) -> Simulation<2> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("cases")
        .join(case);
    let scene = Scene::load(
        &path,
        &[
            format!("spacing={spacing}"),
            "solver.backend=\"native\"".into(),
        ],
    )
    .unwrap();
    let mut sim = Simulation::<2>::new(scene, solver, SimulationOptions::default());
    for _ in 0..5 {
        sim.step().unwrap();
    }
    sim
}

fn bench_scene(
    g: &mut BenchmarkGroup<'_, criterion::measurement::WallTime>,
    sim: &mut Simulation<2>,
    schur_sim: &Simulation<2>,
) {
    let (geom, x, r) = (sim.geometry, sim.particles.x.clone(), sim.kernels.r_max);
    g.bench_function("neighbour_search", |b| {
        b.iter(|| sim.neighbors.build(&geom, &x, r))
    });
    let mut strain = Vec::new();
    g.bench_function("densities_strain", |b| {
        b.iter(|| densities::volumetric_strain(&sim.kernels, &sim.neighbors, &mut strain))
    });
    let p = &sim.particles;
    let nf = p.n_fluid;
    if sim.effects.surface_tension {
        let (mut n_a, mut grad) = (Vec::new(), Vec::new());
        g.bench_function("densities_surface", |b| {
            b.iter(|| {
                densities::surface_densities(
                    &sim.kernels,
                    &sim.neighbors,
                    &p.type_id,
                    &sim.materials,
                    &mut n_a,
                    &mut grad,
                )
            })
        });
        let mut st = SurfaceTension::default();
        let mut f = vec![Vector::<2>::zeros(); nf];
        g.bench_function("surface_tension", |b| {
            b.iter(|| {
                st.update_attractive_pressure(&sim.kernels, &sim.materials, &p.type_id, &sim.n_a);
                st.add_forces(
                    &sim.kernels,
                    &sim.neighbors,
                    &sim.materials,
                    &p.type_id,
                    &sim.grad,
                    &mut f,
                )
            })
        });
    }
    if let Some(gv) = &sim.scene.gravity {
        let gravity = Gravity {
            g: Vector::<2>::new(gv[0], gv[1]),
        };
        let mut f = vec![Vector::<2>::zeros(); nf];
        g.bench_function("gravity", |b| {
            b.iter(|| gravity.add_forces(sim.masses(), &mut f))
        });
    }
    let u_star: Vec<_> = p.u[..nf].to_vec();
    let terms = SystemTerms {
        viscosity: true,
        walls: !sim.scene.walls.is_empty(),
    };
    let dt = sim.scene.dt;
    g.bench_function("assembly", |b| {
        b.iter(|| {
            assemble_velocity_system(
                &sim.kernels,
                &sim.neighbors,
                p,
                &sim.materials,
                &sim.strain,
                &u_star,
                dt,
                terms,
            )
        })
    });
    let sys = sim.system.clone();
    let mut solution = vec![0.0; sys.unknowns()];
    g.bench_function("solve_native_cg", |b| {
        let mut cg = NativeCg::new(settings(), Preconditioner::BlockJacobi);
        b.iter(|| {
            let mut x = vec![0.0; sys.unknowns()];
            cg.solve(&sys, &mut x).unwrap();
            solution = x;
        })
    });
    // the same step's system with the pressure coupling assembled
    let schur_sys = schur_sim.system.clone();
    g.bench_function("solve_pressure_schur", |b| {
        let mut cg = pressure_schur();
        b.iter(|| {
            let mut x = vec![0.0; schur_sys.unknowns()];
            cg.solve(&schur_sys, &mut x).unwrap()
        })
    });
    #[cfg(feature = "petsc")]
    for (name, options) in [
        ("solve_petsc_gmres_hypre", ""),
        ("solve_petsc_cg_jacobi", "-ksp_type cg -pc_type jacobi"),
    ] {
        use mphflow::scene::PetscSettings;
        use mphflow::solver::PetscKsp;
        mphflow::solver::petsc::initialize_for_tests().unwrap();
        let petsc = PetscSettings {
            options: options.into(),
            ..PetscSettings::default()
        };
        let mut ksp = PetscKsp::new(&settings(), &petsc).unwrap();
        g.bench_function(name, |b| {
            b.iter(|| {
                let mut x = vec![0.0; sys.unknowns()];
                ksp.solve(&sys, &mut x).unwrap()
            })
        });
    }
    let mut scratch = Vec::new();
    g.bench_function("energy_flows", |b| {
        b.iter(|| {
            step_energy_flows(
                &sim.kernels,
                &sim.neighbors,
                p,
                &sim.materials,
                sim.masses(),
                &sys,
                &solution,
                dt,
                false,
                &mut scratch,
            )
        })
    });
    g.bench_function("whole_step", |b| b.iter(|| sim.step().unwrap()));
}

fn stages(c: &mut Criterion) {
    for (case, spacings) in [
        ("bubble_rise.toml", [0.04, 0.02]),
        ("validation/hydrostatic.toml", [0.05, 0.025]),
    ] {
        for spacing in spacings {
            #[cfg(feature = "petsc")]
            mphflow::solver::petsc::initialize_for_tests().unwrap();
            let mut sim = scene_at(case, spacing);
            let schur_sim = scene_with(case, spacing, pressure_schur());
            let name = format!(
                "{}_{spacing}_{}particles",
                case.trim_start_matches("validation/")
                    .trim_end_matches(".toml"),
                sim.particles.len()
            );
            let mut g = c.benchmark_group(name);
            g.sample_size(10);
            bench_scene(&mut g, &mut sim, &schur_sim);
            g.finish();
        }
    }
}

/// Issue 15's 3D figure: the seconds of a whole `bubble_rise_3d` step spent outside the linear
/// solve (neighbours, densities, effects, assembly, energy flows), under the pressure-Schur CG.
/// Each measured step is a real step; the solve's own time, read from the step's stage times,
/// is left out. Uses only APIs that older commits have too, so that this file can be dropped into
/// an old checkout and run against it (`cargo bench --bench step -- outside_solve`).
fn outside_solve_3d(c: &mut Criterion) {
    #[cfg(feature = "petsc")]
    mphflow::solver::petsc::initialize_for_tests().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases/bubble_rise_3d.toml");
    let scene = Scene::load(&path, &["solver.backend=\"native\"".into()]).unwrap();
    let mut sim = Simulation::<3>::new(scene, pressure_schur(), SimulationOptions::default());
    sim.step().unwrap();
    let mut g = c.benchmark_group(format!("bubble_rise_3d_{}particles", sim.particles.len()));
    g.sample_size(10);
    g.warm_up_time(std::time::Duration::from_millis(1));
    g.bench_function("outside_solve", |b| {
        b.iter_custom(|iters| {
            let mut outside = 0.0;
            for _ in 0..iters {
                let record = sim.step().unwrap();
                outside += record
                    .stage_seconds
                    .iter()
                    .filter(|(stage, _)| *stage != "solve")
                    .map(|(_, s)| s)
                    .sum::<f64>();
            }
            std::time::Duration::from_secs_f64(outside)
        })
    });
    g.finish();
}

criterion_group!(benches, stages, outside_solve_3d);
criterion_main!(benches);
