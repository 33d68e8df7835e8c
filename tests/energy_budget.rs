//! The energy budget closes (method.md §7, exact discrete balance): for κ = σ = 0,
//! `energy_budget = H^n + Σ (viscous + bulk dissipation + damping - wall work)` is constant up
//! to the summed solver-residual term `Δt V r·U`, with fixed walls and gravity and with
//! translating and rotating walls.

mod common;
use common::*;
use mphflow::diagnostics::StepRecord;
use mphflow::step::SimulationOptions;
use mphflow::system::{pairwise_energy_flows, EnergyFlows};

/// Tight solver tolerance, so the residual term is far below the dissipation.
const RTOL: f64 = 1e-12;

const MATERIALS: &str = r#"
[[phase]]
name = "heavy"
density = 1000.0
shear_viscosity = 0.5
bulk_viscosity = 2.0e4
[[phase]]
name = "light"
density = 10.0
shear_viscosity = 0.05
bulk_viscosity = 2.0e2
"#;

/// How well the budget of one run closed.
#[derive(Debug)]
struct Closure {
    /// Largest `|budget(t) - budget(first row)|`.
    drift: f64,
    /// Largest `|drift(t) + residual_work(t)|`: what is left once the residual term is counted.
    drift_after_residual: f64,
    /// Largest drift when the wall work is left out of the budget.
    drift_without_wall_work: f64,
    /// Summed `|Δt V r·U|` over the run.
    residual_abs: f64,
    /// Energy scale: largest `kinetic + |gravity| + flows`.
    scale: f64,
    /// Dissipated energy `viscous + bulk + damping` over the run.
    dissipated: f64,
    /// Wall work over the run.
    wall_work: f64,
    /// Largest difference between a step's flows and their pair-sum evaluation (relative, see
    /// [`mismatch`]).
    pairwise_mismatch: f64,
}

/// Runs `steps` steps and checks, at every row, `|budget(t) - budget(0)| <= Σ|residual term| +
/// 1e-10 scale` (method.md §7: H changes only by the listed flows, the residual term and 𝓡 = 0).
fn closure<const D: usize>(text: &str, steps: usize) -> Closure {
    let mut sim = sim::<D>(scene(text), RTOL, SimulationOptions::default());
    assert!(
        !sim.effects.surface_tension && !sim.effects.elasticity,
        "needs κ = σ = 0"
    );
    let mut pairwise_mismatch: f64 = 0.0;
    let records: Vec<StepRecord> = (0..steps)
        .map(|_| {
            let u_old = sim.particles.u.clone();
            let r = sim.step().unwrap();
            // the flows again, from the pair sums of 𝒟 with this step's system and velocities
            let nf = sim.particles.n_fluid;
            let u_new: Vec<f64> = sim.particles.u[..nf]
                .iter()
                .flat_map(|u| u.iter().copied())
                .collect();
            let mut before = sim.particles.clone();
            before.u[..nf].copy_from_slice(&u_old[..nf]);
            let pairwise = pairwise_energy_flows(
                &sim.kernels,
                &sim.neighbors,
                &before,
                &sim.materials,
                sim.masses(),
                &sim.system,
                &u_new,
                sim.scene.dt,
            );
            let floor = rounding_floor(
                &sim.system.matrix,
                &u_new,
                sim.scene.dt * sim.kernels.volume,
            );
            pairwise_mismatch = pairwise_mismatch.max(mismatch(&r.step_flows, &pairwise, floor));
            r
        })
        .collect();
    let first = &records[0];
    assert_eq!(first.flows, Default::default(), "row 1 pairs with H^0");
    let scale = records
        .iter()
        .map(|r| {
            r.kinetic
                + r.gravity.abs()
                + r.flows.viscous
                + r.flows.bulk
                + r.flows.damping
                + r.flows.wall_work.abs()
        })
        .fold(0.0, f64::max);
    let mut c = Closure {
        drift: 0.0,
        drift_after_residual: 0.0,
        drift_without_wall_work: 0.0,
        residual_abs: 0.0,
        scale,
        dissipated: 0.0,
        wall_work: 0.0,
        pairwise_mismatch,
    };
    for (prev, r) in records.iter().zip(&records[1..]) {
        // the previous step's flows are the ones this row's budget adds
        c.residual_abs += prev.step_flows.residual_work.abs();
        let drift = r.energy_budget() - first.energy_budget();
        assert!(
            drift.abs() <= c.residual_abs + 1e-10 * scale,
            "step {}: budget drifted by {drift:e}, residual bound {:e}",
            r.step,
            c.residual_abs
        );
        c.drift = c.drift.max(drift.abs());
        c.drift_after_residual = c
            .drift_after_residual
            .max((drift + r.flows.residual_work).abs());
        c.drift_without_wall_work = c
            .drift_without_wall_work
            .max((drift + r.flows.wall_work).abs());
    }
    let last = records.last().unwrap();
    c.dissipated = last.flows.viscous + last.flows.bulk + last.flows.damping;
    c.wall_work = last.flows.wall_work;
    eprintln!("{c:#?}");
    c
}

/// `Δt V Σ |U_r| |A_rc| |U_c|`: the rounding of the assembled entries of `A` moves `Δt V UᵀAU`
/// by about `ε` times this. The λ blocks are large and cancel for smooth `U`, so this can be
/// far above the dissipation itself.
fn rounding_floor(a: &mphflow::system::BlockCsr, u: &[f64], dtv: f64) -> f64 {
    let bs = a.bs;
    let mut sum = 0.0;
    for i in 0..a.block_rows() {
        for p in a.row_ptr[i]..a.row_ptr[i + 1] {
            let j = a.col_idx[p] as usize;
            for r in 0..bs {
                for c in 0..bs {
                    sum +=
                        (a.values[p * bs * bs + r * bs + c] * u[i * bs + r] * u[j * bs + c]).abs();
                }
            }
        }
    }
    dtv * sum
}

/// Largest component difference of two flows, relative to their dissipation and wall work plus
/// the [`rounding_floor`] of the assembled matrix (the flows use the matrix the solver saw; the
/// pair sums of 𝒟 use exact coefficients).
fn mismatch(a: &EnergyFlows, b: &EnergyFlows, floor: f64) -> f64 {
    let scale = b.viscous + b.bulk + b.damping + b.wall_work.abs() + floor;
    [
        a.viscous - b.viscous,
        a.bulk - b.bulk,
        a.damping - b.damping,
        a.wall_work - b.wall_work,
        a.residual_work - b.residual_work,
    ]
    .iter()
    .map(|d| d.abs() / scale)
    .fold(0.0, f64::max)
}

/// The common closure assertions: tight, and much tighter than the dissipated energy.
fn assert_closes(c: &Closure) {
    assert!(
        c.dissipated > 1e-3 * c.scale,
        "too little dissipation to test: {c:?}"
    );
    assert!(
        c.drift <= 1e-3 * c.dissipated.min(c.scale),
        "closure error {:e} is not small against the dissipated {:e}",
        c.drift,
        c.dissipated
    );
    // the flows from the assembled matrix are the dissipation function's (method.md §7)
    assert!(c.pairwise_mismatch <= 1e-11, "{c:?}");
    // once the residual term is counted too, only rounding is left (method.md §7 is exact)
    assert!(c.drift_after_residual <= 1e-12 * c.scale, "{c:?}");
}

/// (a) Fixed walls, gravity, two phases: no wall work, dissipation and damping balance H.
#[test]
fn budget_closes_with_fixed_walls_and_gravity() {
    let text = format!(
        r#"
dim = 2
spacing = 0.05
dt = 1e-3
end_time = 1.0
gravity = [0.0, -9.8]
[domain]
min = [-0.25, -0.25]
max = [1.25, 1.25]
{MATERIALS}
[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 0.5
bulk_viscosity = 2.0e4
geometry = {{ shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0], open = ["+y"] }}
[[region]]
phase = "heavy"
geometry = {{ shape = "box", min = [0.0, 0.0], max = [0.5, 0.8] }}
velocity = [0.5, 0.2]
[[region]]
phase = "light"
geometry = {{ shape = "circle", center = [0.25, 0.3], radius = 0.12 }}
"#
    );
    let c = closure::<2>(&text, 150);
    assert_closes(&c);
    assert_eq!(c.wall_work, 0.0, "stationary walls do no work");
}

/// (b) A periodic Couette channel, top wall translating, no gravity: the wall work feeds the
/// dissipation, and without it the budget does not close.
#[test]
fn budget_closes_with_a_translating_wall() {
    let text = format!(
        r#"
dim = 2
spacing = 0.05
dt = 1e-3
end_time = 1.0
[domain]
min = [0.0, -0.3]
max = [1.0, 1.0]
periodic = [true, false]
{MATERIALS}
[[wall]]
name = "floor"
density = 1000.0
shear_viscosity = 0.5
bulk_viscosity = 2.0e4
geometry = {{ shape = "box", min = [0.0, -0.25], max = [1.0, 0.0] }}
[[wall]]
name = "lid"
density = 1000.0
shear_viscosity = 0.5
bulk_viscosity = 2.0e4
geometry = {{ shape = "box", min = [0.0, 0.5], max = [1.0, 0.75] }}
velocity = [1.0, 0.0]
[[region]]
phase = "heavy"
geometry = {{ shape = "box", min = [0.0, 0.0], max = [1.0, 0.5] }}
[[region]]
phase = "light"
geometry = {{ shape = "box", min = [0.0, 0.3], max = [1.0, 0.5] }}
"#
    );
    let c = closure::<2>(&text, 150);
    assert_closes(&c);
    assert!(c.wall_work > 0.0, "the lid drives the fluid: {c:?}");
    assert!(
        c.drift_without_wall_work > 1e3 * (c.residual_abs + 1e-10 * c.scale),
        "leaving out the wall work must break closure: {c:?}"
    );
}

fn rotating_tank(wall_shear_viscosity: f64) -> String {
    format!(
        r#"
dim = 2
spacing = 0.05
dt = 1e-3
end_time = 1.0
[domain]
min = [-0.6, -0.6]
max = [1.2, 1.2]
{MATERIALS}
[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = {wall_shear_viscosity}
bulk_viscosity = 2.0e4
geometry = {{ shape = "tank", min = [0.0, 0.0], max = [0.6, 0.6] }}
angular_velocity = [3.0]
center = [0.3, 0.3]
[[region]]
phase = "heavy"
geometry = {{ shape = "box", min = [0.0, 0.0], max = [0.6, 0.6] }}
[[region]]
phase = "light"
geometry = {{ shape = "circle", center = [0.3, 0.3], radius = 0.12 }}
"#
    )
}

/// (b) A rotating square tank spinning up the fluid inside, no gravity: shear and bulk
/// (pressure) wall terms both do work; with a free-slip tank (μ_wall = 0) only the bulk term
/// does, through the corners pushing the fluid.
#[test]
fn budget_closes_with_a_rotating_tank() {
    for wall_shear_viscosity in [0.5, 0.0] {
        let c = closure::<2>(&rotating_tank(wall_shear_viscosity), 150);
        assert_closes(&c);
        assert!(c.wall_work > 0.0, "the tank spins the fluid up: {c:?}");
        assert!(
            c.drift_without_wall_work > 1e3 * (c.residual_abs + 1e-10 * c.scale),
            "μ_wall = {wall_shear_viscosity}: leaving out the wall work must break closure: {c:?}"
        );
    }
}

/// The rotating tank with the isotropic divergence of the bulk term: the walls' λ forces act
/// through `L_k C` while the elastic ones keep the plain `C`, and the energy flows measure the
/// same `D̃`; the budget closes only if all three agree.
#[test]
fn budget_closes_with_a_rotating_tank_and_the_isotropic_divergence() {
    let text = format!(
        "{}[kernel]\ndivergence = \"isotropic\"\n",
        rotating_tank(0.5)
    );
    let c = closure::<2>(&text, 150);
    assert_closes(&c);
    assert!(c.wall_work > 0.0, "the tank spins the fluid up: {c:?}");
}

/// The 3D code path: a periodic Couette box with a lid translating obliquely, and gravity. The
/// periodic width (8 l) exceeds 2 R_max, so every pair has one minimum image.
#[test]
fn budget_closes_in_3d_with_a_translating_wall_and_gravity() {
    budget_in_3d("");
}

/// The same with the isotropic divergence (its 3D metric path).
#[test]
fn budget_closes_in_3d_with_the_isotropic_divergence() {
    budget_in_3d("[kernel]\ndivergence = \"isotropic\"\n");
}

fn budget_in_3d(kernel: &str) {
    let text = format!(
        r#"
dim = 3
spacing = 0.1
dt = 1e-3
end_time = 1.0
gravity = [0.0, -9.8, 0.0]
[domain]
min = [0.0, -0.5, 0.0]
max = [0.8, 1.0, 0.8]
periodic = [true, false, true]
{MATERIALS}
[[wall]]
name = "floor"
density = 1000.0
shear_viscosity = 0.5
bulk_viscosity = 2.0e4
geometry = {{ shape = "box", min = [0.0, -0.4, 0.0], max = [0.8, 0.0, 0.8] }}
[[wall]]
name = "lid"
density = 1000.0
shear_viscosity = 0.5
bulk_viscosity = 2.0e4
geometry = {{ shape = "box", min = [0.0, 0.5, 0.0], max = [0.8, 0.9, 0.8] }}
velocity = [1.0, 0.0, 0.5]
[[region]]
phase = "heavy"
geometry = {{ shape = "box", min = [0.0, 0.0, 0.0], max = [0.8, 0.5, 0.8] }}
[[region]]
phase = "light"
geometry = {{ shape = "box", min = [0.0, 0.3, 0.0], max = [0.8, 0.5, 0.8] }}
{kernel}"#
    );
    let c = closure::<3>(&text, 50);
    assert_closes(&c);
    assert!(c.wall_work > 0.0, "{c:?}");
    assert!(
        c.drift_without_wall_work > 1e3 * (c.residual_abs + 1e-10 * c.scale),
        "{c:?}"
    );
}
