//! The shipped rising-bubble case (density ratio 1000, σ = 5 N/m on the liquid) stays stable:
//! no non-finite value, every particle inside the tank, no particle faster than 10 m/s (about
//! 20 times the expected rise speed: scattering would break this), and an origin-independent
//! energy bound `H(t) - H(0) <= 0.01 max_t E_kin`.

use mphflow::scene::Scene;
use mphflow::solver::{NativeCg, Preconditioner, SolverSettings};
use mphflow::step::{Simulation, SimulationOptions};
use std::path::Path;

fn run_bubble_rise(spacing: f64, steps: usize) {
    let overrides = [
        format!("spacing={spacing}"),
        "solver.backend=\"native\"".to_string(),
    ];
    let scene = Scene::load(
        Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/cases/bubble_rise.toml"
        )),
        &overrides,
    )
    .unwrap();
    assert_eq!(scene.phases[0].density / scene.phases[1].density, 1000.0);
    let solver = NativeCg::new(
        SolverSettings {
            rtol: scene.solver.rtol,
            max_iterations: 20_000,
        },
        Preconditioner::BlockJacobi,
    );
    let mut sim = Simulation::<2>::new(scene, Box::new(solver), SimulationOptions::default());
    let nf = sim.particles.n_fluid;
    let mut h0 = None;
    let mut max_kinetic: f64 = 0.0;
    let mut worst_h: f64 = f64::NEG_INFINITY;
    let mut max_speed: f64 = 0.0;
    for _ in 0..steps {
        let r = sim.step().unwrap_or_else(|e| panic!("{e}"));
        for v in [
            r.kinetic,
            r.elastic,
            r.surface,
            r.gravity,
            r.total_h,
            r.max_speed,
        ] {
            assert!(
                v.is_finite(),
                "step {}: non-finite diagnostics {r:?}",
                r.step
            );
        }
        let h0 = *h0.get_or_insert(r.total_h);
        max_kinetic = max_kinetic.max(r.kinetic);
        worst_h = worst_h.max(r.total_h - h0);
        max_speed = max_speed.max(r.max_speed);
        assert!(
            r.max_speed < 10.0,
            "step {}: a particle moves at {} m/s",
            r.step,
            r.max_speed
        );
        for (i, x) in sim.particles.x[..nf].iter().enumerate() {
            assert!(
                x.iter().all(|c| c.is_finite()),
                "step {}: particle {i} non-finite",
                r.step
            );
            assert!(
                (0.0..=1.0).contains(&x[0]) && (0.0..=2.0).contains(&x[1]),
                "step {}: fluid particle {i} outside the tank at {x:?}",
                r.step
            );
        }
    }
    assert!(max_kinetic > 0.0, "the bubble must start to rise");
    assert!(
        worst_h <= 0.01 * max_kinetic,
        "H(t) - H(0) reached {worst_h:e} > 0.01 max KE = {:e}",
        0.01 * max_kinetic
    );
    // the gas has risen: its centroid moved up
    let gas: Vec<_> = (0..nf).filter(|&i| sim.particles.type_id[i] == 1).collect();
    let yc = gas
        .iter()
        .map(|&i| sim.particles.x_unwrapped[i][1])
        .sum::<f64>()
        / gas.len() as f64;
    assert!(yc > 0.5, "gas centroid at {yc}, started at 0.5");
    eprintln!("spacing {spacing}: {steps} steps, max speed {max_speed:.3} m/s, max KE {max_kinetic:.3e}, max H rise {worst_h:.3e}, gas centroid {yc:.4}");
}

/// 1,000 steps (0.1 s) at spacing 0.04.
#[test]
fn bubble_rise_coarse_1000_steps_is_stable() {
    run_bubble_rise(0.04, 1000);
}

/// 1,000 steps at the shipped spacing 0.02 (long: `cargo test --release -- --ignored`).
#[test]
#[ignore = "long physics run (several minutes)"]
fn bubble_rise_shipped_1000_steps_is_stable() {
    run_bubble_rise(0.02, 1000);
}
