//! Bad input gets a clear error (issue 5): every item of the list, through the `mphflow` binary
//! on small temporary scene files. Each test checks that the message names the file, the key
//! (or the phase, wall or region) and the fix, and that nothing panics (exit code 101).
//!
//! Covered elsewhere and only referenced here:
//! - an `--out` folder that exists and is not an mphflow run is refused unless `--force`:
//!   `tests/cli.rs::a_folder_that_is_not_a_run_is_refused_unless_forced`;
//! - a `--set` override that cannot be applied: `tests/cli.rs::bad_override_is_reported`.

mod common;
use common::{expect_error, run_mphflow as mphflow};

/// A small valid 2D scene: one phase in an open tank (30 fluid, 152 wall particles).
const GOOD: &str = r#"dim = 2
spacing = 0.1
dt = 1e-3
end_time = 0.003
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
interval = 0.001
fields = ["velocity", "pressure"]

[solver]
backend = "native"
"#;

/// `text` with `from` replaced once by `to`; fails if `from` is absent (a stale edit).
fn edit(text: &str, from: &str, to: &str) -> String {
    assert!(text.contains(from), "`{from}` not in the scene");
    text.replacen(from, to, 1)
}

/// `mphflow check ok.toml` succeeds and prints each needle as a warning.
fn expect_warning(text: &str, needles: &[&str]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("ok.toml");
    std::fs::write(&file, text).unwrap();
    let (ok, out, err) = mphflow(&["check", file.to_str().unwrap()]);
    assert!(ok, "check failed: {err}");
    for n in needles {
        assert!(out.contains(n), "check output lacks `{n}`:\n{out}");
    }
    out
}

#[test]
fn the_base_scene_checks_clean() {
    let out = expect_warning(GOOD, &["particles: 182 (30 fluid, 152 wall)"]);
    assert!(out.contains("no warnings"), "{out}");
}

#[test]
fn toml_syntax_error_names_line_and_column() {
    expect_error(
        &edit(GOOD, "end_time = 0.003", "end_time = 0.003 0.004"),
        &[],
        &["TOML parse error at line 4, column 18", "end_time"],
    );
    expect_error(
        &edit(GOOD, "[domain]", "[domain"),
        &[],
        &["TOML parse error at line 7, column"],
    );
}

#[test]
fn unknown_key_suggests_the_nearest_valid_key() {
    expect_error(
        &edit(GOOD, "bulk_modulus = 1.0e5", "bulk_modulos = 1.0e5"),
        &[],
        &[
            "line 15",
            "unknown field `bulk_modulos`",
            "did you mean `bulk_modulus`?",
        ],
    );
    expect_error(
        &edit(GOOD, "dt = 1e-3", "dt = 1e-3\nbanana = 1"),
        &[],
        &["unknown field `banana`", "fix: delete it"],
    );
}

#[test]
fn wrong_type_names_the_line_and_the_type_wanted() {
    expect_error(
        &edit(GOOD, "dt = 1e-3", "dt = \"fast\""),
        &[],
        &[
            "line 3, column 6",
            "dt = \"fast\"",
            "invalid type: string \"fast\", expected f64",
            "needs a number",
        ],
    );
    expect_error(
        &edit(GOOD, "dim = 2", "dim = 2.5"),
        &[],
        &["line 1", "dim = 2.5", "a whole number"],
    );
    // an enumerated key lists its values
    expect_error(
        &edit(GOOD, "[solver]", "[kernel]\ndivergence = \"iso\"\n[solver]"),
        &[],
        &[
            "divergence = \"iso\"",
            "unknown variant `iso`, expected `plain` or `isotropic`",
        ],
    );
}

#[test]
fn missing_required_key_is_named_with_the_fix() {
    expect_error(
        &edit(GOOD, "dt = 1e-3\n", ""),
        &[],
        &["missing field `dt`", "add `dt = ...`"],
    );
    // inside a [[phase]] table: the caret points at the phase
    expect_error(
        &edit(GOOD, "density = 1000.0\nshear", "shear"),
        &[],
        &["missing field `density`", "line 11", "add `density = ...`"],
    );
}

#[test]
fn non_positive_spacing_dt_density_and_negative_bulk_modulus_are_refused() {
    expect_error(
        &edit(GOOD, "spacing = 0.1", "spacing = 0.0"),
        &[],
        &["`spacing`: must be a positive number, got 0"],
    );
    expect_error(
        &edit(GOOD, "dt = 1e-3", "dt = -1e-3"),
        &[],
        &["`dt`: must be a positive number, got -0.001"],
    );
    expect_error(
        &edit(GOOD, "density = 1000.0", "density = 0.0"),
        &[],
        &["`phase[0] (water).density`: must be a positive number, got 0"],
    );
    expect_error(
        &edit(
            GOOD,
            "bulk_modulus = 1.0e5\nbulk_viscosity = 1.0e3\ngeometry",
            "bulk_modulus = -1.0e5\nbulk_viscosity = 1.0e3\ngeometry",
        ),
        &[],
        &["`wall[0] (tank).bulk_modulus`: must be zero or positive, got -100000"],
    );
}

#[test]
fn negative_viscosity_negative_sigma_and_beta_outside_0_1_are_refused() {
    expect_error(
        &edit(GOOD, "shear_viscosity = 0.1", "shear_viscosity = -0.1"),
        &[],
        &["`phase[0] (water).shear_viscosity`: must be zero or positive, got -0.1"],
    );
    expect_error(
        &edit(GOOD, "bulk_viscosity = 1.0e3", "bulk_viscosity = -1.0e3"),
        &[],
        &["`phase[0] (water).bulk_viscosity`: must be zero or positive"],
    );
    expect_error(
        &edit(
            GOOD,
            "bulk_viscosity = 1.0e3\n\n[[wall]]",
            "bulk_viscosity = 1.0e3\nsurface_tension = -0.07\n\n[[wall]]",
        ),
        &[],
        &["`phase[0] (water).surface_tension`: must be zero or positive, got -0.07"],
    );
    for w in ["1.5", "-0.2"] {
        expect_error(
            &format!("{GOOD}\n[interaction.water]\ntank = {w}\n"),
            &[],
            &[
                "`interaction.water.tank`",
                "must be between 0",
                &format!("got {w}"),
            ],
        );
    }
}

#[test]
fn undefined_phase_or_wall_names_list_the_defined_ones() {
    expect_error(
        &edit(GOOD, "phase = \"water\"", "phase = \"oil\""),
        &[],
        &[
            "`region[0].phase`",
            "names no [[phase]]: `oil`",
            "the phases are: `water`",
        ],
    );
    // a wall is not a phase
    expect_error(
        &edit(GOOD, "phase = \"water\"", "phase = \"tank\""),
        &[],
        &["`region[0].phase`", "that is a [[wall]]"],
    );
    expect_error(
        &format!("{GOOD}\n[interaction.oil]\nwater = 0.0\n"),
        &[],
        &["`interaction.oil`", "defined: `water`, `tank`"],
    );
    expect_error(
        &format!("{GOOD}\n[interaction.water]\nsteel = 0.0\n"),
        &[],
        &[
            "`interaction.water.steel`",
            "`steel` names no phase or wall",
        ],
    );
}

#[test]
fn region_outside_the_domain_or_without_particles_is_refused() {
    expect_error(
        &edit(GOOD, "max = [0.5, 0.6] }", "max = [0.5, 1.6] }"),
        &[],
        &[
            "`region[0].geometry`",
            "outside the domain on axis 1",
            "enlarge [domain] or move the shape",
        ],
    );
    // a disk smaller than the spacing, between lattice sites
    expect_error(
        &edit(
            GOOD,
            "{ shape = \"box\", min = [0.0, 0.0], max = [0.5, 0.6] }",
            "{ shape = \"circle\", center = [0.1, 0.1], radius = 0.02 }",
        ),
        &[],
        &[
            "`region[0].geometry`",
            "holds no particle",
            "enlarge or move it",
        ],
    );
    // a tank with no layers
    expect_error(
        &edit(
            GOOD,
            "geometry = { shape = \"tank\"",
            "layers = 0\ngeometry = { shape = \"tank\"",
        ),
        &[],
        &[
            "`wall[0] (tank).geometry`",
            "holds no particle",
            "layers >= 1",
        ],
    );
}

#[test]
fn walls_thinner_than_the_attraction_radius_warn_and_fail_with_strict() {
    let thin = edit(
        GOOD,
        "geometry = { shape = \"tank\"",
        "layers = 2\ngeometry = { shape = \"tank\"",
    );
    expect_warning(
        &thin,
        &[
            "warning: wall `tank` is 2.0 spacings thick, less than max(R_A, R_P, R_E) = 3.50 spacings",
            "use at least 4 layers",
        ],
    );
    // the Gaussian elastic kernel reaches R_E = 6 l, so a 4-layer tank is thin for it
    let gaussian = edit(
        GOOD,
        "[solver]",
        "[kernel]\nelastic = \"gaussian\"\nelastic_stabiliser = 1.0\n[solver]",
    );
    let out = expect_warning(
        &gaussian,
        &[
            "warning: wall `tank` is 4.0 spacings thick, less than max(R_A, R_P, R_E) = 6.00 spacings",
            "use at least 6 layers",
            "stabiliser on (kernel.elastic_stabiliser = 1",
        ],
    );
    assert!(!out.contains("3.50 spacings"), "{out}");
    expect_error(
        &thin,
        &["--strict"],
        &[
            "1 warning(s), refused with --strict",
            "wall `tank` is 2.0 spacings thick",
        ],
    );
    // run --strict refuses before writing anything
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("thin.toml");
    std::fs::write(&file, &thin).unwrap();
    let out = dir.path().join("run");
    let (ok, _, err) = mphflow(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
        "--strict",
    ]);
    assert!(!ok && err.contains("refused with --strict"), "{err}");
    assert!(!out.exists(), "run --strict wrote {}", out.display());
    // without --strict the scene runs
    let (ok, _, err) = mphflow(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    assert!(ok, "{err}");
}

#[test]
fn periodic_axis_shorter_than_two_neighbour_cells_is_refused() {
    let periodic = r#"dim = 2
spacing = 0.1
dt = 1e-3
end_time = 0.01
[domain]
min = [0.0, 0.0]
max = [0.6, 1.0]
periodic = [true, false]
[[phase]]
name = "water"
density = 1000.0
[[region]]
phase = "water"
geometry = { shape = "box", min = [0.0, 0.0], max = [0.6, 0.5] }
"#;
    expect_error(
        periodic,
        &[],
        &[
            "`domain.periodic`",
            "periodic axis 0 is 0.6 wide, less than two neighbour cells",
            "widen [domain] on axis 0 to at least 0.7",
        ],
    );
    expect_warning(
        &edit(periodic, "max = [0.6, 1.0]", "max = [0.8, 1.0]"),
        &["no warnings"],
    );
}

#[test]
fn dt_breaking_cfl_or_kappa_dt_rule_warns_with_the_numbers() {
    expect_warning(
        &edit(GOOD, "dt = 1e-3", "dt = 1e-2"),
        &["warning: CFL number u dt / l = 0.59 > 0.5 (dt = 0.01 s, u = 5.940 m/s, l = 0.1 m): reduce dt below 8.418e-3 s"],
    );
    expect_warning(
        &edit(GOOD, "bulk_modulus = 1.0e5", "bulk_modulus = 1.0e7"),
        &["warning: `water`: kappa*dt = 1.000e4 > 2*lambda = 2.000e3 (bulk_modulus 10000000 Pa, dt 0.001 s, bulk_viscosity 1000 Pa s); raise bulk_viscosity to 5.000e3 or reduce dt to 2.000e-4"],
    );
    expect_error(
        &edit(GOOD, "dt = 1e-3", "dt = 1e-2"),
        &["--strict"],
        &["refused with --strict", "CFL number"],
    );
}

#[test]
fn nan_and_inf_values_are_refused_with_the_key() {
    for (from, to, key) in [
        (
            "dt = 1e-3",
            "dt = nan",
            "`dt`: must be a positive number, got NaN",
        ),
        (
            "spacing = 0.1",
            "spacing = inf",
            "`spacing`: must be a positive number, got inf",
        ),
        ("end_time = 0.003", "end_time = -inf", "`end_time`"),
        (
            "gravity = [0.0, -9.8]",
            "gravity = [0.0, nan]",
            "`gravity`: has a non-finite component",
        ),
        (
            "density = 1000.0",
            "density = +inf",
            "`phase[0] (water).density`",
        ),
        (
            "shear_viscosity = 0.1",
            "shear_viscosity = nan",
            "`phase[0] (water).shear_viscosity`",
        ),
        ("interval = 0.001", "interval = nan", "`output.interval`"),
        ("max = [1.4, 1.4]", "max = [1.4, inf]", "`domain.max`"),
        (
            "max = [0.5, 0.6] }",
            "max = [0.5, nan] }",
            "`region[0].geometry.max`",
        ),
        (
            "phase = \"water\"",
            "phase = \"water\"\nvelocity = [inf, 0.0]",
            "`region[0].velocity`",
        ),
        (
            "[solver]",
            "[kernel]\nattraction = nan\n[solver]",
            "`kernel.attraction`",
        ),
        (
            "backend = \"native\"",
            "backend = \"native\"\nrtol = nan",
            "`solver.rtol`",
        ),
    ] {
        expect_error(&edit(GOOD, from, to), &[], &[key]);
    }
    expect_error(
        &format!("{GOOD}\n[interaction.water]\ntank = nan\n"),
        &[],
        &["`interaction.water.tank`", "got NaN"],
    );
}

#[test]
fn malformed_velocity_gradient_is_an_error_not_a_panic() {
    // A one-row gradient in 2D used to index out of bounds in the lattice fill.
    expect_error(
        &edit(
            GOOD,
            "phase = \"water\"",
            "phase = \"water\"\nvelocity_gradient = [[1.0]]",
        ),
        &[],
        &["`region[0].velocity_gradient`", "needs 2 rows of 2 numbers"],
    );
    expect_error(
        &edit(
            GOOD,
            "phase = \"water\"",
            "phase = \"water\"\nvelocity_gradient = [[1.0], [0.0, 1.0]]",
        ),
        &[],
        &["`region[0].velocity_gradient[0]`", "needs 2 components"],
    );
}

#[test]
fn kernel_ratios_outside_1_to_20_are_refused() {
    for r in ["1.0", "0.5", "25.0"] {
        expect_error(
            &edit(
                GOOD,
                "[solver]",
                &format!("[kernel]\npressure = {r}\n[solver]"),
            ),
            &[],
            &["`kernel.pressure`", "must be above 1 and at most 20"],
        );
    }
}

#[test]
fn absurd_particle_counts_are_refused_before_allocating() {
    expect_error(
        &edit(GOOD, "spacing = 0.1", "spacing = 1e-7"),
        &[],
        &[
            "`spacing`",
            "would hold up to 1.300e14 particles",
            "above the cap of 10000000",
            "max_particles",
        ],
    );
    // the cap is a scene key (and so a --set override)
    expect_error(
        GOOD,
        &["--set", "max_particles=100"],
        &["above the cap of 100;"],
    );
    // a huge, nearly empty domain: too many neighbour-search cells
    expect_error(
        &edit(GOOD, "max = [1.4, 1.4]", "max = [1.0e6, 1.0e6]"),
        &[],
        &["`domain`", "neighbour-search cells", "shrink [domain]"],
    );
}

/// An unknown PETSc option is reported at the end of the run, from the command line and from
/// the scene's `[solver.petsc] options` alike (PETSc's options-left check).
#[cfg(feature = "petsc")]
#[test]
fn unknown_petsc_options_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("p.toml");
    std::fs::write(
        &file,
        edit(
            GOOD,
            "backend = \"native\"",
            "backend = \"petsc\"\n[solver.petsc]\noptions = \"-ksp_type cg -pc_tpye jacobi\"",
        ),
    )
    .unwrap();
    let out = dir.path().join("run");
    let (ok, _, err) = mphflow(&[
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
        "-ksp_rtol",
        "1e-8",
        "-ksp_moniter",
    ]);
    assert!(ok, "{err}");
    assert!(
        err.contains("PETSc options never used (misspelled?)")
            && err.contains("-pc_tpye jacobi")
            && err.contains("-ksp_moniter")
            && !err.contains("-ksp_rtol"),
        "{err}"
    );
    // `check` takes no PETSc options at all
    let (ok, _, err) = mphflow(&["check", file.to_str().unwrap(), "-ksp_type", "cg"]);
    assert!(
        !ok && err.contains("`check` takes no PETSc options"),
        "{err}"
    );
}

/// `run --end-time nan` is an `end_time` error that names the option, before any folder exists;
/// `--set` syntax errors point into the value; a missing array element lists those there are.
#[test]
fn command_line_values_are_named_where_they_fail() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("good.toml");
    std::fs::write(&file, GOOD).unwrap();
    let file = file.to_str().unwrap();
    let out = dir.path().join("run");
    let (ok, _, err) = mphflow(&[
        "run",
        file,
        "--out",
        out.to_str().unwrap(),
        "--end-time",
        "nan",
    ]);
    assert!(!ok && !out.exists(), "{err}");
    assert!(
        err.contains("good.toml: `end_time`: must be zero or positive, got NaN")
            && err.contains("(or --end-time)")
            && !err.contains("after --set overrides"),
        "{err}"
    );
    let (ok, _, err) = mphflow(&["check", file, "--set", "dt=[1,"]);
    assert!(
        !ok && err.contains("--set `dt=[1,`: the value is not valid TOML at column 4"),
        "{err}"
    );
    let (ok, _, err) = mphflow(&["check", file, "--set", "phase.3.density=1"]);
    assert!(
        !ok && err.contains("`phase` has element 0 (\"water\")"),
        "{err}"
    );
}
