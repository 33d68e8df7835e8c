//! The repulsive core (`kernel.core`, issue 14): a stiff head-on collision of two particles,
//! with a time step at which the core's force alone, explicit, would be unstable.

mod common;
use common::*;
use mphflow::step::SimulationOptions;

/// Two particles 0.2 apart meet at 0.5 m/s with a small transverse velocity; the only forces
/// are the core's (no gravity, μ = λ = 0, and `ε⁺ = 0` for two lone particles). Under the
/// core's linearised-implicit damping the staggered energy `H^n = ½ m |u^n|² + U_c(x^{n+1})`
/// (the diagnostics' `total_h`, method.md §7) never rises, the particles
/// never pass through each other, and momentum and angular momentum are conserved (the core's
/// force is pairwise and central). Returns (closest distance / r_c, peak `U_c` / `H⁰`, final
/// relative normal speed / initial, `K Δt² / m`).
fn collision(bulk_modulus: f64) -> (f64, f64, f64, f64) {
    let text = format!(
        r#"
dim = 2
spacing = 0.1
dt = 1e-2
end_time = 1.0
[domain]
min = [-1.0, -1.0]
max = [2.0, 2.0]
[[phase]]
name = "p"
density = 1000.0
bulk_modulus = {bulk_modulus}
[[region]]
phase = "p"
geometry = {{ shape = "circle", center = [0.45, 0.55], radius = 0.03 }}
velocity = [0.25, 0.01]
[[region]]
phase = "p"
geometry = {{ shape = "circle", center = [0.65, 0.55], radius = 0.03 }}
velocity = [-0.25, 0.0]
[kernel]
core = 1.0
"#
    );
    let mut sim = sim::<2>(scene(&text), 1e-13, SimulationOptions::default());
    assert_eq!(sim.particles.n_fluid, 2);
    assert!(sim.effects.repulsive_core && !sim.effects.viscosity && !sim.effects.gravity);
    let (m, v, r_c) = (sim.masses()[0], sim.kernels.volume, sim.kernels.r_core);
    let k_dt2_m = bulk_modulus * v / (r_c * r_c) * sim.scene.dt.powi(2) / m;
    type Sim = mphflow::step::Simulation<2>;
    let normal_speed = |s: &Sim| {
        let dx = s.particles.x[1] - s.particles.x[0];
        (s.particles.u[1] - s.particles.u[0]).dot(&dx) / dx.norm()
    };
    let (p0, l0, w0) = (
        sim.momentum(),
        sim.angular_momentum()[0],
        normal_speed(&sim),
    );
    let h0 = sim.kinetic_energy();
    let (mut closest, mut h_prev, mut peak): (f64, f64, f64) = (1.0, h0, 0.0);
    for _ in 0..120 {
        let hn = sim.step().unwrap().total_h;
        assert!(
            hn <= h_prev + 1e-9 * h0,
            "κ = {bulk_modulus}, step {}: H rose from {h_prev} to {hn}",
            sim.step
        );
        h_prev = hn;
        closest = closest.min((sim.particles.x[1] - sim.particles.x[0]).norm());
        peak = peak.max(sim.elastic_energy());
        assert!((sim.momentum() - p0).norm() < 1e-9 * m, "momentum drifted");
        let dl = (sim.angular_momentum()[0] - l0).abs();
        assert!(dl < 1e-9 * l0.abs(), "angular momentum drifted by {dl:e}");
    }
    assert!(
        closest > 0.5 * r_c,
        "κ = {bulk_modulus}: passed to {closest}"
    );
    // what H lost went into the core's damping, reported as numerical damping, not viscosity
    assert!(sim.energy_flows.damping > 0.0 && sim.energy_flows.viscous.abs() < 1e-12 * h0);
    (closest / r_c, peak / h0, normal_speed(&sim) / w0, k_dt2_m)
}

/// A stiff core, `K Δt² = 18 m`, far past the explicit limit `4 m` of its force alone: the
/// damping stops the pair at the core's edge, and nothing is gained.
#[test]
fn a_stiff_collision_stops_without_gaining_energy() {
    let (closest, _, rebound, k_dt2_m) = collision(1.0e6);
    assert!(k_dt2_m > 4.0, "{k_dt2_m}");
    assert!(closest < 1.2 && rebound.abs() < 0.5, "{closest} {rebound}");
}

/// A softer core, `K Δt² ≈ 0.09 m`: the pair enters it, stores part of its energy in `U_c` and
/// bounces apart, without gaining energy on the way in or out.
#[test]
fn a_soft_collision_bounces_without_gaining_energy() {
    let (closest, peak, rebound, k_dt2_m) = collision(5.0e3);
    assert!(k_dt2_m < 0.1, "{k_dt2_m}");
    eprintln!("soft: closest {closest} peak {peak} rebound {rebound}");
    assert!(closest < 1.0 && peak > 0.05, "{closest} {peak}");
    assert!(rebound < -0.1, "they must part again: {rebound}");
}
