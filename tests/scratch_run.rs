use mphflow::scene::Scene;
use mphflow::simulation::{Simulation, SimulationOptions};
use mphflow::solver::{NativeCg, Preconditioner, SolverSettings};
#[test]
fn scratch() {
    let s = Scene::load(
        std::path::Path::new("cases/bubble_rise.toml"),
        &["spacing=0.04".into()],
    )
    .unwrap();
    let solver = NativeCg::new(
        SolverSettings {
            rtol: s.solver.rtol,
            max_iterations: 10000,
        },
        Preconditioner::BlockJacobi,
    );
    let mut sim = Simulation::<2>::new(s, Box::new(solver), SimulationOptions::default());
    println!("n={} nf={}", sim.particles.len(), sim.particles.n_fluid);
    let t = std::time::Instant::now();
    for _ in 0..100 {
        let r = sim.step().unwrap();
        if r.step % 100 == 0 {
            println!("{:?}", r.stage_seconds);
        }
        if r.step % 20 == 0 {
            println!("{} t={:.4} ke={:.4e} el={:.4e} su={:.4e} g={:.6e} H={:.8e} it={} res={:.2e} vmax={:.3e}", r.step, r.time, r.kinetic, r.elastic, r.surface, r.gravity, r.total_h, r.solve.iterations, r.solve.relative_residual, r.max_speed);
        }
    }
    println!("{:?}", t.elapsed());
}
