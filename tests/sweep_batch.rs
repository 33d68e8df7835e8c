//! `mphflow batch` and `mphflow sweep` through the binary, on tiny scenes (a few steps each).

use std::path::Path;

mod common;

/// Water with a gas bubble in a small open tank; 0.1 spacing: a few dozen particles.
const TINY: &str = r#"dim = 2
spacing = 0.1
dt = 1e-3
end_time = 0.005
gravity = [0.0, -9.8]

[domain]
min = [-0.4, -0.4]
max = [1.4, 1.4]

[[phase]]
name = "water"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3

[[phase]]
name = "gas"
density = 1.0
shear_viscosity = 1.0e-3
bulk_modulus = 1.0e3
bulk_viscosity = 10.0

[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0], open = ["+y"] }

[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [1.0, 0.8] }

[[region]]
phase = "gas"
geometry = { shape = "circle", center = [0.5, 0.35], radius = 0.2 }

[output]
interval = 0.0

[solver]
backend = "native"
"#;

/// Runs the binary; returns (success, stderr).
fn mphflow(args: &[&str]) -> (bool, String) {
    let (ok, _, err) = common::run_mphflow(args);
    (ok, err)
}

fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let header = r.headers().unwrap().iter().map(String::from).collect();
    let rows = r
        .records()
        .map(|x| x.unwrap().iter().map(String::from).collect())
        .collect();
    (header, rows)
}

fn col(header: &[String], name: &str) -> usize {
    header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"))
}

#[test]
fn batch_runs_every_scene_and_reports_the_failed_one() {
    let dir = tempfile::tempdir().unwrap();
    let scenes = dir.path().join("scenes");
    std::fs::create_dir(&scenes).unwrap();
    std::fs::write(scenes.join("good.toml"), TINY).unwrap();
    std::fs::write(
        scenes.join("broken.toml"),
        TINY.replace("dt = 1e-3", "dt = 1e-3\ntime_step = 2"),
    )
    .unwrap();
    std::fs::write(scenes.join("notes.txt"), "not a scene").unwrap();
    let out = dir.path().join("out");
    let (ok, err) = mphflow(&[
        "batch",
        scenes.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--jobs",
        "2",
    ]);
    assert!(!ok, "a failed scene must fail the batch: {err}");
    assert!(err.contains("1 of 2 scenes failed"), "{err}");
    // one line per finished scene
    assert!(err.contains("good") && err.contains("FAILED"), "{err}");

    let (h, rows) = read_csv(&out.join("summary.csv"));
    assert_eq!(rows.len(), 2, "{rows:?}");
    let (scene, status, reason) = (col(&h, "scene"), col(&h, "status"), col(&h, "reason"));
    // folder expansion is sorted: broken before good
    assert_eq!(rows[0][scene], "broken");
    assert_eq!(rows[0][status], "failed");
    assert!(rows[0][reason].contains("time_step"), "{:?}", rows[0]);
    assert_eq!(rows[1][scene], "good");
    assert_eq!(rows[1][status], "ok");
    assert_eq!(rows[1][reason], "");
    assert_eq!(rows[1][col(&h, "steps")], "5");
    let t: f64 = rows[1][col(&h, "simulated_time")].parse().unwrap();
    assert!((t - 0.005).abs() < 1e-9);
    let its_max: usize = rows[1][col(&h, "iterations_max")].parse().unwrap();
    assert!(its_max > 0);
    let h_final: f64 = rows[1][col(&h, "final_total_h")].parse().unwrap();
    assert!(h_final.is_finite());

    let md = std::fs::read_to_string(out.join("summary.md")).unwrap();
    assert!(
        md.contains("1 ok, 1 failed") && md.contains("time_step"),
        "{md}"
    );
    let good = out.join("good");
    for f in [
        "scene.resolved.toml",
        "diagnostics.csv",
        "frames.pvd",
        "timings.txt",
        "frame_000000.vtu",
        "frame_000005.vtu",
    ] {
        assert!(good.join(f).is_file(), "missing {f} in the good run");
    }
    assert!(out.join("broken.log").is_file());

    // a rerun into the batch folder is refused, and --force reruns every scene into it
    let rows_of = |run: &Path| {
        std::fs::read_to_string(run.join("diagnostics.csv"))
            .unwrap()
            .lines()
            .count()
    };
    let good_scene = scenes.join("good.toml");
    let args = |extra: &[&'static str]| {
        let mut a = vec![
            "batch".to_string(),
            good_scene.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--set".into(),
            "end_time=0.003".into(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        a
    };
    let a = args(&[]);
    let (ok, err) = mphflow(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!ok && err.contains("--force"), "{err}");
    assert_eq!(rows_of(&good), 6, "the refused batch changed a run");
    let a = args(&["--force"]);
    let (ok, err) = mphflow(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{err}");
    assert_eq!(
        rows_of(&good),
        4,
        "--force reran the scene (header + 3 steps)"
    );
}

#[test]
fn sweep_over_spacing_and_dt_finds_the_reference_and_the_pareto_front() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("tiny.toml");
    std::fs::write(&scene, TINY).unwrap();
    let out = dir.path().join("sweep");
    let (ok, err) = mphflow(&[
        "sweep",
        scene.to_str().unwrap(),
        "--vary",
        "spacing=0.1,0.05",
        "--vary",
        "dt=1e-3,5e-4",
        "--vary",
        "strategy=native",
        "--set",
        "end_time=0.003",
        "--out",
        out.to_str().unwrap(),
        "--jobs",
        "2",
    ]);
    assert!(ok, "{err}");
    let (h, rows) = read_csv(&out.join("sweep.csv"));
    assert_eq!(rows.len(), 4, "2 x 2 x 1 runs");
    let get = |r: &Vec<String>, c: &str| r[col(&h, c)].clone();
    assert!(rows.iter().all(|r| get(r, "status") == "ok"));
    assert!(rows.iter().all(|r| get(r, "strategy") == "native"));
    let refs: Vec<&Vec<String>> = rows
        .iter()
        .filter(|r| get(r, "reference") == "true")
        .collect();
    assert_eq!(refs.len(), 1);
    assert_eq!(get(refs[0], "spacing"), "0.05");
    assert_eq!(get(refs[0], "dt"), "5e-4");
    assert_eq!(get(refs[0], "error").parse::<f64>().unwrap(), 0.0);
    for r in &rows {
        let e: f64 = get(r, "error").parse().unwrap();
        assert!(e.is_finite() && e >= 0.0);
        let n: usize = get(r, "fluid_particles").parse().unwrap();
        assert!(n > 0);
        // the gas (lightest) centroid stays near its start
        let cy: f64 = get(r, "centroid_y").parse().unwrap();
        assert!((cy - 0.35).abs() < 0.05, "{cy}");
        assert!(get(r, "seconds_solve").parse::<f64>().unwrap() >= 0.0);
    }
    assert!(rows.iter().any(|r| get(r, "pareto") == "true"));
    let finer = rows
        .iter()
        .filter(|r| get(r, "spacing") == "0.05")
        .map(|r| get(r, "fluid_particles").parse::<usize>().unwrap());
    let coarser = rows
        .iter()
        .filter(|r| get(r, "spacing") == "0.1")
        .map(|r| get(r, "fluid_particles").parse::<usize>().unwrap());
    assert!(finer.min() > coarser.max());

    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        md.contains("**Reference:**") && md.contains("Pareto-optimal"),
        "{md}"
    );
    assert!(
        md.contains("`gas`"),
        "the observable is the lightest phase's: {md}"
    );
    for png in [
        "error_vs_wall_time.png",
        "iterations_vs_particles.png",
        "time_per_step_vs_particles.png",
    ] {
        let bytes = std::fs::read(out.join(png)).unwrap_or_else(|e| panic!("{png}: {e}"));
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
    }
}

#[test]
fn sweep_grid_file_and_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("tiny.toml");
    std::fs::write(&scene, TINY).unwrap();
    let s = scene.to_str().unwrap();
    let out = dir.path().join("o");
    let o = out.to_str().unwrap();
    // a grid file: one key, two values, its own end_time
    let grid = dir.path().join("grid.toml");
    std::fs::write(
        &grid,
        "end_time = 0.002\n[vary]\nsolver.rtol = [1e-4, 1e-8]\n",
    )
    .unwrap();
    let (ok, err) = mphflow(&[
        "sweep",
        s,
        "--grid",
        grid.to_str().unwrap(),
        "--out",
        o,
        "--timing",
    ]);
    assert!(ok, "{err}");
    let (h, rows) = read_csv(&out.join("sweep.csv"));
    assert_eq!(rows.len(), 2);
    assert!(rows.iter().all(|r| r[col(&h, "steps")] == "2"));
    let reference = rows.iter().position(|r| r[col(&h, "reference")] == "true");
    assert_eq!(reference, Some(1), "the tighter rtol is the reference");
    assert!(
        err.contains("1 at a time"),
        "--timing runs one at a time: {err}"
    );

    for (args, needle) in [
        (vec!["--vary", "strategy=bogus"], "unknown strategy"),
        (vec!["--vary", "no_such_key=1,2"], "no_such_key"),
        (
            vec!["--vary", "dt=1e-3", "--vary", "dt=2e-3"],
            "varied twice",
        ),
        (vec!["--vary", "dt"], "KEY=v1,v2"),
        (
            vec!["--vary", "dt=1e-3", "--reference", "analytical"],
            "not supported",
        ),
    ] {
        let mut a = vec!["sweep", s, "--out", o];
        a.extend(args);
        let (ok, err) = mphflow(&a);
        assert!(!ok && err.contains(needle), "{a:?}: {err}");
    }
    let (ok, err) = mphflow(&["sweep", s, "--out", o]);
    assert!(!ok && err.contains("--grid"), "{err}");
    let (ok, err) = mphflow(&["batch", dir.path().join("missing.toml").to_str().unwrap()]);
    assert!(!ok && err.contains("does not exist"), "{err}");
}

#[test]
fn sweep_with_the_analytical_hydrostatic_reference() {
    // TINY without the gas: a still water column filling the tank's width.
    let hydro = TINY
        .replace(
            "[[phase]]\nname = \"gas\"\ndensity = 1.0\nshear_viscosity = 1.0e-3\nbulk_modulus = 1.0e3\nbulk_viscosity = 10.0\n",
            "",
        )
        .replace(
            "[[region]]\nphase = \"gas\"\ngeometry = { shape = \"circle\", center = [0.5, 0.35], radius = 0.2 }\n",
            "",
        );
    assert!(!hydro.contains("gas"));
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("hydro.toml");
    std::fs::write(&scene, &hydro).unwrap();
    let out = dir.path().join("a");
    let (ok, err) = mphflow(&[
        "sweep",
        scene.to_str().unwrap(),
        "--vary",
        "dt=1e-3,5e-4",
        "--set",
        "end_time=0.002",
        "--reference",
        "analytical",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (h, rows) = read_csv(&out.join("sweep.csv"));
    assert_eq!(rows.len(), 2);
    for r in &rows {
        assert_eq!(r[col(&h, "reference")], "false");
        // from rest the pressure has not built up yet: the error is of order 1, but finite
        let e: f64 = r[col(&h, "error")].parse().unwrap();
        assert!(e.is_finite() && e > 0.0 && e < 2.0, "{e}");
    }
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("analytical hydrostatic pressure"), "{md}");
}

/// PETSc strategies run with the options they name; the native one beside them.
#[cfg(feature = "petsc")]
#[test]
fn sweep_over_strategies_uses_each_solver() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("tiny.toml");
    std::fs::write(&scene, TINY).unwrap();
    let out = dir.path().join("s");
    let (ok, err) = mphflow(&[
        "sweep",
        scene.to_str().unwrap(),
        "--vary",
        "strategy=native,cg+jacobi,gmres+hypre",
        "--set",
        "end_time=0.002",
        // the scene's own PETSc options must not run under a strategy's name
        "--set",
        "solver.petsc.options=-ksp_type bcgs",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let (h, rows) = read_csv(&out.join("sweep.csv"));
    assert_eq!(rows.len(), 3);
    assert_eq!(h.iter().filter(|c| *c == "strategy").count(), 1, "{h:?}");
    assert_eq!(rows[1][col(&h, "strategy")], "cg+jacobi");
    assert_eq!(rows[1][col(&h, "ksp_pc")], "cg+jacobi");
    assert_eq!(rows[2][col(&h, "ksp_pc")], "gmres+hypre");
    assert!(rows.iter().all(|r| r[col(&h, "status")] == "ok"));
    // same spacing, dt and rtol: the first (native) is the reference
    assert_eq!(rows[0][col(&h, "reference")], "true");
}

/// Without PETSc a PETSc strategy is refused before anything runs.
#[cfg(not(feature = "petsc"))]
#[test]
fn sweep_refuses_petsc_strategies_without_petsc() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("tiny.toml");
    std::fs::write(&scene, TINY).unwrap();
    let out = dir.path().join("s");
    let (ok, err) = mphflow(&[
        "sweep",
        scene.to_str().unwrap(),
        "--vary",
        "strategy=native,cg+gamg",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && err.contains("needs PETSc"), "{err}");
    assert!(!out.join("runs").exists(), "nothing may run");
}
