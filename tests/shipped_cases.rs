//! Every scene shipped in `cases/` loads, passes `mphflow check` without warnings and takes two
//! time steps: finite energy, converged velocity solve. The cases are small enough as shipped
//! (the largest, `cube_collapse_3d`, is 12.6k particles), so no overrides are needed.

use mphflow::scene::Scene;
use mphflow::solver::solver_for_scene;
use mphflow::step::{Simulation, SimulationOptions};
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
            Scene::load(path, &[])
                .is_ok_and(|s| s.solver.backend == mphflow::solver::Backend::Petsc),
            "{name}: shipped scenes default to the PETSc backend"
        );
        let report = mphflow::commands::check::check(&scene);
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

/// A spacing sweep (issue 13): every shipped scene loads at spacings 0.04 to 0.005; where a
/// tank's layers outgrow the domain, the domain grows by whole spacings and `check` says so, and
/// a scene that fits keeps its domain (bubble_rise's particle set is the reference's).
#[test]
fn shipped_cases_load_at_every_sweep_spacing() {
    for file in case_files() {
        let name = file.display().to_string();
        let shipped = Scene::load(&file, &[]).unwrap_or_else(|e| panic!("{e}"));
        for spacing in [0.04, 0.02, 0.01, 0.005] {
            let s = Scene::load(&file, &[format!("spacing={spacing}")])
                .unwrap_or_else(|e| panic!("{name} at spacing {spacing}: {e}"));
            for k in 0..s.dim {
                let moved = (shipped.domain.min[k] - s.domain.min[k]) / spacing;
                assert!(
                    moved > -1e-9 && (moved - moved.round()).abs() < 1e-6,
                    "{name}: the lattice moved on axis {k} ({moved} spacings)"
                );
            }
            assert_eq!(s.notes.is_empty(), s.domain == shipped.domain, "{name}");
        }
    }
    let hydrostatic = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases/hydrostatic.toml");
    let s = Scene::load(&hydrostatic, &["spacing=0.04".into()]).unwrap();
    assert!((s.domain.min[0] - (-0.16)).abs() < 1e-12, "{:?}", s.domain);
    let report = mphflow::commands::check::check(&s);
    assert!(
        report.text.contains("note: [domain] grown"),
        "{}",
        report.text
    );
    let bubble = Path::new(env!("CARGO_MANIFEST_DIR")).join("cases/bubble_rise.toml");
    let s = Scene::load(&bubble, &[]).unwrap();
    assert!(s.notes.is_empty());
    assert_eq!(s.domain.min, [-0.16, -0.16]);
}
