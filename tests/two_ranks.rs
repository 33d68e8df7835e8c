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
//! CG over ranks and with PETSc's KSP on the MPIAIJ matrix.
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
use mphflow::solver::config::{PetscSettings, Preconditioner};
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
/// viscous, bulk and damping energy flows to 1e-6.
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
    let solver = |name: &str| match name {
        "native CG" => RankSolver::NativeCg(settings.clone()),
        _ => RankSolver::Petsc(Box::new(PetscKsp::new(&settings, &petsc).unwrap())),
    };
    for &name in solvers {
        let share = RankShare::<D>::new(
            Box::new(world.clone()),
            box_geometry(scene),
            scene.r_max(),
            scene.phases.len(),
            solver(name),
        );
        let mut sim = Simulation::<D>::distributed(
            scene.clone(),
            cg(),
            SimulationOptions::default(),
            Box::new(share),
        )
        .unwrap();
        let mut h_worst = 0.0f64;
        for step in 1..=steps {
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
    check_distributed_steps::<2>(&world, &two, 20, &["native CG", "PETSc"]);
    check_distributed_steps::<3>(&world, &three, 20, &["native CG", "PETSc"]);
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
