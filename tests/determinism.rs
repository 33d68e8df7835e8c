//! Reductions are deterministic: the same scene run twice with 2 rayon threads and once with 1
//! gives bit-identical energy flows, energies and positions (issue 13).

mod common;
use common::*;
use mphflow::step::SimulationOptions;

/// Two phases in a closed tank with gravity, surface tension and elasticity: 10,000 fluid
/// particles, so a velocity vector (20,000 unknowns) spans several chunks of the CG dot products.
fn tank() -> String {
    format!(
        r#"
dim = 2
spacing = 0.01
dt = 1e-3
end_time = 1.0
gravity = [0.0, -9.8]
[domain]
min = [-0.05, -0.05]
max = [1.05, 1.05]
{TWO_PHASE}
[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 1.0e-1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
geometry = {{ shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0] }}
[[region]]
phase = "heavy"
geometry = {{ shape = "box", min = [0.0, 0.0], max = [1.0, 1.0] }}
velocity = [0.3, 0.1]
[[region]]
phase = "light"
geometry = {{ shape = "circle", center = [0.4, 0.35], radius = 0.2 }}
"#
    )
}

/// Every reduced number of 20 steps, as bits: per step the step's and the summed flows, the
/// energies and momenta; at the end the positions and velocities.
fn run_bits(threads: usize) -> Vec<u64> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut sim = sim::<2>(scene(&tank()), 1e-8, SimulationOptions::default());
        assert!(sim.effects.surface_tension && sim.effects.gravity && sim.effects.walls);
        assert_eq!(sim.particles.n_fluid, 10000);
        let mut bits = vec![];
        for _ in 0..20 {
            let r = sim.step().unwrap();
            assert!(r.solve.converged && r.solve.iterations > 1);
            for f in [&r.step_flows, &r.flows] {
                bits.extend([f.viscous, f.bulk, f.damping, f.wall_work, f.residual_work]);
            }
            bits.extend([r.kinetic, r.elastic, r.surface, r.gravity, r.total_h]);
            bits.extend([r.max_speed, r.solve.relative_residual]);
            bits.extend(r.momentum);
        }
        let f = &sim.energy_flows;
        assert!(f.viscous > 0.0 && f.bulk > 0.0 && f.damping > 0.0 && f.residual_work != 0.0);
        bits.extend([f.viscous, f.bulk, f.damping, f.residual_work]);
        let p = &sim.particles;
        bits.extend(p.x.iter().chain(&p.u).flat_map(|v| v.iter().copied()));
        bits.into_iter().map(f64::to_bits).collect()
    })
}

/// Index and values of the first difference, for the failure message.
fn first_difference(a: &[u64], b: &[u64]) -> Option<(usize, f64, f64)> {
    a.iter()
        .zip(b)
        .position(|(x, y)| x != y)
        .map(|i| (i, f64::from_bits(a[i]), f64::from_bits(b[i])))
}

#[test]
fn reductions_are_bit_identical_across_runs_and_thread_counts() {
    let two = run_bits(2);
    let again = run_bits(2);
    let one = run_bits(1);
    assert_eq!(two.len(), again.len());
    assert_eq!(two.len(), one.len());
    assert_eq!(
        first_difference(&two, &again),
        None,
        "two runs with 2 threads differ (index, run 1, run 2)"
    );
    assert_eq!(
        first_difference(&two, &one),
        None,
        "2 threads and 1 thread differ (index, 2 threads, 1 thread)"
    );
}
