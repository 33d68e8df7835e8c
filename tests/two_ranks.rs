//! The distributed layer across real MPI ranks (issue 17): `mpirun -n 2` runs [`rank_body`] of
//! this test binary as two processes, over the MPI that PETSc runs on. On `bubble_rise` (2D)
//! and `bubble_rise_3d`, each rank:
//!
//! 1. builds the scene's particles, keeps a deliberately wrong share (every other particle)
//!    and migrates: it must own exactly what the decomposition gives it, every field intact,
//!    and its ghosts must be exactly `Decomposition::ghosts`;
//! 2. runs the density stage on its own particles and exchanges the ghosts' values: ε, nᵃ
//!    and G equal the serial ones;
//! 3. numbers its velocity rows: a bijection over the ranks, ghosts carrying their owner's;
//! 4. assembles the velocity system on its particles: its owned rows are the serial rows, and
//!    PETSc solves them as one MPIAIJ matrix to the native CG's serial answer;
//! 5. moves its particles and migrates under a new cut (a rebalance): step 1 holds again.
//!
//! The counts summed over ranks equal the scene's at every stage.
//!
//! Then whole time steps (`Simulation::distributed`, [`check_distributed_steps`]): 20 steps
//! of `bubble_rise` and of `bubble_rise_3d` on both ranks against one process, with the native
//! CG over ranks, with PETSc's KSP on the MPIAIJ velocity matrix, and with the default PETSc
//! strategy on the distributed mixed matrix (fields `u` and `p`).
#![cfg(feature = "petsc")]

use mphflow::parallel::assemble::local_velocity_system;
use mphflow::parallel::cg::block_jacobi_cg;
use mphflow::parallel::comm::{self, Communicator};
use mphflow::parallel::exchange::LocalParticles;
use mphflow::parallel::mpi::MpiWorld;
use mphflow::parallel::partition::{CellBisection, Decomposition, Partitioner};
use mphflow::parallel::step::{RankShare, RankSolver};
use mphflow::particles::densities;
use mphflow::particles::kernel::Kernels;
use mphflow::particles::neighbours::{BoxGeometry, NeighborLists};
use mphflow::particles::{MaterialTable, Particles};
use mphflow::scene::fill::fill;
use mphflow::scene::Scene;
use mphflow::solver::config::{Backend, Formulation, PetscSettings, Preconditioner};
use mphflow::solver::native_cg::NativeCg;
use mphflow::solver::petsc::PetscKsp;
use mphflow::solver::{LinearSolver, SolverSettings};
use mphflow::step::{box_geometry, material_table, scene_kernels};
use mphflow::step::{Simulation, SimulationOptions};
use mphflow::system::{assemble_velocity_system, SystemTerms};
use std::path::Path;
use std::process::Command;

const RANKS: usize = 2;

#[test]
fn two_ranks_split_the_scene_and_solve_it_as_one_rank_does() {
    let out = Command::new("mpirun")
        .args(["--allow-run-as-root", "--oversubscribe", "-n"])
        .arg(RANKS.to_string())
        .arg(std::env::current_exe().unwrap())
        .args(["--exact", "rank_body", "--include-ignored", "--nocapture"])
        .args(["--test-threads", "1"])
        .output()
        .expect("mpirun (openmpi-bin, installed with petsc-dev by scripts/setup) must be on PATH");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "mpirun failed:\n{text}");
    for r in 0..RANKS {
        let line = format!("rank {r} of {RANKS}: all checks passed");
        assert!(text.contains(&line), "no `{line}` in:\n{text}");
    }
}

/// What every check of one scene shares.
struct Case<'a, const D: usize> {
    scene: &'a Scene,
    kernels: Kernels,
    materials: MaterialTable,
    geometry: BoxGeometry<D>,
}

/// Checks that `local` holds exactly the particles `d` gives `rank` (owned) and its halo
/// (ghosts), each equal to `all`'s.
fn check_share<const D: usize>(
    local: &LocalParticles<D>,
    all: &Particles<D>,
    d: &Decomposition<D>,
    rank: usize,
    reach: f64,
) {
    let p = &local.particles;
    let owned: Vec<u64> = (0..all.len() as u64)
        .filter(|&i| d.owns(rank, &all.x[i as usize]))
        .collect();
    let mut mine: Vec<u64> = local.owned().iter().map(|&i| local.id[i]).collect();
    mine.sort_unstable();
    assert_eq!(
        mine, owned,
        "rank {rank} owns what the decomposition gives it"
    );
    let mut ghosts: Vec<u64> = (0..local.id.len())
        .filter(|&i| local.ghost[i])
        .map(|i| local.id[i])
        .collect();
    ghosts.sort_unstable();
    let expect: Vec<u64> = d
        .ghosts(rank, &all.x, reach)
        .into_iter()
        .map(|i| i as u64)
        .collect();
    assert_eq!(ghosts, expect, "rank {rank}'s ghosts are its halo");
    for (k, &id) in local.id.iter().enumerate() {
        let j = id as usize;
        assert_eq!(p.x[k], all.x[j]);
        assert_eq!(p.u[k], all.u[j]);
        assert_eq!(p.type_id[k], all.type_id[j]);
        assert_eq!(k < p.n_fluid, j < all.n_fluid, "fluid stays fluid");
        if j < all.n_fluid {
            assert_eq!(p.x_unwrapped[k], all.x_unwrapped[j]);
        } else {
            assert_eq!(p.wall_frame[k - p.n_fluid], all.wall_frame[j - all.n_fluid]);
        }
    }
}

/// The density stage on each rank's particles, with the ghosts' values exchanged afterwards,
/// gives every local particle (owned and ghost) the serial values of its id.
fn check_densities<const D: usize>(
    world: &MpiWorld,
    local: &LocalParticles<D>,
    all: &Particles<D>,
    c: &Case<D>,
) {
    let (k, mats, g) = (&c.kernels, &c.materials, &c.geometry);
    let stage = |p: &Particles<D>| {
        let mut nl = NeighborLists::<D>::default();
        nl.build(g, &p.x, k.r_max);
        let (mut eps, mut na, mut grad) = (vec![], vec![], vec![]);
        densities::volumetric_strain(k, &nl, &mut eps);
        densities::surface_densities(k, &nl, &p.type_id, mats, &mut na, &mut grad);
        // one row per particle: ε, nᵃ, G
        (0..p.len())
            .flat_map(|i| {
                [eps[i], na[i]]
                    .into_iter()
                    .chain(grad[i].iter().copied())
                    .collect::<Vec<_>>()
            })
            .collect::<Vec<f64>>()
    };
    let w = 2 + D;
    let serial = stage(all);
    let mut values = stage(&local.particles);
    local.ghost_values(world, &mut values, w).unwrap();
    let mut worst = 0.0f64;
    for (i, &id) in local.id.iter().enumerate() {
        let j = id as usize;
        for c in 0..w {
            worst = worst.max((values[i * w + c] - serial[j * w + c]).abs());
        }
    }
    assert!(
        worst < 1e-12,
        "rank {}: densities differ by {worst:e}",
        world.rank()
    );
    assert!(
        serial.iter().any(|v| *v != 0.0),
        "the stage computed something"
    );
}

/// A made-up intermediate velocity, the same function of position on every rank.
fn u_star<const D: usize>(p: &Particles<D>) -> Vec<mphflow::Vector<D>> {
    p.x[..p.n_fluid]
        .iter()
        .map(|x| mphflow::Vector::<D>::from_fn(|k, _| (3.0 * x[k] + 2.0 * x[D - 1 - k]).sin()))
        .collect()
}

/// The velocity system assembled on each rank's particles has, in its owned rows, the serial
/// system's rows; solved by PETSc as one MPIAIJ matrix over both ranks (GMRES + BoomerAMG to
/// rtol 1e-10), it gives the native CG's serial answer.
fn check_solve<const D: usize>(
    world: &MpiWorld,
    local: &LocalParticles<D>,
    all: &Particles<D>,
    c: &Case<D>,
) {
    let dt = c.scene.dt;
    let (k, mats, g) = (&c.kernels, &c.materials, &c.geometry);
    let terms = SystemTerms {
        viscosity: true,
        walls: all.n_wall() > 0,
    };
    let serial = {
        let mut nl = NeighborLists::<D>::default();
        nl.build(g, &all.x, k.r_max);
        let mut eps = vec![];
        densities::volumetric_strain(k, &nl, &mut eps);
        assemble_velocity_system(k, &nl, all, mats, &eps, &u_star(all), dt, terms)
    };
    let p = &local.particles;
    let mine = local_velocity_system(world, local, g, k, mats, &u_star(p), dt, terms).unwrap();
    let n = local.fluid_numbering(world).unwrap();
    let (a, b) = (&serial.matrix, &mine.matrix);
    let scale = a.values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for i in 0..n.owned {
        let si = local.id[i] as usize;
        let cols: Vec<u32> = b
            .row_cols(i)
            .iter()
            .map(|&c| local.id[c as usize] as u32)
            .collect();
        let mut order: Vec<usize> = (0..cols.len()).collect();
        order.sort_by_key(|&m| cols[m]);
        let sorted: Vec<u32> = order.iter().map(|&m| cols[m]).collect();
        assert_eq!(sorted, a.row_cols(si), "row of id {si}: the serial columns");
        let bb = D * D;
        for (m, &o) in order.iter().enumerate() {
            let (x, y) = (
                &b.row_values(i)[o * bb..(o + 1) * bb],
                &a.row_values(si)[m * bb..(m + 1) * bb],
            );
            for (x, y) in x.iter().zip(y) {
                assert!(
                    (x - y).abs() <= 1e-12 * scale,
                    "row of id {si}: {x} against {y}"
                );
            }
        }
        for c in 0..D {
            let (x, y) = (mine.rhs[D * i + c], serial.rhs[D * si + c]);
            assert!(
                (x - y).abs() <= 1e-12 * (1.0 + y.abs()),
                "rhs of id {si}: {x} against {y}"
            );
        }
    }
    // the serial answer, by the native CG
    let tight = SolverSettings {
        rtol: 1e-13,
        max_iterations: 100_000,
    };
    let mut expect = vec![0.0; serial.unknowns()];
    let serial_cg = NativeCg::new(tight.clone(), Preconditioner::BlockJacobi)
        .solve(&serial, &mut expect)
        .unwrap();
    assert!(serial_cg.converged, "{serial_cg:?}");
    // the distributed answer, by PETSc over both ranks
    let settings = SolverSettings {
        rtol: 1e-10,
        max_iterations: 10_000,
    };
    let mut ksp = PetscKsp::new(&settings, &PetscSettings::default()).unwrap();
    let rows = n.block_rows();
    let mut got = vec![0.0; D * n.owned];
    let report = ksp.solve_block_rows(&mine, &rows, &mut got).unwrap();
    assert!(
        report.converged && report.relative_residual <= 1e-10,
        "{report:?}"
    );
    let big = expect.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    // the largest difference of this rank's owned unknowns from the serial answer of their ids
    let worst_of = |answer: &[f64]| {
        let mut worst = 0.0f64;
        for i in 0..n.owned {
            let si = local.id[i] as usize;
            for c in 0..D {
                worst = worst.max((answer[D * i + c] - expect[D * si + c]).abs());
            }
        }
        worst
    };
    let worst = worst_of(&got);
    assert!(
        worst <= 1e-6 * big,
        "rank {}: distributed solve differs by {worst:e} (max |u| {big:e}, {} iterations)",
        world.rank(),
        report.iterations
    );
    // the native block-Jacobi CG over the ranks, to the serial CG's tolerance
    let mut cg = vec![0.0; D * n.owned];
    let distributed = block_jacobi_cg(world, local, &mine, &mut cg, &tight).unwrap();
    assert!(distributed.converged, "{distributed:?}");
    // the same iteration in exact arithmetic: only the order of additions differs
    assert!(
        distributed.iterations.abs_diff(serial_cg.iterations) <= 2,
        "{} iterations over the ranks against {} serial",
        distributed.iterations,
        serial_cg.iterations
    );
    let worst_cg = worst_of(&cg);
    assert!(
        worst_cg <= 1e-9 * big,
        "rank {}: distributed CG differs by {worst_cg:e}",
        world.rank()
    );
    println!(
        "rank {}: {}D over {} ranks: PETSc {} iterations, worst {:.1e} of max |u|; CG {} iterations (serial {}), worst {:.1e}",
        world.rank(),
        D,
        world.size(),
        report.iterations,
        worst / big,
        distributed.iterations,
        serial_cg.iterations,
        worst_cg / big
    );
}

/// Rows `0..N` are numbered once each over the ranks, owned ones contiguously, and a ghost
/// carries its owner's number.
fn check_numbering<const D: usize>(world: &MpiWorld, local: &LocalParticles<D>, n_fluid: usize) {
    let n = local.fluid_numbering(world).unwrap();
    assert_eq!(n.total, n_fluid);
    assert_eq!(n.owned, local.n_owned_fluid());
    assert_eq!(
        &n.row[..n.owned],
        &(n.first..n.first + n.owned).collect::<Vec<_>>()[..]
    );
    // every rank's (id, row) of its owned fluid, gathered: a bijection onto 0..N
    let pairs: Vec<f64> = (0..n.owned)
        .flat_map(|i| [local.id[i] as f64, n.row[i] as f64])
        .collect();
    let every: Vec<f64> = world
        .all_gather(&comm::f64_bytes(&pairs))
        .unwrap()
        .iter()
        .flat_map(|b| comm::bytes_f64(b))
        .collect();
    let mut row_of = vec![usize::MAX; n_fluid];
    for p in every.chunks_exact(2) {
        assert_eq!(
            row_of[p[0] as usize],
            usize::MAX,
            "id {} numbered twice",
            p[0]
        );
        row_of[p[0] as usize] = p[1] as usize;
    }
    let mut rows = row_of.clone();
    rows.sort_unstable();
    assert_eq!(rows, (0..n_fluid).collect::<Vec<_>>());
    for i in n.owned..local.particles.n_fluid {
        assert!(local.ghost[i]);
        assert_eq!(
            n.row[i], row_of[local.id[i] as usize],
            "a ghost has its owner's row"
        );
    }
}

fn exchange_on<const D: usize>(world: &MpiWorld, scene: &Scene) {
    let (rank, size) = (world.rank(), world.size());
    let mut all = fill::<D>(scene);
    let kernels = scene_kernels(scene);
    let case = Case {
        scene,
        materials: material_table(scene, &kernels),
        kernels,
        geometry: box_geometry::<D>(scene),
    };
    let g = case.geometry;
    let reach = scene.r_max();
    let part = CellBisection { cell: reach };
    let d = part.partition(&g, &all.x, size);
    let total = |local: &LocalParticles<D>| {
        comm::sum(world, &[local.n_owned() as f64]).unwrap()[0] as usize
    };
    // a wrong share: every `size`-th particle
    let wrong: Vec<usize> = (0..all.len()).filter(|i| i % size == rank).collect();
    let mut local = LocalParticles::<D>::from_indices(&all, scene.phases.len(), &wrong);
    assert_eq!(total(&local), all.len());
    local.migrate(world, &d).unwrap();
    assert_eq!(total(&local), all.len(), "migration conserves the count");
    local.refresh_ghosts(world, &d, reach).unwrap();
    check_share(&local, &all, &d, rank, reach);
    check_densities(world, &local, &all, &case);
    check_numbering(world, &local, all.n_fluid);
    check_solve(world, &local, &all, &case);

    // every rank moves its own particles the same way; the box is then cut anew
    let shift = |x: &mut mphflow::Vector<D>, id: u64| {
        x[D - 1] = (x[D - 1] + 0.37 * (id % 7) as f64 * reach).min(g.max[D - 1]);
    };
    for i in local.owned() {
        shift(&mut local.particles.x[i], local.id[i]);
    }
    for j in 0..all.len() {
        shift(&mut all.x[j], j as u64);
    }
    let moved = part.partition(&g, &all.x, size);
    local.migrate(world, &moved).unwrap();
    assert_eq!(total(&local), all.len(), "a rebalance conserves the count");
    local.refresh_ghosts(world, &moved, reach).unwrap();
    check_share(&local, &all, &moved, rank, reach);
}

/// Issue 17's "same answers": `steps` steps of `scene` on the ranks, with the native CG over
/// ranks and with PETSc (GMRES + BoomerAMG on the MPIAIJ matrix), both at rtol 1e-10, against
/// one process's run with the native CG at rtol 1e-10 (each rank runs it too). Every owned
/// fluid particle ends within 1e-6 spacing of the serial one with its global id, the fluid
/// count summed over ranks is the scene's after every step, and the step's H, kinetic and
/// gravity energy (reduced over ranks) are the serial ones to 1e-9, its largest speed and its
/// viscous, bulk and damping energy flows to 1e-6. Halfway, the ranks rebalance
/// (`Simulation::rebalance`: gathered and shared anew).
fn check_distributed_steps<const D: usize>(
    world: &MpiWorld,
    scene: &Scene,
    steps: usize,
    solvers: &[&str],
) {
    let settings = SolverSettings {
        rtol: 1e-10,
        max_iterations: 50_000,
    };
    let cg = || -> Box<dyn LinearSolver> {
        Box::new(NativeCg::new(settings.clone(), Preconditioner::BlockJacobi))
    };
    let mut serial = Simulation::<D>::new(scene.clone(), cg(), SimulationOptions::default());
    let serial_records: Vec<_> = (0..steps).map(|_| serial.step().unwrap()).collect();
    let n_fluid = serial.particles.n_fluid;
    let spacing = scene.spacing;
    let petsc = PetscSettings::default();
    // the mixed form through the scene's [solver] table, as `mpirun -n 2 mphflow run` builds it:
    // the default PETSc strategy (FGMRES, Schur fieldsplit, BoomerAMG on `p`)
    let mut mixed = scene.solver.clone();
    (mixed.backend, mixed.formulation) = (Backend::Petsc, Some(Formulation::Mixed));
    (mixed.rtol, mixed.max_iterations) = (settings.rtol, settings.max_iterations);
    let solver = |name: &str| match name {
        "native CG" => (RankSolver::NativeCg(settings.clone()), cg()),
        "PETSc mixed" => (
            RankSolver::for_scene(&mixed).unwrap(),
            RankSolver::step_solver(&mixed).unwrap(),
        ),
        _ => (
            RankSolver::Petsc(Box::new(PetscKsp::new(&settings, &petsc).unwrap())),
            cg(),
        ),
    };
    for &name in solvers {
        let (rank_solver, step_solver) = solver(name);
        let share = RankShare::<D>::new(
            Box::new(world.clone()),
            box_geometry(scene),
            scene.r_max(),
            scene.phases.len(),
            rank_solver,
        );
        let mut sim = Simulation::<D>::distributed(
            scene.clone(),
            step_solver,
            SimulationOptions::default(),
            Box::new(share),
        )
        .unwrap();
        let mut h_worst = 0.0f64;
        for step in 1..=steps {
            if step == steps / 2 {
                // a rebalance midway: the particles are gathered and shared anew from the
                // current positions, and the answers go on as before
                sim.rebalance().unwrap();
            }
            let record = sim.step().unwrap();
            assert!(
                record.solve.converged,
                "{name}, step {step}: {:?}",
                record.solve
            );
            let owned = sim.distribution().unwrap().owned_fluid() as u64;
            let total = comm::gather_u64(world, owned).unwrap().iter().sum::<u64>();
            assert_eq!(total as usize, n_fluid, "{name}, step {step}: fluid count");
            // the diagnostics are the whole scene's, reduced over ranks
            let one = &serial_records[step - 1];
            // one particle's speed follows the solve's tolerance (PETSc's GMRES against the
            // serial CG: 2e-9 measured), the sums over particles are far tighter
            for (what, got, want, bound) in [
                ("H", record.total_h, one.total_h, 1e-9),
                ("kinetic", record.kinetic, one.kinetic, 1e-9),
                ("gravity", record.gravity, one.gravity, 1e-9),
                ("max speed", record.max_speed, one.max_speed, 1e-6),
                // the flows are differences (UᵀKU = UᵀAU − UᵀMU − Σλ(CᵀU)²): held looser
                (
                    "viscous flow",
                    record.step_flows.viscous,
                    one.step_flows.viscous,
                    1e-6,
                ),
                (
                    "bulk flow",
                    record.step_flows.bulk,
                    one.step_flows.bulk,
                    1e-6,
                ),
                (
                    "damping",
                    record.step_flows.damping,
                    one.step_flows.damping,
                    1e-6,
                ),
            ] {
                let off = (got - want).abs() / want.abs().max(1e-300);
                h_worst = h_worst.max(if what == "H" { off } else { 0.0 });
                assert!(
                    off < bound,
                    "{name}, step {step}: {what} {got:e} against {want:e} on one process"
                );
            }
        }
        let dist = sim.distribution().unwrap();
        let ids = dist.global_ids();
        let mut worst = 0.0f64;
        for (x, &id) in sim.particles.x.iter().zip(ids).take(dist.owned_fluid()) {
            worst = worst.max((x - serial.particles.x[id as usize]).norm());
        }
        let mut each = vec![0.0; world.size()];
        each[world.rank()] = worst;
        let worst = comm::sum(world, &each)
            .unwrap()
            .into_iter()
            .fold(0.0, f64::max);
        println!(
            "rank {}: {D}D {name}, {steps} steps: positions within {:.2e} spacing of one process, H within {h_worst:.2e}",
            world.rank(),
            worst / spacing
        );
        // issue 17's bound; the native CG over ranks does the serial arithmetic but for the
        // order of its dot products' sums (3e-14 spacing measured), so it is held to 1e-9:
        // skipping the ghosts' density exchange moved positions by 1.6e-5 spacing
        let bound = if name == "native CG" { 1e-9 } else { 1e-6 };
        assert!(
            worst < bound * spacing,
            "{D}D {name}: a position is {:.2e} spacing off the serial run",
            worst / spacing
        );
    }
}

#[test]
#[ignore = "the body of two_ranks_split_the_scene_and_solve_it_as_one_rank_does, run by mpirun (it passes on one rank too)"]
fn rank_body() {
    let world = MpiWorld::start(&["-no_signal_handler".to_string()]).unwrap();
    let cases = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases");
    let two = Scene::load(&cases.join("bubble_rise.toml"), &["spacing=0.02".into()]).unwrap();
    exchange_on::<2>(&world, &two);
    let three = Scene::load(&cases.join("bubble_rise_3d.toml"), &["spacing=0.05".into()]).unwrap();
    exchange_on::<3>(&world, &three);
    let all = ["native CG", "PETSc", "PETSc mixed"];
    check_distributed_steps::<2>(&world, &two, 20, &all);
    check_distributed_steps::<3>(&world, &three, 20, &all);
    // the stop flag: rank 0 alone raises it, and every rank sees it
    assert!(comm::any(&world, world.rank() == 0).unwrap());
    assert!(!comm::any(&world, false).unwrap());
    println!(
        "rank {} of {}: all checks passed",
        world.rank(),
        world.size()
    );
    // every rank must finalise MPI, or mpirun reports the job as failed
    mphflow::solver::petsc::finalize().unwrap();
}

/// `mphflow run` of `bubble_rise` at spacing 0.02 for 50 steps (native CG, rtol 1e-10), as the
/// CLI tests run it, with frames at steps 25 and 50.
const RUN_ARGS: [&str; 13] = [
    "--set",
    "spacing=0.02",
    "--end-time",
    "0.005",
    "--solver",
    "native",
    "--set",
    "solver.rtol=1e-10",
    "--set",
    "solver.max_iterations=50000",
    "--set",
    "output.interval=0.0025",
    "-q",
];

fn refs(a: &[String]) -> Vec<&str> {
    a.iter().map(String::as_str).collect()
}

fn mphflow() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mphflow"))
}

/// `mphflow ARGS` under `mpirun -n 2`.
fn on_two_ranks(args: &[&str]) -> Command {
    let mut c = Command::new("mpirun");
    c.args(["--allow-run-as-root", "--oversubscribe", "-n", "2"])
        .arg(env!("CARGO_BIN_EXE_mphflow"))
        .args(args);
    c
}

fn scene_path() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("cases/bubble_rise.toml")
        .display()
        .to_string()
}

/// How long one CLI run of these tests may take before it counts as hung (a rank left
/// waiting in a collective the others skipped): it is stopped and the test fails.
const DEADLINE_S: u64 = 600;

/// `child`'s output, or a failed test once it has run [`DEADLINE_S`] (mpirun then gets
/// SIGTERM, which stops its ranks, and SIGKILL 10 s later).
fn within_deadline(child: std::process::Child) -> std::process::Output {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;
    let pid = child.id() as i32;
    let done = Arc::new(AtomicBool::new(false));
    let hung = Arc::new(AtomicBool::new(false));
    let (d, h) = (done.clone(), hung.clone());
    std::thread::spawn(move || {
        let t0 = std::time::Instant::now();
        while !d.load(Ordering::SeqCst) {
            if t0.elapsed().as_secs() >= DEADLINE_S {
                h.store(true, Ordering::SeqCst);
                // SAFETY: signals to the child this test started, which has not been reaped
                // (`done` is still false).
                unsafe { libc::kill(pid, libc::SIGTERM) };
                std::thread::sleep(std::time::Duration::from_secs(10));
                if !d.load(Ordering::SeqCst) {
                    unsafe { libc::kill(pid, libc::SIGKILL) };
                }
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
    });
    let out = child.wait_with_output().expect("waiting for the run");
    done.store(true, Ordering::SeqCst);
    assert!(
        !hung.load(Ordering::SeqCst),
        "the run hung for {DEADLINE_S} s:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn ran(c: &mut Command) -> std::process::Output {
    let child = c
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("mphflow (and mpirun) start");
    let out = within_deadline(child);
    assert!(
        out.status.success(),
        "{:?} failed ({}):\n{}",
        c,
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// A column of a run folder's `diagnostics.csv`, and its step column.
fn column(dir: &Path, name: &str) -> (Vec<usize>, Vec<f64>) {
    let mut r = csv::Reader::from_path(dir.join("diagnostics.csv")).unwrap();
    let at = r.headers().unwrap().iter().position(|h| h == name);
    let at = at.unwrap_or_else(|| panic!("{}: no column {name}", dir.display()));
    r.records()
        .map(|row| {
            let row = row.unwrap();
            (
                row[0].parse::<usize>().unwrap(),
                row[at].parse::<f64>().unwrap(),
            )
        })
        .unzip()
}

/// A frame in global-id order: points, velocities (3 per point) and pressures. A one-process
/// `.vtu` lists its particles by id already; a `.pvtu` carries the `id` field.
struct FrameById {
    x: Vec<[f64; 3]>,
    u: Vec<f64>,
    p: Vec<f64>,
}

fn frame_by_id(path: &Path) -> FrameById {
    let f = mphflow::output::read_frame(path).unwrap();
    let floats = |name: &str| match &f.field(name).unwrap().values {
        mphflow::output::FieldData::F64(v) => v.clone(),
        _ => panic!("{name} is Float64"),
    };
    let (u, p) = (floats("velocity"), floats("pressure"));
    let Some(ids) = f.field("id") else {
        return FrameById {
            x: f.points.clone(),
            u,
            p,
        };
    };
    let mphflow::output::FieldData::I32(ids) = &ids.values else {
        panic!("id is Int32")
    };
    let n = f.points.len();
    let mut by_id = FrameById {
        x: vec![[f64::NAN; 3]; n],
        u: vec![f64::NAN; 3 * n],
        p: vec![f64::NAN; n],
    };
    for (k, &id) in ids.iter().enumerate() {
        let id = id as usize;
        by_id.x[id] = f.points[k];
        by_id.u[3 * id..3 * id + 3].copy_from_slice(&u[3 * k..3 * k + 3]);
        by_id.p[id] = p[k];
    }
    assert!(
        by_id.x.iter().all(|p| !p[0].is_nan()),
        "every id appears once"
    );
    by_id
}

/// The largest difference of two arrays, relative to the largest magnitude of the first.
fn worst_relative(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let big = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    a.iter()
        .zip(b)
        .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()))
        / big
}

/// Two frames of the same step agree: positions within 1e-6 spacing, velocities and
/// pressures within 1e-6 of their largest magnitude.
fn frames_agree(a: &Path, b: &Path, spacing: f64) {
    let (one, two) = (frame_by_id(a), frame_by_id(b));
    let off = worst_distance(&one.x, &two.x, spacing);
    assert!(
        off < 1e-6,
        "{}: positions {off:e} spacing apart",
        b.display()
    );
    for (what, x, y) in [
        ("velocities", &one.u, &two.u),
        ("pressures", &one.p, &two.p),
    ] {
        let w = worst_relative(x, y);
        assert!(
            w <= 1e-6,
            "{}: {what} {w:e} of the largest apart",
            b.display()
        );
    }
}

/// Positions of two frames, by id: the largest distance, in units of `spacing`.
fn worst_distance(a: &[[f64; 3]], b: &[[f64; 3]], spacing: f64) -> f64 {
    assert_eq!(a.len(), b.len(), "the same particles");
    a.iter()
        .zip(b)
        .map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>().sqrt())
        .fold(0.0, f64::max)
        / spacing
}

/// Issue 17's "same answers" through the CLI: `mpirun -n 2 mphflow run` of 50 steps of
/// `bubble_rise` against one process (both rtol 1e-10): the `.pvtu` frames (read back with
/// mphflow's reader) hold every particle once, positions within 1e-6 spacing, velocities and
/// pressures within 1e-6 of the largest; each step's row is there once, H and the kinetic energy within
/// 1e-9, and the two ranks' particle counts add up to the scene's at every step.
#[test]
fn mpirun_run_gives_the_one_process_answers() {
    let dir = tempfile::tempdir().unwrap();
    let (one, two) = (dir.path().join("one"), dir.path().join("two"));
    let scene = scene_path();
    let with = |out: &Path| {
        let mut a = vec![scene.as_str(), "--out", out.to_str().unwrap()];
        a.extend(RUN_ARGS);
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    ran(mphflow().arg("run").args(with(&one)));
    let two_args = with(&two);
    let mut args = vec!["run"];
    args.extend(two_args.iter().map(String::as_str));
    ran(&mut on_two_ranks(&args));
    let pvd = mphflow::output::read_pvd(&two.join("frames.pvd")).unwrap();
    let files: Vec<&str> = pvd.iter().map(|(_, f)| f.as_str()).collect();
    assert_eq!(
        files,
        [
            "frame_000000.pvtu",
            "frame_000025.pvtu",
            "frame_000050.pvtu"
        ]
    );
    for step in ["000025", "000050"] {
        frames_agree(
            &one.join(format!("frame_{step}.vtu")),
            &two.join(format!("frame_{step}.pvtu")),
            0.02,
        );
    }
    for name in ["total_h", "kinetic"] {
        let (s1, v1) = column(&one, name);
        let (s2, v2) = column(&two, name);
        assert_eq!(s1, (1..=50).collect::<Vec<_>>());
        assert_eq!(s2, s1, "each step once");
        for (a, b) in v1.iter().zip(&v2) {
            assert!(
                (a - b).abs() <= 1e-9 * a.abs(),
                "{name}: {b:e} against {a:e}"
            );
        }
    }
    let n = frame_by_id(&one.join("frame_000000.vtu")).x.len() as f64;
    let (_, lo) = column(&two, "rank_particles_min");
    let (_, hi) = column(&two, "rank_particles_max");
    for (l, h) in lo.iter().zip(&hi) {
        assert_eq!(l + h, n, "two ranks own the scene's {n} particles");
        assert!(*l > 0.25 * n, "each rank owns a fair share: {l} of {n}");
    }
}

/// Interrupted and resumed: SIGINT to rank 0 of a 2-rank run (the PID in `run.lock`) stops
/// both ranks after the same step with status 130 and a checkpoint; `mpirun -n 2 mphflow run
/// --resume` finishes it. Each step's row is there once, H is the uninterrupted 2-rank run's
/// within 1e-9, and its frames after the stop are the uninterrupted run's (positions within
/// 1e-6 spacing, velocities and pressures within 1e-6 of the largest). Resuming it as one process
/// is refused, naming mpirun.
#[test]
fn a_two_rank_run_stopped_by_sigint_resumes_on_two_ranks() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, cut) = (dir.path().join("whole"), dir.path().join("cut"));
    let scene = scene_path();
    let args_for = |out: &Path| {
        let mut a = vec![
            "run".to_string(),
            scene.clone(),
            "--out".into(),
            out.display().to_string(),
        ];
        a.extend(RUN_ARGS.iter().map(|s| s.to_string()));
        a
    };
    let whole_args = args_for(&whole);
    ran(&mut on_two_ranks(&refs(&whole_args)));
    let cut_args = args_for(&cut);
    let child = on_two_ranks(&refs(&cut_args))
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let rows = |d: &Path| {
        std::fs::read_to_string(d.join("diagnostics.csv"))
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0)
    };
    let t0 = std::time::Instant::now();
    while rows(&cut) < 10 {
        assert!(
            t0.elapsed().as_secs() < 300,
            "the run did not reach step 10"
        );
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let pid: i32 = std::fs::read_to_string(cut.join("run.lock"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    // SAFETY: sending a signal to a process id read from the run's own lock file.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGINT) }, 0);
    let stopped = within_deadline(child);
    let err = String::from_utf8_lossy(&stopped.stderr);
    assert_eq!(stopped.status.code(), Some(130), "{err}");
    assert_eq!(
        err.matches("interrupted by signal 2").count(),
        1,
        "rank 0 alone reports it:\n{err}"
    );
    let stop = rows(&cut);
    assert!(stop < 50, "stopped early, after step {stop}");
    assert!(cut.join(format!("checkpoint_{stop:09}.mphck")).is_file());
    // one process cannot resume it: the rows have the columns of a distributed launch
    let one = mphflow()
        .args(["run", "--resume", cut.to_str().unwrap(), "-q"])
        .output()
        .unwrap();
    assert_eq!(one.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&one.stderr).contains("resume it under mpirun"));
    ran(&mut on_two_ranks(&[
        "run",
        "--resume",
        cut.to_str().unwrap(),
        "-q",
    ]));
    let (s1, h1) = column(&whole, "total_h");
    let (s2, h2) = column(&cut, "total_h");
    assert_eq!(s2, s1, "each step once");
    for (a, b) in h1.iter().zip(&h2) {
        assert!((a - b).abs() <= 1e-9 * a.abs(), "H {b:e} against {a:e}");
    }
    for step in ["000025", "000050"] {
        frames_agree(
            &whole.join(format!("frame_{step}.pvtu")),
            &cut.join(format!("frame_{step}.pvtu")),
            0.02,
        );
    }
}

/// A fault stops every rank with the same status (3) and one report: a solve capped at two
/// iterations fails at step 1; the folder keeps the checkpoint of step 0 and a `.pvtu` frame
/// with the `offending` field.
#[test]
fn a_fault_stops_both_ranks_with_one_message() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fault");
    let scene = scene_path();
    let out_s = out.display().to_string();
    let args = [
        "run",
        scene.as_str(),
        "--out",
        out_s.as_str(),
        "--set",
        "spacing=0.04",
        "--solver",
        "native",
        "--set",
        "solver.max_iterations=2",
        "-q",
    ];
    let r = within_deadline(
        on_two_ranks(&args)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(3), "{err}");
    assert_eq!(
        err.matches("did not converge").count(),
        1,
        "one report:\n{err}"
    );
    assert!(err.contains("on MPI rank 0 of 2"), "{err}");
    assert!(out.join("checkpoint_000000000.mphck").is_file());
    let f = mphflow::output::read_frame(&out.join("frame_000000.pvtu")).unwrap();
    assert!(f.field("offending").is_some());
}

/// `mpirun -n 2 mphflow bench`: every rank steps its share of each strategy; rank 0 alone
/// prints the table (once), with the native CG over ranks and the mixed fieldsplit measured, and
/// the native pressure-Schur CG, which is not distributed yet, reported as failed by name
/// instead of stopping the bench.
#[test]
fn bench_under_mpirun_splits_each_strategy_and_reports_once() {
    let scene = scene_path();
    let r = within_deadline(
        on_two_ranks(&[
            "bench",
            scene.as_str(),
            "--set",
            "spacing=0.04",
            "--steps",
            "3",
            "--strategy",
            "native",
            "--strategy",
            "mixed=formulation=mixed",
            "--strategy",
            "schur=native preconditioner=pressure-schur",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap(),
    );
    let (out, err) = (
        String::from_utf8_lossy(&r.stdout),
        String::from_utf8_lossy(&r.stderr),
    );
    assert!(r.status.success(), "{err}");
    assert!(err.contains("each split across 2 MPI ranks"), "{err}");
    let tables = out
        .lines()
        .filter(|l| l.starts_with("| strategy |"))
        .count();
    assert_eq!(tables, 1, "rank 0 alone prints the table:\n{out}");
    let native: Vec<&str> = out.lines().filter(|l| l.starts_with("| native")).collect();
    assert_eq!(native.len(), 1, "{out}");
    assert!(native[0].contains("cg+block-jacobi"), "{}", native[0]);
    let mixed: Vec<&str> = out.lines().filter(|l| l.starts_with("| mixed")).collect();
    assert_eq!(mixed.len(), 1, "{out}");
    assert!(mixed[0].contains("fieldsplit"), "{}", mixed[0]);
    assert!(
        err.contains("native pressure-Schur CG does not run over MPI ranks yet"),
        "the native pressure-Schur strategy is refused by name:\n{err}"
    );
}

/// A distributed `S` gets the lattice's pressure modes in 2D as on one process (each rank its
/// own rows, orthonormalised over both), with plain aggregation on a graph squared at every
/// level, as `-ksp_view` shows, and `-mphflow_near_null none` leaves them out.
#[test]
fn a_distributed_s_gets_the_lattice_modes_in_2d() {
    let scene = scene_path();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    for (extra, modes) in [
        (&[][..], true),
        (&["-mphflow_near_null", "none"][..], false),
    ] {
        let mut args = vec![
            "run",
            scene.as_str(),
            "--out",
            out.to_str().unwrap(),
            "--force",
            "-q",
            "--set",
            "spacing=0.04",
            "--end-time",
            "1e-4",
            "-ksp_view",
        ];
        args.extend_from_slice(extra);
        let r = ran(&mut on_two_ranks(&args));
        let view = format!(
            "{}{}",
            String::from_utf8_lossy(&r.stdout),
            String::from_utf8_lossy(&r.stderr)
        );
        assert!(view.contains("from user provided matrix"), "{view}");
        assert_eq!(
            view.contains("has attached near null space"),
            modes,
            "{extra:?}: {view}"
        );
        // LATTICE_AGGREGATION with the modes, GAMG's own without
        let (steps, squared) = if modes { (0, 10) } else { (1, 1) };
        assert!(
            view.contains(&format!("Number smoothing steps {steps}\n")),
            "{extra:?}: {view}"
        );
        assert!(
            view.contains(&format!("Number of levels to square graph {squared}\n")),
            "{extra:?}: {view}"
        );
    }
}

/// A checkpoint holds the whole scene, so a 2-rank run resumes on 3 ranks: 10 steps on 2
/// ranks, then 10 more on 3, follow 20 uninterrupted steps on 2 (H within 1e-9, the last
/// frame within 1e-6 spacing), and the last frame has a piece per rank of the resumed run.
#[test]
fn a_two_rank_run_resumes_on_three_ranks() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, cut) = (dir.path().join("whole"), dir.path().join("cut"));
    let scene = scene_path();
    let args = |out: &Path, end: &str| -> Vec<String> {
        [
            "run",
            scene.as_str(),
            "--out",
            out.to_str().unwrap(),
            "--set",
            "spacing=0.04",
            "--end-time",
            end,
            "--solver",
            "native",
            "--set",
            "solver.rtol=1e-10",
            "--set",
            "solver.max_iterations=50000",
            "-q",
        ]
        .map(String::from)
        .to_vec()
    };
    ran(&mut on_two_ranks(&refs(&args(&whole, "0.002"))));
    ran(&mut on_two_ranks(&refs(&args(&cut, "0.001"))));
    let mut three = Command::new("mpirun");
    three
        .args(["--allow-run-as-root", "--oversubscribe", "-n", "3"])
        .arg(env!("CARGO_BIN_EXE_mphflow"))
        .args([
            "run",
            "--resume",
            cut.to_str().unwrap(),
            "--end-time",
            "0.002",
            "-q",
        ]);
    ran(&mut three);
    let (s1, h1) = column(&whole, "total_h");
    let (s2, h2) = column(&cut, "total_h");
    assert_eq!(s2, s1, "each step once");
    for (a, b) in h1.iter().zip(&h2) {
        assert!((a - b).abs() <= 1e-9 * a.abs(), "H {b:e} against {a:e}");
    }
    let last = cut.join("frame_000020.pvtu");
    let x1 = frame_by_id(&whole.join("frame_000020.pvtu")).x;
    let x2 = frame_by_id(&last).x;
    let off = worst_distance(&x1, &x2, 0.04);
    assert!(off < 1e-6, "final positions {off:e} spacing apart");
    assert!(cut.join("frame_000020_r2.vtu").is_file(), "three pieces");
}
