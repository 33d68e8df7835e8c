//! `mphflow validate`: the report folder, the gate and its physics on the cases CI can afford.

use mphflow::commands::validate::cases::registry;
use std::collections::BTreeSet;
use std::path::Path;

mod common;
use common::{output, stderr};

fn png_ok(path: &Path) -> bool {
    std::fs::read(path).is_ok_and(|b| b.len() > 10_000 && b.starts_with(b"\x89PNG\r\n\x1a\n"))
}

/// Shear wave (reported only) and the dam break (E4, gated at ±8 % against Martin & Moyce,
/// validation.md §5.4) at quick resolution: exit 0, a table row per quantity, a CSV, PNGs.
#[test]
fn quick_dam_break_passes_and_writes_the_report() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    let o = output(&[
        "validate",
        "shear_wave",
        "dam_break",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains(
        "| case | quantity | expected | measured | tolerance | result | resolution | wall time |"
    ));
    for t in ["1.219", "1.997", "2.547"] {
        assert!(
            md.contains(&format!("| dam_break | E4 Z at T = {t} |")),
            "{md}"
        );
    }
    assert!(md.contains("μ_eff/μ"));
    let mut csv = csv::Reader::from_path(out.join("results.csv")).unwrap();
    let rows: Vec<csv::StringRecord> = csv.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 4);
    for r in rows.iter().filter(|r| &r[0] == "dam_break") {
        let (expected, measured): (f64, f64) = (r[2].parse().unwrap(), r[3].parse().unwrap());
        assert!((measured - expected).abs() <= 0.08 * expected, "{r:?}");
        assert_eq!(&r[5], "true");
    }
    // Lattice-normalised viscosity: the lattice sees μ to within the finite-k truncation (±3 %).
    let ratio: f64 = rows[0][3].parse().unwrap();
    assert!((ratio - 1.0).abs() <= 0.03, "μ_eff/μ = {ratio}");
    assert!(png_ok(&out.join("dam_break.png")) && png_ok(&out.join("shear_wave.png")));

    // The reference's continuum constant 2(d+2) is slower by exactly the lattice shear moment.
    let cont = dir.path().join("continuum");
    let o = output(&[
        "validate",
        "shear_wave",
        "--set",
        "kernel.viscosity_normalisation=continuum",
        "--out",
        cont.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success(),
        "the continuum constant should miss ±3 %"
    );
    let mut csv = csv::Reader::from_path(cont.join("results.csv")).unwrap();
    let row = csv.records().next().unwrap().unwrap();
    let continuum: f64 = row[3].parse().unwrap();
    let moment =
        mphflow::particles::kernel::Kernels::new(2, 1.0, 3.5, 1.75, 3.5).viscous_lattice_moment;
    assert!(
        (continuum / ratio / moment - 1.0).abs() < 0.005,
        "continuum {continuum} / lattice {ratio} against the moment {moment}"
    );
}

#[test]
fn unknown_case_is_named_with_the_known_ones() {
    let o = output(&["validate", "nope", "--out", "/nonexistent/x"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("unknown validation case `nope`") && e.contains("hysing1"),
        "{e}"
    );
}

/// Every case of the registry is listed once, as `name  quick|full only  title`, and nothing
/// else is: a case added to the registry is checked without editing this test.
#[test]
fn list_names_every_case() {
    let o = output(&["validate", "--list"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = String::from_utf8_lossy(&o.stdout);
    let cases = registry();
    let names: BTreeSet<&str> = cases.iter().map(|c| c.name).collect();
    assert_eq!(names.len(), cases.len(), "a case name is registered twice");
    // the cases this test named before it read the registry are still registered
    for c in [
        "hydrostatic",
        "poiseuille",
        "couette",
        "laplace",
        "square_drop",
        "oscillating_drop",
        "hysing1",
        "hysing2",
        "dam_break",
        "shear_wave",
    ] {
        assert!(names.contains(c), "{c} is no longer in the registry");
    }
    // the first whitespace-delimited token of each line is a case name (exact, not a substring:
    // `shear_drop` must not pass for `shear_drop_ratio`)
    let listed: Vec<&str> = s
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split_whitespace().next().unwrap())
        .collect();
    assert_eq!(
        listed.iter().copied().collect::<BTreeSet<&str>>(),
        names,
        "the listed names are not the registry's:\n{s}"
    );
    assert_eq!(listed.len(), cases.len(), "a case is listed twice:\n{s}");
    for c in &cases {
        let line = s
            .lines()
            .find(|l| l.split_whitespace().next() == Some(c.name))
            .unwrap_or_else(|| panic!("{} missing from\n{s}", c.name));
        let rest = line[c.name.len()..].trim_start();
        let set = if c.in_quick_set { "quick" } else { "full only" };
        assert!(
            rest.starts_with(set) && rest[set.len()..].trim() == c.title,
            "{}: expected `{set}` and the title `{}` in `{line}`",
            c.name,
            c.title
        );
    }
}

/// E2 Couette start-up at its full resolution (40 particles per channel width, about 30 s):
/// u(L/2)/U and u(L/4)/U within ±0.02 of the series (validation.md §5.2) at every τ.
#[test]
fn couette_start_up_matches_the_series_at_full_resolution() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("couette");
    let o = output(&[
        "validate",
        "couette",
        "--full",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut csv = csv::Reader::from_path(out.join("results.csv")).unwrap();
    let rows: Vec<csv::StringRecord> = csv.records().map(Result::unwrap).collect();
    assert_eq!(rows.len(), 7, "{rows:?}");
    for r in &rows {
        let (expected, measured): (f64, f64) = (r[2].parse().unwrap(), r[3].parse().unwrap());
        assert!((measured - expected).abs() <= 0.02, "{r:?}");
    }
}

/// The mirrored no-slip wall (`viscous_boundary = "mirror"`, the default) against the
/// reference's plain wall particles at 20 particles across (quick E1 and E2, about 10 s): the
/// mirror meets validation.md's ±0.02 (E2, in u/U) and 2 % of u_max (E1) at every τ; plain walls
/// let the first rows slip and miss E1 (measured 5.6–11 % of u_max).
#[test]
fn mirrored_walls_hold_the_no_slip_condition() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| -> Vec<csv::StringRecord> {
        let out = dir.path().join(name);
        let mut args = vec![
            "validate",
            "couette",
            "poiseuille",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let o = output(&args);
        assert!(out.join("results.csv").exists(), "{}", stderr(&o));
        let mut csv = csv::Reader::from_path(out.join("results.csv")).unwrap();
        csv.records().map(Result::unwrap).collect()
    };
    let err = |r: &csv::StringRecord| -> f64 {
        let (expected, measured): (f64, f64) = (r[2].parse().unwrap(), r[3].parse().unwrap());
        (measured - expected).abs()
    };
    let mirror = run("mirror", &[]);
    assert_eq!(mirror.len(), 11, "{mirror:?}");
    for r in &mirror {
        assert!(err(r) <= 0.02, "{r:?}");
        assert_eq!(&r[5], "true", "{r:?}");
    }
    let plain = run(
        "plain",
        &[
            "--set",
            "wall.floor.viscous_boundary=\"plain\"",
            "--set",
            "wall.lid.viscous_boundary=\"plain\"",
        ],
    );
    let e1_plain: Vec<f64> = plain
        .iter()
        .filter(|r| &r[0] == "poiseuille")
        .map(err)
        .collect();
    assert_eq!(e1_plain.len(), 4);
    assert!(e1_plain.iter().all(|e| *e > 0.02), "{e1_plain:?}");
    // E2 at τ = 0.1: the plain wall's centre lags the series by more than the mirror's
    let e2 = |rows: &[csv::StringRecord]| {
        err(rows
            .iter()
            .find(|r| &r[1] == "E2 u(L/2)/U at τ = 0.1")
            .unwrap())
    };
    assert!(
        e2(&plain) > 4.0 * e2(&mirror),
        "{} {}",
        e2(&plain),
        e2(&mirror)
    );
}

/// E3 hydrostatic tank at quick resolution (20 particles per depth, about 45 s): the
/// neighbourhood-mean pressure error within rms 1 % and max 3 % of ρgH and the residual speed
/// below 1e-3 √(gH) (validation.md E3); the single-particle figures are reported, not gated.
#[test]
fn hydrostatic_tank_is_at_rest_with_hydrostatic_pressure() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("hydrostatic");
    let o = output(&["validate", "hydrostatic", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut csv = csv::Reader::from_path(out.join("results.csv")).unwrap();
    let rows: Vec<csv::StringRecord> = csv.records().map(Result::unwrap).collect();
    let value = |name: &str| -> f64 {
        let r = rows
            .iter()
            .find(|r| r[1].starts_with(name))
            .unwrap_or_else(|| panic!("{name}: {rows:?}"));
        r[3].parse().unwrap()
    };
    assert!(value("E3 rms |p − ρg(H−y)|/(ρgH), neighbourhood") <= 0.01);
    assert!(value("E3 max |p − ρg(H−y)|/(ρgH), neighbourhood") <= 0.03);
    assert!(value("E3 max|u|/√(gH)") <= 1e-3);
    // the row-alternating mode the neighbourhood mean removes is there at single particles
    assert!(
        value("E3 max |p − ρg(H−y)|/(ρgH), single particles")
            > value("E3 max |p − ρg(H−y)|/(ρgH), neighbourhood")
    );
}
