//! The `mphflow` binary: bad input gives a non-zero exit naming file, key (and line), and a run
//! writes a complete, readable run folder.

use std::path::Path;
use std::process::Command;

const GOOD: &str = r#"dim = 2
spacing = 0.1
dt = 1e-3
end_time = 0.01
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

[[wall]]
name = "tank"
density = 1000.0
shear_viscosity = 0.1
bulk_modulus = 1.0e5
bulk_viscosity = 1.0e3
geometry = { shape = "tank", min = [0.0, 0.0], max = [1.0, 1.0], open = ["+y"] }

[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [0.5, 0.6] }

[output]
interval = 0.005
fields = ["velocity", "pressure", "type", "wall"]

[solver]
backend = "native"
"#;

fn mphflow(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_mphflow"))
        .args(args)
        .output()
        .expect("run mphflow");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn write_scene(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.display().to_string()
}

fn expect_error(text: &str, needles: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let file = write_scene(dir.path(), "bad.toml", text);
    let (ok, _, err) = mphflow(&["check", &file]);
    assert!(!ok, "expected failure for:\n{text}");
    assert!(
        err.contains("bad.toml"),
        "error does not name the file: {err}"
    );
    for n in needles {
        assert!(err.contains(n), "error does not mention `{n}`: {err}");
    }
}

#[test]
fn unknown_key_is_named_with_its_line() {
    expect_error(
        &GOOD.replace("dt = 1e-3", "dt = 1e-3\ntime_step = 2"),
        &["unknown field `time_step`", "line 4"],
    );
}

#[test]
fn wrong_type_is_named_with_its_line() {
    expect_error(
        &GOOD.replace("spacing = 0.1", "spacing = \"fine\""),
        &["spacing", "line 2", "invalid type"],
    );
}

#[test]
fn negative_density_is_named() {
    expect_error(
        &GOOD.replacen("density = 1000.0", "density = -1000.0", 1),
        &["phase[0] (water).density", "positive"],
    );
}

#[test]
fn region_outside_the_domain_is_named() {
    expect_error(
        &GOOD.replace("max = [0.5, 0.6] }", "max = [0.5, 1.6] }"),
        &["region[0].geometry", "outside the domain"],
    );
}

#[test]
fn unknown_phase_in_region_is_named() {
    expect_error(
        &GOOD.replace("phase = \"water\"", "phase = \"oil\""),
        &["region[0].phase", "oil"],
    );
}

#[test]
fn bad_override_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_scene(dir.path(), "good.toml", GOOD);
    let (ok, _, err) = mphflow(&["check", &file, "--set", "dt=-1"]);
    assert!(
        !ok && err.contains("`dt`") && err.contains("positive"),
        "{err}"
    );
}

#[test]
fn check_reports_counts_effects_and_stability() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_scene(dir.path(), "good.toml", GOOD);
    let (ok, out, err) = mphflow(&["check", &file]);
    assert!(ok, "{err}");
    assert!(
        out.contains("particles: ") && out.contains("(30 fluid"),
        "{out}"
    );
    assert!(
        out.contains("active effects: gravity, elasticity, wall_terms, viscosity"),
        "{out}"
    );
    assert!(
        out.contains("kappa*dt") && out.contains("CFL") && out.contains("memory estimate"),
        "{out}"
    );
    // a too-thin wall is flagged
    let thin = write_scene(
        dir.path(),
        "thin.toml",
        &GOOD.replace(
            "bulk_viscosity = 1.0e3\ngeometry",
            "bulk_viscosity = 1.0e3\nlayers = 2\ngeometry",
        ),
    );
    let (ok, out, _) = mphflow(&["check", &thin]);
    assert!(
        ok && out.contains("warning: wall `tank` is 2.0 spacings thick"),
        "{out}"
    );
}

#[test]
fn run_writes_a_complete_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_scene(dir.path(), "good.toml", GOOD);
    let out = dir.path().join("run");
    let (ok, _, err) = mphflow(&[
        "run",
        &file,
        "--out",
        out.to_str().unwrap(),
        "--set",
        "dt=5e-4",
    ]);
    assert!(ok, "{err}");
    assert!(
        err.contains("active effects: gravity, elasticity, wall_terms, viscosity"),
        "{err}"
    );
    // 0.01 s at dt 5e-4: 20 steps, frames at 0, 0.005, 0.01
    let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
    assert_eq!(csv.lines().count(), 21, "header + 20 rows");
    assert!(csv.lines().next().unwrap().contains("total_h") && csv.contains("CONVERGED_RTOL"));
    let pvd = std::fs::read_to_string(out.join("frames.pvd")).unwrap();
    assert_eq!(pvd.matches("<DataSet").count(), 3, "{pvd}");
    let frame = mphflow::output::read_vtu(&out.join("frame_000020.vtu")).unwrap();
    assert_eq!(
        frame.points.len(),
        30 + 152,
        "30 fluid and 18x14-10x10 wall particles"
    );
    assert!(frame.field("pressure").is_some() && frame.field("velocity").is_some());
    let resolved = std::fs::read_to_string(out.join("scene.resolved.toml")).unwrap();
    assert!(
        resolved.contains("dt = 0.0005")
            && resolved.contains("attraction = 3.5")
            && resolved.contains("rtol = ")
            && resolved.contains("periodic = [false, false]"),
        "{resolved}"
    );
    let timings = std::fs::read_to_string(out.join("timings.txt")).unwrap();
    assert!(
        timings.contains("neighbour_search") && !timings.contains("surface_tension"),
        "{timings}"
    );
    assert!(out.join("energy.svg").exists());
}

#[test]
fn a_particle_leaving_the_domain_stops_with_the_step_and_keeps_earlier_output() {
    let dir = tempfile::tempdir().unwrap();
    // a fast jet towards the open top of a small box: it leaves the domain within a few steps
    let text = GOOD
        .replace(
            "max = [0.5, 0.6] }",
            "max = [0.5, 0.6] }\nvelocity = [0.0, 60.0]",
        )
        .replace("end_time = 0.01", "end_time = 0.05");
    let file = write_scene(dir.path(), "jet.toml", &text);
    let out = dir.path().join("run");
    let (ok, _, err) = mphflow(&["run", &file, "--out", out.to_str().unwrap(), "-q"]);
    assert!(!ok);
    assert!(
        err.contains("left the domain") && err.contains("step "),
        "{err}"
    );
    let pvd = std::fs::read_to_string(out.join("frames.pvd")).unwrap();
    assert!(
        pvd.matches("<DataSet").count() >= 2,
        "initial and last good frame: {pvd}"
    );
    assert!(
        std::fs::read_to_string(out.join("diagnostics.csv"))
            .unwrap()
            .lines()
            .count()
            >= 2
    );
}

#[test]
fn a_multi_rank_launch_exits_at_start_with_a_clear_message() {
    let out = Command::new(env!("CARGO_BIN_EXE_mphflow"))
        .args(["check", "no-such-scene.toml"])
        .env("OMPI_COMM_WORLD_SIZE", "2")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains("2 MPI ranks") && err.contains("not supported yet"),
        "{err}"
    );
}

/// PETSc through the CLI: command-line options reach PETSc, a typo is reported as unused, a
/// diverged solve stops the run naming step and reason after writing the last good frame, and
/// `--dump-system` writes the PETSc binary system with its JSON sidecar.
#[cfg(feature = "petsc")]
mod petsc_cli {
    use super::*;

    fn petsc_scene(dir: &Path) -> String {
        write_scene(
            dir,
            "p.toml",
            &GOOD.replace("backend = \"native\"", "backend = \"petsc\""),
        )
    }

    #[test]
    fn options_reach_petsc_and_typos_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let file = petsc_scene(dir.path());
        let out = dir.path().join("run");
        let (ok, _, err) = mphflow(&[
            "run",
            &file,
            "--out",
            out.to_str().unwrap(),
            "-ksp_type",
            "cg",
            "-pc_type",
            "jacobi",
            "-ksp_tpye",
            "cg",
        ]);
        assert!(ok, "{err}");
        assert!(
            err.contains("never used") && err.contains("-ksp_tpye cg"),
            "{err}"
        );
        let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
        assert!(csv.lines().nth(1).unwrap().contains(",cg,jacobi,"), "{csv}");
    }

    #[test]
    fn a_diverged_solve_stops_the_run_with_step_and_reason() {
        let dir = tempfile::tempdir().unwrap();
        let file = petsc_scene(dir.path());
        let out = dir.path().join("run");
        let (ok, _, err) = mphflow(&[
            "run",
            &file,
            "--out",
            out.to_str().unwrap(),
            "-q",
            "-ksp_max_it",
            "1",
            "-pc_type",
            "none",
        ]);
        assert!(!ok);
        assert!(
            err.contains("step 1")
                && err.contains("DIVERGED_ITS")
                && err.contains("relative residual"),
            "{err}"
        );
        let pvd = std::fs::read_to_string(out.join("frames.pvd")).unwrap();
        assert_eq!(
            pvd.matches("<DataSet").count(),
            1,
            "the initial frame is the last good one: {pvd}"
        );
        assert!(mphflow::output::read_vtu(&out.join("frame_000000.vtu")).is_ok());
    }

    #[test]
    fn dump_system_writes_petsc_binary_and_json() {
        let dir = tempfile::tempdir().unwrap();
        let file = petsc_scene(dir.path());
        let out = dir.path().join("run");
        let (ok, _, err) = mphflow(&[
            "run",
            &file,
            "--out",
            out.to_str().unwrap(),
            "-q",
            "--dump-system",
            "2,3",
        ]);
        assert!(ok, "{err}");
        for step in [2, 3] {
            let json: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(out.join(format!("system_step_{step:06}.json"))).unwrap(),
            )
            .unwrap();
            assert_eq!(json["step"], step);
            assert_eq!(json["unknowns"], 60);
            assert_eq!(json["block_size"], 2);
            let bin = out.join(format!("system_step_{step:06}.bin"));
            assert!(
                std::fs::metadata(&bin).unwrap().len() > 1000,
                "{}",
                bin.display()
            );
        }
    }
}
