//! Criterion benchmarks of the hot stages on the rising-bubble scene at spacing 0.04:
//! neighbour search, velocity-system assembly and the native CG solve of one step's system.
//! Compare stages against each other within one run (`cargo bench --no-default-features`).

use criterion::{criterion_group, criterion_main, Criterion};
use mphflow::scene::Scene;
use mphflow::simulation::{Simulation, SimulationOptions};
use mphflow::solver::{LinearSolver, NativeCg, Preconditioner, SolverSettings};
use mphflow::system::{assemble_velocity_system, SystemTerms};
use std::path::Path;

fn bubble_rise() -> Simulation<2> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases/bubble_rise.toml");
    let scene = Scene::load(
        &path,
        &["spacing=0.04".into(), "solver.backend=\"native\"".into()],
    )
    .unwrap();
    let solver = NativeCg::new(
        SolverSettings {
            rtol: 1e-6,
            max_iterations: 20_000,
        },
        Preconditioner::BlockJacobi,
    );
    let mut sim = Simulation::<2>::new(scene, Box::new(solver), SimulationOptions::default());
    for _ in 0..5 {
        sim.step().unwrap();
    }
    sim
}

fn stages(c: &mut Criterion) {
    let mut sim = bubble_rise();
    let mut g = c.benchmark_group("bubble_rise_0.04");
    g.sample_size(20);
    g.bench_function("neighbour_search", |b| {
        let (geom, x, r) = (sim.geometry, sim.particles.x.clone(), sim.kernels.r_max);
        b.iter(|| sim.neighbors.build(&geom, &x, r))
    });
    let u_star: Vec<_> = sim.particles.u[..sim.particles.n_fluid].to_vec();
    let terms = SystemTerms {
        viscosity: true,
        walls: true,
    };
    g.bench_function("assembly", |b| {
        b.iter(|| {
            assemble_velocity_system(
                &sim.kernels,
                &sim.neighbors,
                &sim.particles,
                &sim.materials,
                &sim.strain,
                &u_star,
                1e-4,
                terms,
            )
        })
    });
    let sys = sim.system.clone();
    g.bench_function("native_cg_solve", |b| {
        let mut cg = NativeCg::new(
            SolverSettings {
                rtol: 1e-6,
                max_iterations: 20_000,
            },
            Preconditioner::BlockJacobi,
        );
        b.iter(|| {
            let mut x = vec![0.0; sys.unknowns()];
            cg.solve(&sys, &mut x).unwrap()
        })
    });
    g.bench_function("whole_step", |b| b.iter(|| sim.step().unwrap()));
    g.finish();
}

criterion_group!(benches, stages);
criterion_main!(benches);
