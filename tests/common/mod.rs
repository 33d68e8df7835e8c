//! Shared helpers for the integration tests.
#![allow(dead_code)]

use mphflow::scene::Scene;
use mphflow::simulation::{Simulation, SimulationOptions};
use mphflow::solver::{NativeCg, Preconditioner, SolverSettings};
use std::path::Path;
use std::process::Command;

/// Parses a scene from TOML text (panics with the scene error).
pub fn scene(text: &str) -> Scene {
    Scene::from_toml_str(text, "<test scene>", &[]).unwrap_or_else(|e| panic!("{e}"))
}

/// A simulation with the native block-Jacobi CG at the given tolerance.
pub fn sim<const D: usize>(scene: Scene, rtol: f64, options: SimulationOptions) -> Simulation<D> {
    let solver = NativeCg::new(
        SolverSettings {
            rtol,
            max_iterations: 20_000,
        },
        Preconditioner::BlockJacobi,
    );
    Simulation::<D>::new(scene, Box::new(solver), options)
}

/// Deterministic pseudo-random numbers in [0, 1).
pub fn pseudo_random(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15).wrapping_add(1);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        })
        .collect()
}

/// Two-phase material block (liquid and gas, seed Table 1 style but milder for small tests).
pub const TWO_PHASE: &str = r#"
[[phase]]
name = "heavy"
density = 1000.0
shear_viscosity = 1.0e-1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
surface_tension = 0.5

[[phase]]
name = "light"
density = 1.0
shear_viscosity = 1.0e-2
bulk_modulus = 1.0e3
bulk_viscosity = 1.0e1
surface_tension = 0.0
"#;

/// Runs the `mphflow` binary; returns (success, stdout, stderr). Fails the test on a panic.
pub fn run_mphflow(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_mphflow"))
        .args(args)
        .output()
        .expect("run mphflow");
    assert_ne!(out.status.code(), Some(101), "mphflow panicked: {args:?}");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Writes `text` to `dir/name`; returns the path as a string.
pub fn write_scene(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}
