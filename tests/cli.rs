//! The `mphflow` binary: bad input gives a non-zero exit naming file, key (and line), and a run
//! writes a complete, readable run folder.

use std::process::Command;

mod common;
use common::{expect_error, run_mphflow as mphflow, write_scene};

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

#[test]
fn unknown_key_is_named_with_its_line() {
    expect_error(
        &GOOD.replace("dt = 1e-3", "dt = 1e-3\ntime_step = 2"),
        &[],
        &["unknown field `time_step`", "line 4"],
    );
}

#[test]
fn wrong_type_is_named_with_its_line() {
    expect_error(
        &GOOD.replace("spacing = 0.1", "spacing = \"fine\""),
        &[],
        &["spacing", "line 2", "invalid type"],
    );
}

#[test]
fn negative_density_is_named() {
    expect_error(
        &GOOD.replacen("density = 1000.0", "density = -1000.0", 1),
        &[],
        &["phase[0] (water).density", "positive"],
    );
}

#[test]
fn region_outside_the_domain_is_named() {
    expect_error(
        &GOOD.replace("max = [0.5, 0.6] }", "max = [0.5, 1.6] }"),
        &[],
        &["region[0].geometry", "outside the domain"],
    );
}

#[test]
fn unknown_phase_in_region_is_named() {
    expect_error(
        &GOOD.replace("phase = \"water\"", "phase = \"oil\""),
        &[],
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
fn diagnostics_have_the_energy_budget_columns_after_the_energies() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_scene(dir.path(), "good.toml", GOOD);
    let out = dir.path().join("run");
    let (ok, _, err) = mphflow(&["run", &file, "--out", out.to_str().unwrap(), "-q"]);
    assert!(ok, "{err}");
    let mut csv = csv::Reader::from_path(out.join("diagnostics.csv")).unwrap();
    let header: Vec<String> = csv.headers().unwrap().iter().map(String::from).collect();
    let at = header.iter().position(|h| h == "total_h").unwrap();
    assert_eq!(
        header[at + 1..at + 8],
        [
            "dissipated_viscous",
            "dissipated_bulk",
            "damping_numerical",
            "wall_work",
            "residual_work",
            "energy_budget",
            "momentum_x"
        ]
    );
    let col = |r: &csv::StringRecord, name: &str| -> f64 {
        r[header.iter().position(|h| h == name).unwrap()]
            .parse()
            .unwrap()
    };
    let rows: Vec<csv::StringRecord> = csv.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 10);
    assert_eq!(
        col(&rows[0], "dissipated_viscous"),
        0.0,
        "row 1 pairs with H^0"
    );
    let last = rows.last().unwrap();
    assert!(col(last, "dissipated_viscous") > 0.0 && col(last, "dissipated_bulk") > 0.0);
    assert_eq!(col(last, "wall_work"), 0.0, "the tank is at rest");
    let budget = col(last, "total_h")
        + col(last, "dissipated_viscous")
        + col(last, "dissipated_bulk")
        + col(last, "damping_numerical")
        - col(last, "wall_work");
    assert!((col(last, "energy_budget") - budget).abs() <= 1e-12 * budget.abs());
}

#[test]
fn plot_draws_a_png_summary_of_a_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_scene(dir.path(), "good.toml", GOOD);
    let out = dir.path().join("run");
    let (ok, _, err) = mphflow(&["run", &file, "--out", out.to_str().unwrap(), "-q"]);
    assert!(ok, "{err}");
    let (ok, stdout, err) = mphflow(&["plot", out.to_str().unwrap()]);
    assert!(ok, "{err}");
    let png = out.join("summary.png");
    assert_eq!(stdout.trim(), png.display().to_string());
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(bytes[..8], *b"\x89PNG\r\n\x1a\n", "PNG signature");
    // three 960 x 540 panels of lines and text: tens of kB, far below the raw 4.7 MB
    assert!(
        (10_000..3_000_000).contains(&bytes.len()),
        "{} bytes",
        bytes.len()
    );
    // --out picks the file and its format
    let svg = dir.path().join("elsewhere.svg");
    let (ok, _, err) = mphflow(&[
        "plot",
        out.to_str().unwrap(),
        "--out",
        svg.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        text.starts_with("<svg") || text.starts_with("<?xml"),
        "{}",
        &text[..50]
    );
    assert!(
        text.contains("Solver iterations per step")
            && text.contains("budget (H + dissipated - wall work)"),
        "the SVG names its panels and series"
    );
}

#[test]
fn plot_errors_name_the_folder_or_file_and_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    // a folder without diagnostics.csv
    let (ok, _, err) = mphflow(&["plot", dir.path().to_str().unwrap()]);
    assert!(!ok);
    let csv = dir.path().join("diagnostics.csv");
    assert!(
        err.contains(&csv.display().to_string()) && err.contains("not found"),
        "{err}"
    );
    // a folder that does not exist
    let missing = dir.path().join("no-such-run");
    let (ok, _, err) = mphflow(&["plot", missing.to_str().unwrap()]);
    assert!(
        !ok && err.contains("no-such-run") && err.contains("does not exist"),
        "{err}"
    );
    // a CSV without the needed columns, and one with a bad number
    std::fs::write(&csv, "step,time\n1,0.001\n").unwrap();
    let (ok, _, err) = mphflow(&["plot", dir.path().to_str().unwrap()]);
    assert!(
        !ok && err.contains("diagnostics.csv") && err.contains("no column `kinetic`"),
        "{err}"
    );
    let header =
        "time,kinetic,elastic,surface,gravity_potential,total_h,momentum_x,solver_iterations";
    std::fs::write(
        &csv,
        format!("{header}\n0.001,1,0,0,0,1,0,3\n0.002,x,0,0,0,1,0,3\n"),
    )
    .unwrap();
    let (ok, _, err) = mphflow(&["plot", dir.path().to_str().unwrap()]);
    assert!(
        !ok && err.contains("line 3") && err.contains("`kinetic`") && err.contains("`x`"),
        "{err}"
    );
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

/// Under `mpirun`: every command but `run` and `bench` (which split their scene across the
/// ranks, `tests/two_ranks.rs`) says that it does not run under MPI, naming the two that do,
/// and exits with 2 at once, before reading the scene.
#[test]
fn a_multi_rank_launch_exits_at_start_with_a_clear_message() {
    let launch = |args: &[&str], var: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_mphflow"))
            .args(args)
            .env(var, "2")
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        err
    };
    for (args, var) in [
        (&["check", "no-such-scene.toml"][..], "OMPI_COMM_WORLD_SIZE"),
        (&["plot", "no-such-folder"][..], "PMIX_SIZE"),
        (&["validate", "--list"][..], "OMPI_COMM_WORLD_SIZE"),
    ] {
        let err = launch(args, var);
        assert!(
            err.contains(&format!(
                "`{}` does not run under MPI (started as 2 ranks)",
                args[0]
            )) && err.contains("only `run` and `bench`"),
            "{err}"
        );
        assert!(
            !err.contains("no-such"),
            "refused before reading its input: {err}"
        );
    }
}

/// PETSc through the CLI: command-line options reach PETSc, a typo is reported as unused, a
/// diverged solve stops the run naming step and reason after writing the last good frame, and
/// `--dump-system` writes the PETSc binary system with its JSON sidecar.
#[cfg(feature = "petsc")]
mod petsc_cli {
    use super::*;

    /// Every needle appears in the `-ksp_view` output `view`.
    fn assert_shows(view: &str, needles: &[&str]) {
        for needle in needles {
            assert!(
                view.contains(needle),
                "`{needle}` missing from -ksp_view:\n{view}"
            );
        }
    }

    /// `mphflow run SCENE --out OUT --force -q REST...`.
    fn forced_run(scene: &str, out: &std::path::Path, rest: &[&str]) -> (bool, String, String) {
        let out = out.to_str().unwrap();
        mphflow(&[&["run", scene, "--out", out, "--force", "-q"], rest].concat())
    }

    fn petsc_scene(dir: &std::path::Path) -> String {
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

    /// A PETSc scene that leaves `formulation` unset runs the mixed default (FGMRES, an upper
    /// Schur fieldsplit on mphflow's `S`, a CG with GAMG on `p`, the lattice's modes as `S`'s
    /// near-null space in 2D, all shown by `-ksp_view`) and
    /// counts that CG's iterations (its V-cycles) as inner iterations; BoomerAMG on `p` keeps
    /// its two sweeps; a `-pc_type` other than fieldsplit runs the velocity system, as PETSc
    /// users have always run it.
    #[test]
    fn petsc_default_is_the_mixed_schur_fieldsplit_unless_a_pc_type_is_given() {
        let dir = tempfile::tempdir().unwrap();
        let file = petsc_scene(dir.path());
        let out = dir.path().join("run");
        let (ok, stdout, err) = mphflow(&[
            "run",
            &file,
            "--out",
            out.to_str().unwrap(),
            "-q",
            "-ksp_view",
        ]);
        assert!(ok, "{err}");
        assert_shows(
            &format!("{stdout}{err}"),
            &[
                "type: fgmres",
                "FieldSplit with Schur preconditioner",
                "factorization UPPER",
                "from user provided matrix",
                "KSP Object: (fieldsplit_u_)",
                "type: jacobi",
                "PC Object: (fieldsplit_p_) 1 MPI process\n        type: ksp",
                "KSP Object: (fieldsplit_p_ksp_) 1 MPI process\n            type: cg",
                "relative=0.1,",
                "PC Object: (fieldsplit_p_ksp_) 1 MPI process\n            type: gamg",
                "PC Object: (fieldsplit_p_ksp_mg_levels_1_) 1 MPI process\n                type: sor",
                // a 2D scene's S carries the lattice's modes (PRESSURE_CG_GAMG)
                "has attached near null space",
                // the operator is mphflow's product, the Pmat the field blocks' MATNEST
                "type: shell",
                "type: nest",
                "(0,1) : type=seqaij",
            ],
        );
        let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
        let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
        let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
        let (outer, inner): (f64, f64) = (
            row[col("solver_iterations")].parse().unwrap(),
            row[col("solver_inner_iterations")].parse().unwrap(),
        );
        // the CG on p is counted, not necessarily once per outer iteration (a zero pressure
        // residual needs no CG iteration)
        assert!(outer > 0.0 && inner > 0.0, "outer {outer}, inner {inner}");
        // ... and it is that CG's iterations that are counted, not the preonly split's one per
        // application: with Jacobi (GAMG is one exact level on this small scene) and to 1e-10
        // it needs several per outer iteration (14 for 3 when written)
        let (ok, _, err) = forced_run(
            &file,
            &out,
            &[
                "-fieldsplit_p_ksp_ksp_rtol",
                "1e-10",
                "-fieldsplit_p_ksp_pc_type",
                "jacobi",
            ],
        );
        assert!(ok, "{err}");
        let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
        let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
        let (outer, inner): (f64, f64) = (
            row[col("solver_iterations")].parse().unwrap(),
            row[col("solver_inner_iterations")].parse().unwrap(),
        );
        assert!(inner >= 3.0 * outer, "outer {outer}, inner {inner}");
        // BoomerAMG on p, one option away, keeps its measured settings (PRESSURE_AMG)
        let (ok, stdout, err) = forced_run(
            &file,
            &out,
            &[
                "-ksp_view",
                "-pc_fieldsplit_schur_precondition",
                "selfp",
                "-fieldsplit_p_pc_type",
                "hypre",
            ],
        );
        assert!(ok, "{err}");
        assert_shows(
            &format!("{stdout}{err}"),
            &[
                "PC Object: (fieldsplit_p_) 1 MPI process\n        type: hypre",
                "Sweeps down         2",
            ],
        );
        assert!(!err.contains("never used"), "{err}");
        let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
        let row: Vec<&str> = csv.lines().nth(1).unwrap().split(',').collect();
        // preonly on p: one V-cycle per outer iteration
        assert_eq!(
            row[col("solver_iterations")],
            row[col("solver_inner_iterations")],
            "{csv}"
        );
        let (ok, _, err) = forced_run(&file, &out, &["-ksp_type", "cg", "-pc_type", "gamg"]);
        assert!(ok, "{err}");
        let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
        assert!(csv.lines().nth(1).unwrap().contains(",cg,gamg,"), "{csv}");
        // the preconditioner is lagged in either formulation
        let (ok, _, err) = forced_run(&file, &out, &["--pc-lag", "5"]);
        assert!(ok, "{err}");
        let (ok, _, err) = forced_run(&file, &out, &["--pc-lag", "5", "--formulation", "velocity"]);
        assert!(ok, "{err}");
    }

    /// `--formulation mixed`: PCFIELDSPLIT sees the fields `u` and `p` (their option prefixes
    /// in `-ksp_view`), a Schur fieldsplit converges, and an option typo is still reported.
    #[test]
    fn mixed_formulation_runs_a_schur_fieldsplit_over_u_and_p() {
        let dir = tempfile::tempdir().unwrap();
        let file = petsc_scene(dir.path());
        let out = dir.path().join("run");
        let (ok, stdout, err) = mphflow(&[
            "run",
            &file,
            "--out",
            out.to_str().unwrap(),
            "--formulation",
            "mixed",
            "-q",
            "-pc_fieldsplit_type",
            "schur",
            "-fieldsplit_p_pc_type",
            "gamg",
            "-ksp_view",
            "-ksp_tpye",
            "cg",
        ]);
        assert!(ok, "{err}");
        assert_shows(
            &format!("{stdout}{err}"),
            &[
                "type: fgmres",
                "FieldSplit with Schur preconditioner",
                "KSP Object: (fieldsplit_u_)",
                "KSP Object: (fieldsplit_p_)",
                "PC Object: (fieldsplit_p_) 1 MPI process\n        type: gamg",
            ],
        );
        assert!(
            err.contains("never used") && err.contains("-ksp_tpye cg"),
            "{err}"
        );
        let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
        assert!(
            csv.lines().nth(1).unwrap().contains(",fgmres,fieldsplit,"),
            "{csv}"
        );
        // a fieldsplit that is not Schur's runs too (it has no Schur preconditioner to set)
        let (ok, _, err) = forced_run(
            &file,
            &out,
            &[
                "--formulation",
                "mixed",
                "-pc_fieldsplit_type",
                "multiplicative",
            ],
        );
        assert!(ok, "{err}");
        // the native backend cannot take it, and says what to do
        let (ok, _, err) = mphflow(&[
            "run",
            &file,
            "--out",
            out.to_str().unwrap(),
            "--force",
            "--solver",
            "native",
            "--formulation",
            "mixed",
        ]);
        assert!(
            !ok && err.contains("solver.formulation") && err.contains("--solver petsc"),
            "{err}"
        );
    }

    /// The default's `S` carries the lattice's modes in 2D, with plain aggregation, not under
    /// `-mphflow_near_null none`, and not in 3D, where the eight modes cost more than they save
    /// (`LATTICE_AGGREGATION`); `-mphflow_near_null lattice` asks for them there.
    #[test]
    fn the_lattice_modes_reach_the_default_in_2d_only() {
        let dir = tempfile::tempdir().unwrap();
        let file = petsc_scene(dir.path());
        let scene_3d = concat!(env!("CARGO_MANIFEST_DIR"), "/cases/bubble_rise_3d.toml");
        let out = dir.path().join("run");
        const SMALL_3D: [&str; 6] = [
            "--set",
            "spacing=0.1",
            "--solver",
            "petsc",
            "--end-time",
            "1e-4",
        ];
        for (scene, options, near_null) in [
            (file.as_str(), &[][..], true),
            (file.as_str(), &["-mphflow_near_null", "none"][..], false),
            (scene_3d, &SMALL_3D[..], false),
            (
                scene_3d,
                &[&SMALL_3D[..], &["-mphflow_near_null", "lattice"]].concat()[..],
                true,
            ),
        ] {
            let (ok, stdout, err) = forced_run(scene, &out, &[&["-ksp_view"], options].concat());
            assert!(ok, "{options:?}: {err}");
            let view = format!("{stdout}{err}");
            assert!(
                view.contains("from user provided matrix"),
                "{options:?}: {view}"
            );
            assert_eq!(
                view.contains("has attached near null space"),
                near_null,
                "{scene} {options:?}: {view}"
            );
            // with the modes, plain aggregation on the graph squared at every level
            // (LATTICE_AGGREGATION); without, GAMG's own
            let (steps, squared) = if near_null { (0, 10) } else { (1, 1) };
            assert!(
                view.contains(&format!("Number smoothing steps {steps}\n")),
                "{scene} {options:?}: {view}"
            );
            assert!(
                view.contains(&format!("Number of levels to square graph {squared}\n")),
                "{scene} {options:?}: {view}"
            );
        }
    }

    /// The default starts each solve's `q` from the last step's pressure as well
    /// (`CarriedPressure`): on `bubble_rise` at spacing 0.01 over 10 steps it took 336 V-cycles
    /// where `-mphflow_pressure_start consistent` took 473, to the same answer (both to rtol
    /// 1e-6), with H falling alike; an unknown value is refused naming the option.
    #[test]
    fn the_carried_pressure_start_saves_v_cycles_and_changes_no_answer() {
        let dir = tempfile::tempdir().unwrap();
        let scene = concat!(env!("CARGO_MANIFEST_DIR"), "/cases/bubble_rise.toml");
        let out = dir.path().join("run");
        let run = |options: &[&str]| {
            let ten_steps = ["--set", "spacing=0.01", "--end-time", "1.00001e-3"];
            let (ok, _, err) = forced_run(scene, &out, &[&ten_steps, options].concat());
            assert!(ok, "{options:?}: {err}");
            let mut csv = csv::Reader::from_path(out.join("diagnostics.csv")).unwrap();
            let header = csv.headers().unwrap().clone();
            let col = |name: &str| header.iter().position(|h| h == name).unwrap();
            let rows: Vec<Vec<f64>> = csv
                .records()
                .map(|r| {
                    r.unwrap()
                        .iter()
                        .map(|v| v.parse().unwrap_or(f64::NAN))
                        .collect()
                })
                .collect();
            assert_eq!(rows.len(), 10, "{options:?}");
            let v_cycles: f64 = rows.iter().map(|r| r[col("solver_inner_iterations")]).sum();
            let h: Vec<f64> = rows.iter().map(|r| r[col("total_h")]).collect();
            (v_cycles, h, rows[9][col("kinetic")])
        };
        let (carried, h_carried, ke_carried) = run(&[]);
        let (consistent, h_consistent, ke_consistent) =
            run(&["-mphflow_pressure_start", "consistent"]);
        assert!(
            carried < 0.85 * consistent,
            "V-cycles: carried start {carried}, consistent {consistent}"
        );
        let dke = (ke_carried - ke_consistent).abs() / ke_consistent;
        assert!(
            dke < 1e-5,
            "kinetic energy after 10 steps differs by {dke:e}"
        );
        for h in [&h_carried, &h_consistent] {
            assert!(h.windows(2).all(|w| w[1] <= w[0]), "H rose: {h:?}");
        }
        let (ok, _, err) = forced_run(
            scene,
            &out,
            &["--end-time", "1e-4", "-mphflow_pressure_start", "carry"],
        );
        assert!(
            !ok && err.contains("-mphflow_pressure_start carry: unknown value")
                && err.contains("use carried"),
            "{err}"
        );
    }

    /// `--dump-system` in the mixed formulation also writes the mixed system with the index
    /// sets of `u` and `p`, and `examples/fieldsplit_mixed.py` (petsc4py, installed by
    /// scripts/setup) solves it offline with a Schur fieldsplit.
    #[test]
    fn dumped_mixed_system_solves_in_petsc4py() {
        let dir = tempfile::tempdir().unwrap();
        let file = petsc_scene(dir.path());
        let out = dir.path().join("run");
        let (ok, _, err) = mphflow(&[
            "run",
            &file,
            "--out",
            out.to_str().unwrap(),
            "-q",
            "--formulation",
            "mixed",
            "--dump-system",
            "2",
        ]);
        assert!(ok, "{err}");
        let json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join("system_step_000002.json")).unwrap(),
        )
        .unwrap();
        let mixed = &json["mixed"];
        assert_eq!(mixed["fields"], serde_json::json!(["u", "p"]), "{json}");
        let n_u = mixed["velocity_unknowns"].as_u64().unwrap();
        assert_eq!(n_u, json["unknowns"].as_u64().unwrap());
        // the default asks for mphflow's S, so the step assembled it and the dump holds it
        assert_eq!(mixed["schur_preconditioner"], true, "{json}");
        assert_eq!(mixed["near_null_vectors"], 4, "{json}");
        let bin = out.join(mixed["file"].as_str().unwrap());
        let python = "/usr/bin/python3";
        let script =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/fieldsplit_mixed.py");
        // the script's default (mphflow's, on the file's S), then with the file's near-null
        // vectors; a pressure CG to 1e-10 with Jacobi, whose many iterations show that the
        // options reach the CG and that its iterations are the ones counted (on this small
        // scene GAMG is one exact level); BoomerAMG on PETSc's own selfp, without a CG
        let exact = [
            "-fieldsplit_p_ksp_ksp_rtol",
            "1e-10",
            "-fieldsplit_p_ksp_pc_type",
            "jacobi",
        ];
        let selfp = [
            "-pc_fieldsplit_schur_precondition",
            "selfp",
            "-fieldsplit_p_pc_type",
            "hypre",
        ];
        for options in [
            &[][..],
            &["-mphflow_near_null", "none"][..],
            &exact[..],
            &selfp[..],
        ] {
            let run = Command::new(python)
                .arg(&script)
                .arg(&bin)
                .args(options)
                .output()
                .unwrap_or_else(|e| {
                    panic!("{python}: {e}; run scripts/setup (installs python3-petsc4py)")
                });
            let (stdout, stderr) = (
                String::from_utf8_lossy(&run.stdout),
                String::from_utf8_lossy(&run.stderr),
            );
            assert!(
                !stderr.contains("No module named 'petsc4py'"),
                "petsc4py is missing: run scripts/setup (installs python3-petsc4py)\n{stderr}"
            );
            assert!(run.status.success(), "{options:?}: {stdout}{stderr}");
            assert!(
                stdout.contains(&format!("(u {n_u}, p ")) && stdout.contains("reason 2"),
                "{options:?}: {stdout}"
            );
            // "N iterations (M in the pressure CG)": the default's CG runs at least once per
            // outer iteration; one V-cycle on selfp has no CG
            let (head, tail) = stdout
                .split_once(" iterations (")
                .unwrap_or_else(|| panic!("{stdout}"));
            let number = |w: Option<&str>| -> usize {
                w.and_then(|w| w.parse().ok())
                    .unwrap_or_else(|| panic!("{stdout}"))
            };
            let (outer, cg) = (
                number(head.rsplit(' ').next()),
                number(tail.split(' ').next()),
            );
            // the first outer iteration can find no pressure residual, so the CG may run one
            // time fewer than the outer iterations
            if options == exact {
                assert!(outer > 0 && cg >= 3 * outer, "{options:?}: {stdout}");
            } else if options == selfp {
                assert!(outer > 0 && cg == 0, "{options:?}: {stdout}");
            } else {
                assert!(outer > 0 && cg + 1 >= outer, "{options:?}: {stdout}");
            }
        }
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
        // the limit came from -ksp_max_it, not from [solver] max_iterations
        assert!(
            err.contains("set by a PETSc option (-ksp_max_it")
                && !err.contains("raise [solver] max_iterations"),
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
    fn petsc_out_of_memory_names_the_strategy_once() {
        let dir = tempfile::tempdir().unwrap();
        let file = petsc_scene(dir.path());
        let out = dir.path().join("run");
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_mphflow"));
        // 37,500 unknowns and an LU factorization in natural order, in 600 MB of address space
        cmd.args([
            "run",
            &file,
            "--out",
            out.to_str().unwrap(),
            "-q",
            "--set",
            "spacing=0.004",
            "--set",
            "domain.min=[-0.1,-0.1]",
            "--set",
            "domain.max=[1.1,1.1]",
            "--set",
            "dt=1e-4",
            "--end-time",
            "1e-4",
            "-pc_type",
            "lu",
            "-pc_factor_mat_ordering_type",
            "natural",
        ]);
        common::limit_child(&mut cmd, libc::RLIMIT_AS, 600 << 20);
        let o = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(3), "{err}");
        assert!(
            err.contains("out of memory")
                && err.contains("-pc_type lu")
                && err.contains("37500 unknowns"),
            "{err}"
        );
        assert_eq!(
            err.matches("PetscMallocAlign").count(),
            1,
            "printed once: {err}"
        );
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

#[test]
fn a_folder_that_is_not_a_run_is_refused_unless_forced() {
    let dir = tempfile::tempdir().unwrap();
    let file = write_scene(dir.path(), "good.toml", GOOD);
    let out = dir.path().join("thesis");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("chapter1.tex"), "keep me").unwrap();
    let o = out.to_str().unwrap();
    let (ok, _, err) = mphflow(&["run", &file, "--out", o, "-q"]);
    assert!(!ok);
    assert!(
        err.contains("is not an mphflow run folder") && err.contains("--force"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_dir(&out).unwrap().count(),
        1,
        "nothing written"
    );
    let (ok, _, err) = mphflow(&["run", &file, "--out", o, "-q", "--force"]);
    assert!(ok, "{err}");
    assert_eq!(
        std::fs::read_to_string(out.join("chapter1.tex")).unwrap(),
        "keep me"
    );
    // Now it is a run folder: a second run is refused (tests/run_folder.rs has the rest), and
    // --force replaces the run's files only.
    let (ok, _, err) = mphflow(&["run", &file, "--out", o, "-q"]);
    assert!(!ok && err.contains("--resume"), "{err}");
    let (ok, _, err) = mphflow(&["run", &file, "--out", o, "-q", "--force"]);
    assert!(ok, "{err}");
    assert_eq!(
        std::fs::read_to_string(out.join("chapter1.tex")).unwrap(),
        "keep me"
    );
}

#[test]
fn unknown_key_suggests_the_nearest_key() {
    expect_error(
        &GOOD.replace("end_time = 0.01", "end_tme = 0.01"),
        &[],
        &["unknown field `end_tme`", "did you mean `end_time`?"],
    );
}
