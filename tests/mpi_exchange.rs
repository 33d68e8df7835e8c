//! Particle exchange across real MPI ranks (issue 17): `mpirun -n 2` runs [`rank_body`] of this
//! test binary as two processes, over the MPI that PETSc runs on.
//!
//! Each rank builds the shipped scene's particles, keeps a deliberately wrong share (every
//! other particle), and migrates. Then it must own exactly what the decomposition gives it,
//! with every field intact, and its ghosts must be exactly `Decomposition::ghosts`. The
//! particles then move and the box is cut anew (a rebalance), and the same must hold again.
//! The counts summed over ranks equal the scene's at every stage.
#![cfg(feature = "petsc")]

use mphflow::parallel::comm::{self, Communicator};
use mphflow::parallel::exchange::LocalParticles;
use mphflow::parallel::mpi::MpiWorld;
use mphflow::parallel::partition::{CellBisection, Decomposition, Partitioner};
use mphflow::particles::densities;
use mphflow::particles::neighbours::{BoxGeometry, NeighborLists};
use mphflow::particles::Particles;
use mphflow::scene::fill::{fill, to_vector};
use mphflow::scene::Scene;
use mphflow::step::{material_table, scene_kernels};
use std::path::Path;
use std::process::Command;

const RANKS: usize = 2;

#[test]
fn two_ranks_exchange_particles_as_the_decomposition_says() {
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
        let line = format!("rank {r} of {RANKS}: exchange checks passed");
        assert!(text.contains(&line), "no `{line}` in:\n{text}");
    }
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
    scene: &Scene,
) {
    let k = scene_kernels(scene);
    let mats = material_table(scene, &k);
    let g = BoxGeometry::<D> {
        min: to_vector(&scene.domain.min),
        max: to_vector(&scene.domain.max),
        periodic: std::array::from_fn(|a| scene.periodic(a)),
    };
    let stage = |p: &Particles<D>| {
        let mut nl = NeighborLists::<D>::default();
        nl.build(&g, &p.x, k.r_max);
        let (mut eps, mut na, mut grad) = (vec![], vec![], vec![]);
        densities::volumetric_strain(&k, &nl, &mut eps);
        densities::surface_densities(&k, &nl, &p.type_id, &mats, &mut na, &mut grad);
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
    let g = BoxGeometry::<D> {
        min: to_vector(&scene.domain.min),
        max: to_vector(&scene.domain.max),
        periodic: std::array::from_fn(|k| scene.periodic(k)),
    };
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
    check_densities(world, &local, &all, scene);
    check_numbering(world, &local, all.n_fluid);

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

#[test]
#[ignore = "the body of two_ranks_exchange_particles_as_the_decomposition_says, run by mpirun (it passes on one rank too)"]
fn rank_body() {
    let world = MpiWorld::start(&["-no_signal_handler".to_string()]).unwrap();
    let cases = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases");
    let two = Scene::load(&cases.join("bubble_rise.toml"), &["spacing=0.02".into()]).unwrap();
    exchange_on::<2>(&world, &two);
    let three = Scene::load(&cases.join("bubble_rise_3d.toml"), &["spacing=0.05".into()]).unwrap();
    exchange_on::<3>(&world, &three);
    // the stop flag: rank 0 alone raises it, and every rank sees it
    assert!(comm::any(&world, world.rank() == 0).unwrap());
    assert!(!comm::any(&world, false).unwrap());
    println!(
        "rank {} of {}: exchange checks passed",
        world.rank(),
        world.size()
    );
    // every rank must finalise MPI, or mpirun reports the job as failed
    mphflow::solver::petsc::finalize().unwrap();
}
