//! Energy, momentum and angular momentum of the discrete scheme (method.md §7).

mod common;
use common::*;
use mphflow::step::SimulationOptions;

/// With κ = σ = 0 and stationary walls, the staggered energy `H` never increases by more than
/// the solver-residual term `Δt V |r·U|` of method.md §7 (bounded by `Δt V rtol ||b|| ||U||`).
#[test]
fn energy_never_increases_without_elasticity_and_surface_tension() {
    energy_never_increases("");
}

/// The same with the isotropic divergence: the λ term is still a dissipation `½ Σ λ D̃² V`.
#[test]
fn energy_never_increases_with_the_isotropic_divergence() {
    energy_never_increases("[kernel]\ndivergence = \"isotropic\"\n");
}

fn energy_never_increases(kernel: &str) {
    let text = r#"
dim = 2
spacing = 0.05
dt = 1e-3
end_time = 1.0
gravity = [0.0, -9.8]
[domain]
min = [-0.25, -0.25]
max = [1.25, 1.25]
[[phase]]
name = "water"
density = 1000.0
shear_viscosity = 0.5
bulk_viscosity = 2.0e4
[[phase]]
name = "light"
density = 10.0
shear_viscosity = 0.05
bulk_viscosity = 2.0e2
[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 0.5
bulk_viscosity = 2.0e4
geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0], open = ["+y"] }
[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [0.5, 0.8] }
velocity = [0.5, 0.2]
[[region]]
phase = "light"
geometry = { shape = "circle", center = [0.25, 0.3], radius = 0.12 }
"#;
    let text = format!("{text}{kernel}");
    let rtol = 1e-10;
    let mut sim = sim::<2>(scene(&text), rtol, SimulationOptions::default());
    assert!(
        !sim.effects.surface_tension
            && !sim.effects.elasticity
            && sim.effects.gravity
            && sim.effects.walls
    );
    let v = sim.kernels.volume;
    let dt = sim.scene.dt;
    let mut prev: Option<(f64, f64)> = None; // (H, bound for the next difference)
    let mut max_rise: f64 = f64::NEG_INFINITY;
    let mut dissipated = 0.0;
    for _ in 0..200 {
        let r = sim.step().unwrap();
        let b_norm = sim.system.rhs.iter().map(|b| b * b).sum::<f64>().sqrt();
        let u_norm = sim.particles.u[..sim.particles.n_fluid]
            .iter()
            .map(|u| u.norm_squared())
            .sum::<f64>()
            .sqrt();
        let rounding = 1e-13 * (r.gravity.abs() + r.kinetic);
        if let Some((h_prev, bound)) = prev {
            let rise = r.total_h - h_prev;
            assert!(
                rise <= bound + rounding,
                "step {}: H rose by {rise:e} > residual bound {bound:e}",
                r.step
            );
            max_rise = max_rise.max(rise);
            dissipated -= rise;
        }
        prev = Some((r.total_h, dt * v * rtol * b_norm * u_norm));
    }
    assert!(
        dissipated > 0.0,
        "a sloshing viscous fluid must dissipate energy"
    );
    assert!(
        max_rise <= 0.0 || max_rise < 1e-9 * dissipated,
        "largest rise {max_rise:e}"
    );
}

fn periodic_box() -> String {
    format!(
        r#"
dim = 2
spacing = 0.05
dt = 1e-3
end_time = 1.0
[domain]
min = [0.0, 0.0]
max = [1.0, 1.0]
periodic = [true, true]
{TWO_PHASE}
[[region]]
phase = "heavy"
geometry = {{ shape = "box", min = [0.0, 0.0], max = [1.0, 1.0] }}
velocity = [0.4, 0.1]
[[region]]
phase = "heavy"
geometry = {{ shape = "box", min = [0.0, 0.0], max = [0.5, 0.5] }}
velocity = [-0.3, 0.5]
[[region]]
phase = "light"
geometry = {{ shape = "circle", center = [0.6, 0.6], radius = 0.2 }}
velocity = [0.1, -0.4]
[interaction.heavy]
light = 0.0
"#
    )
}

/// A fully periodic box without walls or gravity conserves linear momentum to 1e-10 relative.
#[test]
fn periodic_box_conserves_linear_momentum() {
    periodic_momentum("");
}

/// The same with the Gaussian elastic kernel: its force is pairwise and central too.
#[test]
fn periodic_box_conserves_linear_momentum_with_the_gaussian_elastic_kernel() {
    periodic_momentum("[kernel]\nelastic = \"gaussian\"\nelastic_radius = 5.0\n");
}

#[test]
fn periodic_box_conserves_linear_momentum_with_the_isotropic_divergence() {
    periodic_momentum(
        "[kernel]\nelastic = \"gaussian\"\nelastic_radius = 5.0\ndivergence = \"isotropic\"\n",
    );
}

fn periodic_momentum(kernel: &str) {
    let text = format!("{}{kernel}", periodic_box());
    let mut sim = sim::<2>(scene(&text), 1e-13, SimulationOptions::default());
    assert!(
        sim.effects.periodic_wrap
            && sim.effects.surface_tension
            && !sim.effects.walls
            && !sim.effects.gravity
    );
    let p0 = sim.momentum();
    assert!(p0.norm() > 1.0);
    let mut worst: f64 = 0.0;
    for _ in 0..200 {
        sim.step().unwrap();
        worst = worst.max((sim.momentum() - p0).norm() / p0.norm());
    }
    assert!(worst < 1e-10, "relative momentum drift {worst:e}");
    // the flow really changed: the heavy and light regions exchanged momentum
    assert!(sim.particles.u[0] != sim.particles.u[sim.particles.n_fluid - 1]);
}

/// A free rotating fluid disk without walls conserves angular momentum to 1e-8 relative, with
/// surface tension on (its diffuse-interface force is not central, but torque-free).
#[test]
fn free_rotating_disk_conserves_angular_momentum() {
    rotating_disk("");
}

/// The same with the Gaussian elastic kernel.
#[test]
fn free_rotating_disk_conserves_angular_momentum_with_the_gaussian_elastic_kernel() {
    rotating_disk("[kernel]\nelastic = \"gaussian\"\n");
}

/// The same with the isotropic divergence of the bulk term (`Σ_j L_k g e ⊗ x` is symmetric,
/// so the λ forces exert no torque), alone and with the Gaussian.
#[test]
fn free_rotating_disk_conserves_angular_momentum_with_the_isotropic_divergence() {
    rotating_disk("[kernel]\ndivergence = \"isotropic\"\n");
    rotating_disk("[kernel]\nelastic = \"gaussian\"\ndivergence = \"isotropic\"\n");
}

fn rotating_disk(kernel: &str) {
    let text = r#"
dim = 2
spacing = 0.05
dt = 1e-3
end_time = 1.0
[domain]
min = [-1.0, -1.0]
max = [1.0, 1.0]
[[phase]]
name = "drop"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
surface_tension = 0.5
[[region]]
phase = "drop"
geometry = { shape = "circle", center = [0.1, -0.05], radius = 0.3 }
velocity = [0.05, 0.0]
angular_velocity = [2.0]
"#;
    let text = format!("{text}{kernel}");
    let mut sim = sim::<2>(scene(&text), 1e-12, SimulationOptions::default());
    let l0 = sim.angular_momentum()[0];
    assert!(l0.abs() > 1.0);
    let mut worst: f64 = 0.0;
    for _ in 0..200 {
        sim.step().unwrap();
        worst = worst.max((sim.angular_momentum()[0] - l0).abs() / l0.abs());
    }
    assert!(worst < 1e-8, "relative angular momentum drift {worst:e}");
}

/// A body force on one phase of the periodic box: the momentum grows by exactly the impulse
/// `Δt Σ V f` per step (the pair forces and the implicit solve conserve it), and only that
/// phase is pushed.
#[test]
fn a_body_force_adds_exactly_its_impulse_to_the_momentum() {
    let f = mphflow::Vector::<2>::new(3.0, -2.0);
    let text = periodic_box().replace(
        "name = \"light\"\n",
        "name = \"light\"\nbody_force = [3.0, -2.0]\n",
    );
    let mut sim = sim::<2>(scene(&text), 1e-13, SimulationOptions::default());
    assert!(sim.effects.body_force && !sim.effects.gravity);
    let light = sim
        .materials
        .names
        .iter()
        .position(|n| n == "light")
        .unwrap() as u16;
    let n_light = sim.particles.type_id[..sim.particles.n_fluid]
        .iter()
        .filter(|t| **t == light)
        .count();
    assert!(n_light > 10);
    let impulse = sim.scene.dt * n_light as f64 * sim.kernels.volume * f;
    let p0 = sim.momentum();
    let steps = 100;
    for _ in 0..steps {
        sim.step().unwrap();
    }
    let gained = sim.momentum() - p0;
    let expected = steps as f64 * impulse;
    let err = (gained - expected).norm() / expected.norm();
    assert!(
        err < 1e-6,
        "momentum gained {gained:?}, impulse {expected:?} ({err:e})"
    );
}
