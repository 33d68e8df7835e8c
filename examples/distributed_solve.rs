//! One step's velocity system of a shipped scene, assembled and solved split over MPI ranks
//! (issue 17, `docs/scaling.md`): the first measurement of what a second rank buys before the
//! distributed time loop exists. Each rank takes its share of the scene's initial particles
//! (cell bisection, `R_max` halo), assembles its rows (`parallel::assemble`) and PETSc solves
//! them as one MPIAIJ matrix: the velocity formulation (`--formulation velocity`) under GMRES +
//! BoomerAMG unless options say otherwise. The intermediate
//! velocity is the scene's initial one plus `dt g` where the scene has gravity, so the system
//! is the first step's up to the explicit forces.
//!
//! ```sh
//! mpirun -n 2 target/release/examples/distributed_solve cases/bubble_rise.toml \
//!     --set spacing=0.01 --repeat 3 [PETSc options]
//! ```
//!
//! Prints, from rank 0, the slowest rank's assembly and solve seconds (the minimum over the
//! repeats), the iterations and the true relative residual.

use mphflow::effects::ActiveEffects;
use mphflow::parallel::assemble::local_velocity_system;
use mphflow::parallel::comm::{self, Communicator};
use mphflow::parallel::exchange::LocalParticles;
use mphflow::parallel::mpi::MpiWorld;
use mphflow::parallel::partition::{CellBisection, Partitioner};
use mphflow::scene::fill::{fill, to_vector};
use mphflow::scene::Scene;
use mphflow::solver::petsc::PetscKsp;
use mphflow::solver::{split_petsc_args, SolverSettings};
use mphflow::step::{box_geometry, material_table, scene_kernels};
use mphflow::system::SystemTerms;
use std::path::Path;
use std::time::Instant;

/// The slowest rank's value.
fn slowest(world: &MpiWorld, seconds: f64) -> anyhow::Result<f64> {
    let all = world.all_gather(&comm::f64_bytes(&[seconds]))?;
    Ok(all
        .iter()
        .flat_map(|b| comm::bytes_f64(b))
        .fold(0.0, f64::max))
}

fn run<const D: usize>(world: &MpiWorld, scene: &Scene, repeat: usize) -> anyhow::Result<()> {
    let all = fill::<D>(scene);
    let geometry = box_geometry::<D>(scene);
    let k = scene_kernels(scene);
    let mats = material_table(scene, &k);
    let d = CellBisection { cell: k.r_max }.partition(&geometry, &all.x, world.size());
    let mut local = LocalParticles::own_share(&all, scene.phases.len(), &d, world.rank());
    local.refresh_ghosts(world, &d, k.r_max)?;
    let numbering = local.fluid_numbering(world)?;
    let gravity: mphflow::Vector<D> = scene
        .active_gravity()
        .map_or(mphflow::Vector::<D>::zeros(), to_vector);
    let p = &local.particles;
    let u_star: Vec<_> = p.u[..p.n_fluid]
        .iter()
        .map(|u| u + scene.dt * gravity)
        .collect();
    let effects = ActiveEffects::of(scene);
    let terms = SystemTerms {
        viscosity: effects.viscosity,
        walls: effects.walls,
    };
    let settings = SolverSettings {
        rtol: scene.solver.rtol,
        max_iterations: scene.solver.max_iterations,
    };
    let mut ksp = PetscKsp::new(&settings, &scene.solver.petsc)?;
    let (mut assembly, mut solve) = (f64::INFINITY, f64::INFINITY);
    let mut last = None;
    for _ in 0..repeat {
        let t = Instant::now();
        let system = local_velocity_system(
            world, &local, &geometry, &k, &mats, &u_star, scene.dt, terms,
        )?;
        assembly = assembly.min(slowest(world, t.elapsed().as_secs_f64())?);
        let rows = numbering.block_rows();
        let mut x = vec![0.0; D * numbering.owned];
        let t = Instant::now();
        let report = ksp.solve_block_rows(&system, &rows, &mut x)?;
        solve = solve.min(slowest(world, t.elapsed().as_secs_f64())?);
        last = Some(report);
    }
    let counts = comm::gather_u64(world, numbering.owned as u64)?;
    if world.rank() == 0 {
        let r = last.expect("repeat >= 1");
        println!(
            "ranks {} | fluid {} (per rank {:?}) | assembly {:.3} s | solve {:.3} s | {} {} | {} iterations | true residual {:.1e}",
            world.size(),
            numbering.total,
            counts,
            assembly,
            solve,
            r.method,
            r.preconditioner,
            r.iterations,
            r.relative_residual
        );
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let (args, petsc) = split_petsc_args(std::env::args().collect());
    let mut rest = args.iter().skip(1);
    let path = rest.next().ok_or_else(|| {
        anyhow::anyhow!(
            "usage: distributed_solve SCENE.toml [--set KEY=VALUE].. [--repeat N] [PETSc options]"
        )
    })?;
    let (mut sets, mut repeat) = (vec![], 1);
    while let Some(a) = rest.next() {
        match a.as_str() {
            "--set" => sets.push(rest.next().cloned().unwrap_or_default()),
            "--repeat" => repeat = rest.next().map_or(Ok(1), |n| n.parse())?.max(1),
            other => anyhow::bail!("unknown argument {other:?}"),
        }
    }
    let scene = Scene::load(Path::new(path), &sets)?;
    let world = MpiWorld::start(&petsc)?;
    match scene.dim {
        2 => run::<2>(&world, &scene, repeat)?,
        _ => run::<3>(&world, &scene, repeat)?,
    }
    mphflow::solver::petsc::finalize()?;
    Ok(())
}
