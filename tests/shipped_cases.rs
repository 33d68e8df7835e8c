//! Every scene shipped in `cases/` loads, passes `mphflow check` without warnings and takes two
//! time steps: finite energy, converged velocity solve. The cases are small enough as shipped
//! (the largest, `cube_collapse_3d`, is 12.6k particles), so no overrides are needed.

use mphflow::scene::Scene;
use mphflow::simulation::{Simulation, SimulationOptions};
use mphflow::solver::solver_for_scene;
use std::path::{Path, PathBuf};

const STEPS: usize = 2;

fn case_files() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("cannot list {}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    files
}

fn step_case<const D: usize>(name: &str, scene: Scene) {
    let solver = solver_for_scene(&scene.solver, &[])
        .unwrap_or_else(|e| panic!("{name}: no solver for [solver]: {e}"));
    let mut sim = Simulation::<D>::new(scene, solver, SimulationOptions::default());
    for _ in 0..STEPS {
        let r = sim
            .step()
            .unwrap_or_else(|e| panic!("{name}: step failed: {e}"));
        assert!(
            r.total_h.is_finite(),
            "{name}: step {}: total_h = {}",
            r.step,
            r.total_h
        );
        assert!(
            r.solve.converged,
            "{name}: step {}: solve did not converge: {:?}",
            r.step, r.solve
        );
        assert!(
            r.max_speed.is_finite(),
            "{name}: step {}: max_speed = {}",
            r.step,
            r.max_speed
        );
    }
}

#[test]
fn shipped_cases_load_check_clean_and_step() {
    let files = case_files();
    for expected in [
        "bubble_rise.toml",
        "bubble_shear.toml",
        "hydrostatic.toml",
        "dam_break.toml",
        "hysing_case1.toml",
        "hysing_case2.toml",
        "cube_collapse_3d.toml",
    ] {
        assert!(
            files
                .iter()
                .any(|f| f.file_name().is_some_and(|n| n == expected)),
            "cases/{expected} is missing"
        );
    }
    for path in &files {
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        let t0 = std::time::Instant::now();
        // the native CG keeps this test fast and independent of the `petsc` feature
        let scene = Scene::load(path, &["solver.backend=\"native\"".into()])
            .unwrap_or_else(|e| panic!("{name}: Scene::load failed: {e}"));
        assert!(
            Scene::load(path, &[]).is_ok_and(|s| s.solver.backend == "petsc"),
            "{name}: shipped scenes default to the PETSc backend"
        );
        let report = mphflow::check::check(&scene);
        assert!(
            report.warnings.is_empty(),
            "{name}: `mphflow check` warns:\n{}",
            report.warnings.join("\n")
        );
        match scene.dim {
            2 => step_case::<2>(&name, scene),
            3 => step_case::<3>(&name, scene),
            d => panic!("{name}: dim = {d}"),
        }
        eprintln!("{name}: {STEPS} steps in {:.2?}", t0.elapsed());
    }
}
