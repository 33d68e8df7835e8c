//! The CI-sized stability matrix (`mphflow stability --quick`): the rising-bubble base scene at
//! spacing 0.04, 40 steps per cell, all 15 cells (density ratios 1..10000 × viscosity ratios
//! 1..100) with every backend this build has (native CG, and PETSc with the `petsc` feature).
//!
//! Asserts the three criteria: every cell completes; no cell has a non-finite value or a
//! particle outside the domain; the energy rise max(H − H⁰) stays below 1 % of the peak kinetic
//! energy for every density ratio up to 1000 (src/stability.rs defines each figure). 40 steps
//! cover only the start of the settling transient; the longer run is `mphflow stability`.

use mphflow::commands::stability::{
    default_scene_path, markdown, run_matrix, StabilityOptions, DENSITY_RATIOS,
    ENERGY_CRITERION_MAX_DENSITY_RATIO, ENERGY_RISE_LIMIT, VISCOSITY_RATIOS,
};

mod common;
use common::petsc;

#[test]
fn quick_stability_matrix_meets_the_criteria() {
    let _petsc = petsc();
    let opts = StabilityOptions::quick(default_scene_path());
    let expected_backends = if cfg!(feature = "petsc") { 2 } else { 1 };
    assert_eq!(opts.backends.len(), expected_backends);
    let report = run_matrix(&opts, |c| {
        eprintln!(
            "{:<26} steps {}/{}  max|u|/v_ref {:.4}  dH+/KE {:.3e}  regained {:.3e}  lost {}  non-finite {}  its {:.1}/{}",
            c.label(),
            c.steps_done,
            c.steps,
            c.speed_ratio(),
            c.energy_rise_ratio(),
            c.energy_regained_ratio(),
            c.lost,
            c.non_finite,
            c.iterations_mean,
            c.iterations_max
        )
    })
    .expect("the matrix runs");
    println!("{}", markdown(&report));
    assert_eq!(
        report.cells.len(),
        expected_backends * DENSITY_RATIOS.len() * VISCOSITY_RATIOS.len()
    );
    for c in &report.cells {
        assert!(
            c.completed(),
            "{}: stopped after {} of {} steps: {:?}",
            c.label(),
            c.steps_done,
            c.steps,
            c.error
        );
        assert_eq!(c.non_finite, 0, "{}: non-finite particles", c.label());
        assert!(
            c.max_speed.is_finite() && c.energy_rise.is_finite() && c.peak_kinetic.is_finite(),
            "{}: non-finite figure: max speed {}, energy rise {}, peak KE {}",
            c.label(),
            c.max_speed,
            c.energy_rise,
            c.peak_kinetic
        );
        assert_eq!(c.lost, 0, "{}: particles outside the domain", c.label());
        if c.density_ratio <= ENERGY_CRITERION_MAX_DENSITY_RATIO {
            let e = c.energy_rise_ratio();
            assert!(
                e < ENERGY_RISE_LIMIT,
                "{}: energy rise {e:.3e} of the peak kinetic energy {:.3e} is not below {ENERGY_RISE_LIMIT}",
                c.label(),
                c.peak_kinetic
            );
        }
    }
}
